"""Tidy CSVs, summary statistics, tables and plots of experiments (``app.experiments.report``),
on small hand-made result tables with known answers."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.experiments import report

PNG = b"\x89PNG\r\n\x1a\n"


def rows_of(values: dict[int, list[float]], *, column: str = "r_w1") -> list[dict]:
    """Result rows: ``values[truth]`` is that truth's r at iterations 0, 1, ..."""
    return [
        {"truth": truth, "iteration": it, column: value, "r_alpha1": -value}
        for truth, series in values.items()
        for it, value in enumerate(series)
    ]


# --- CSV -------------------------------------------------------------------------------------


def test_a_csv_round_trips_with_constant_columns_first(tmp_path: Path) -> None:
    rows = [
        {"iteration": 0, "r_w1": 0.25, "label": "a"},
        {"iteration": 1, "r_w1": 1e-5, "label": "b"},
    ]
    path = tmp_path / "nested" / "out.csv"
    report.write_csv(path, rows, {"acquisition": "information", "seed": 3})
    header = path.read_text().splitlines()[0]
    assert header == "acquisition,seed,iteration,r_w1,label"
    back = report.read_csv(path)
    assert back == [{"acquisition": "information", "seed": 3, **row} for row in rows]
    assert isinstance(back[0]["iteration"], int) and isinstance(back[1]["r_w1"], float)


@pytest.mark.parametrize(
    ("text", "value"),
    [("3", 3), ("-2", -2), ("3.0", 3.0), ("1e3", 1000.0), ("0.5", 0.5), ("nan", "nan"), ("x", "x")],
)
def test_csv_numbers_keep_their_written_type(tmp_path: Path, text: str, value: object) -> None:
    path = tmp_path / "one.csv"
    path.write_text(f"v\n{text}\n")
    (got,) = report.read_csv(path)
    if isinstance(value, str) and value == "nan":
        assert isinstance(got["v"], float) and math.isnan(got["v"])
    else:
        assert got["v"] == value and type(got["v"]) is type(value)


# --- statistics ------------------------------------------------------------------------------


def test_r_columns_are_the_r_prefixed_ones_in_order() -> None:
    assert report.r_columns([{"truth": 0, "r_w1": 1, "x_r": 2, "r_alpha1": 3}]) == [
        "r_w1",
        "r_alpha1",
    ]


def test_mean_and_standard_error_per_iteration_known_answer() -> None:
    rows = rows_of({0: [0.0, 0.5], 1: [0.2, 0.7], 2: [0.4, 0.9]})
    stats = report.mean_se_by_iteration(rows, "r_w1")
    assert list(stats) == [0, 1]
    mean, se, n = stats[0]
    assert n == 3 and mean == pytest.approx(0.2)
    assert se == pytest.approx(math.sqrt(0.04 / 3))  # sample variance 0.04 over n = 3
    assert stats[1][0] == pytest.approx(0.7)


def test_one_truth_has_no_spread() -> None:
    assert report.mean_se_by_iteration(rows_of({0: [0.3]}), "r_w1") == {0: (0.3, 0.0, 1)}


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=1, max_size=20))
def test_the_mean_lies_within_the_values_and_the_error_is_non_negative(values: list[float]) -> None:
    rows = [{"iteration": 0, "truth": i, "r_w1": v} for i, v in enumerate(values)]
    ((mean, se, n),) = report.mean_se_by_iteration(rows, "r_w1").values()
    assert n == len(values) and se >= 0
    assert min(values) - 1e-12 <= mean <= max(values) + 1e-12


def test_the_worst_truth_is_the_lowest_r_of_each_iteration() -> None:
    rows = rows_of({0: [0.1, 0.9], 1: [-0.2, 0.95], 2: [0.3, 0.4]})
    assert report.worst_by_iteration(rows, "r_w1") == {0: (-0.2, 1), 1: (0.4, 2)}


def test_the_summary_table_has_a_row_per_run_and_parameter() -> None:
    runs = {"info": rows_of({0: [0.0, 0.5], 1: [0.2, 0.7]}), "random": rows_of({0: [0.1, 0.2]})}
    table = report.summary_table(runs, [1, 5])
    lines = table.splitlines()
    assert lines[2] == "| run | r of | truths | 1 queries | 5 queries |"
    assert lines[3] == "|---|---|---|---|---|"
    assert "| info | w1 | 2 | 0.60 ± 0.10 (0.50, #0) | – |" in lines
    assert "| random | alpha1 | 1 | -0.20 ± 0.00 (-0.20, #0) | – |" in lines
    assert len(lines) == 4 + 2 * 2


# --- wall times ------------------------------------------------------------------------------


def test_wall_times_from_elapsed_seconds() -> None:
    rows = [
        {"truth": 0, "iteration": 0, "elapsed_seconds": 0.5},
        {"truth": 0, "iteration": 1, "elapsed_seconds": 2.0},
        {"truth": 0, "iteration": 2, "elapsed_seconds": 4.0},
        {"truth": 1, "iteration": 0, "elapsed_seconds": 0.1},
        {"truth": 1, "iteration": 1, "elapsed_seconds": 2.0},
    ]
    times = report.wall_times(rows)
    assert times == {
        "truths": 2,
        "seconds": 6.0,
        "per_truth": 3.0,
        "per_query": 2.0,  # three queries after the prior
        "source": "elapsed",
    }


def test_wall_times_of_older_csvs_sum_select_and_update() -> None:
    rows = [
        {"truth": 0, "iteration": 0, "select_seconds": 1.0, "update_seconds": 0.0},
        {"truth": 0, "iteration": 1, "select_seconds": 1.0, "update_seconds": 0.5},
    ]
    times = report.wall_times(rows)
    assert times["source"] == "select + update" and times["seconds"] == 2.5
    assert times["per_query"] == 2.5 and times["truths"] == 1


def test_the_wall_time_table_formats_every_run() -> None:
    rows = [{"truth": 0, "iteration": 1, "elapsed_seconds": 12.34}]
    table = report.wall_time_table({"smc": rows}).splitlines()
    assert table[0].startswith("| run | truths | wall time |")
    assert table[2] == "| smc | 1 | 12 s | 12.3 s | 12.34 s | elapsed |"


# --- plots -----------------------------------------------------------------------------------


def test_each_plot_is_written_as_a_png(tmp_path: Path) -> None:
    runs = {
        "info": rows_of({0: [0.0, 0.5, 0.8], 1: [0.1, 0.4, 0.9]}),
        "random": rows_of({0: [0.0, 0.1, 0.2]}),
    }
    paths = {
        "r": tmp_path / "a" / "r.png",
        "truths": tmp_path / "b" / "truths.png",
        "comparison": tmp_path / "c" / "compare.png",
    }
    report.plot_r(runs["info"], paths["r"], "r of one run")
    report.plot_truth_curves(runs, paths["truths"], "")
    report.plot_comparison(runs, paths["comparison"], "two runs")
    for path in paths.values():
        data = path.read_bytes()
        assert data.startswith(PNG) and len(data) > 5000, path


def test_a_single_parameter_comparison_still_plots(tmp_path: Path) -> None:
    rows = [{"truth": 0, "iteration": i, "r_w1": i / 3} for i in range(4)]
    path = tmp_path / "one.png"
    report.plot_comparison({"only": rows}, path, "one parameter")
    assert path.read_bytes().startswith(PNG)


def test_the_per_truth_plot_names_what_r_is(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    closed = []
    monkeypatch.setattr(report.plt, "close", closed.append)  # keep the figure to read it
    runs = {"info": rows_of({0: [0.0, 0.5, 0.8]})}
    report.plot_truth_curves(runs, tmp_path / "a.png", "")
    report.plot_truth_curves(runs, tmp_path / "b.png", "", "r up to naming")
    labels = [fig.axes[0].get_ylabel() for fig in closed]
    assert labels == ["r (eq. 12)", "r up to naming"]
