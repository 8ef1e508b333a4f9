"""`rdyn simulate` and `rdyn summarize` end to end (in-process, real files)."""

import csv
import json

import numpy as np
import pytest

from app.cli import main


def read(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_single_mode_sanity_reaches_r_08(tmp_path, capsys):
    out = tmp_path / "single"
    args = "simulate --acquisition random --user oracle --modes 1 --subqueries 1 --queries 60"
    assert main([*args.split(), "--truths", "3", "--out", str(out), "--quiet"]) == 0
    rows = read(out / "results.csv")
    assert len(rows) == 3 * 61
    last = [float(r["r_w1"]) for r in rows if r["iteration"] == "60"]
    assert np.mean(last) >= 0.8
    assert (out / "r.png").stat().st_size > 10_000
    meta = json.loads((out / "config.json").read_text())
    assert meta["truths"] == 3 and meta["acquisition"] == "random"
    assert "60 queries" in capsys.readouterr().out


def test_csv_is_tidy_with_diagnostics_and_timings(tmp_path):
    out = tmp_path / "run"
    args = [
        "simulate",
        "--queries",
        "4",
        "--truths",
        "2",
        "--samples",
        "200",
        "--database-size",
        "300",
        "--out",
        str(out),
        "--quiet",
        "--acquisition",
        "volume",
    ]
    assert main(args) == 0
    rows = read(out / "results.csv")
    expected = {
        "truth",
        "iteration",
        "r_w1",
        "r_w2",
        "r_alpha1",
        "acceptance",
        "ess",
        "rhat",
        "select_seconds",
        "update_seconds",
        "score",
        "query",
        "sampler",
        "acquisition",
    }
    assert expected <= set(rows[0])
    assert [r["iteration"] for r in rows] == ["0", "1", "2", "3", "4"] * 2
    asked = [int(r["query"]) for r in rows if r["truth"] == "0" and r["iteration"] != "0"]
    assert len(set(asked)) == 4


def test_ground_truths_from_a_json_file(tmp_path):
    truths = [
        {"w": [[1, 0, 0], [0, 1, 0]], "alpha": [[0.5, 0, 0]]},
        {"w": [[0, 0, 1], [1, 1, 0]], "alpha": [[-0.5, 1, 0]]},
    ]
    path = tmp_path / "truths.json"
    path.write_text(json.dumps(truths))
    out = tmp_path / "gt"
    args = [
        "simulate",
        "--features",
        "3",
        "--queries",
        "3",
        "--samples",
        "100",
        "--out",
        str(out),
        "--truths-file",
        str(path),
        "--database-size",
        "200",
        "--quiet",
    ]
    assert main(args) == 0
    assert {r["truth"] for r in read(out / "results.csv")} == {"0", "1"}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--truths-file", "{path}"], "w must be 2x5"),
        (["--world", "driving", "--database", "/nonexistent.npz"], "build-queries"),
        (["--transition-prior", "[[0.5, 0.6], [0.5, 0.5]]"], "row-stochastic"),
        (["--screen", "128"], "PARTICLES:CANDIDATES"),
        (["--screen", "0:10"], "PARTICLES:CANDIDATES"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(tmp_path, extra, message):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"w": [[1, 2]], "alpha": []}]))
    extra = [e.replace("{path}", str(bad)) for e in extra]
    with pytest.raises(SystemExit, match=message):
        main(["simulate", "--queries", "2", "--out", str(tmp_path / "x"), "--quiet", *extra])
    assert not (tmp_path / "x").exists()


def test_summarize_tables_and_plots_several_runs(tmp_path, capsys):
    for acq in ("random", "information"):
        main(
            [
                "simulate",
                "--queries",
                "10",
                "--truths",
                "2",
                "--samples",
                "200",
                "--quiet",
                "--database-size",
                "300",
                "--acquisition",
                acq,
                "--out",
                str(tmp_path / acq),
            ]
        )
    capsys.readouterr()
    plot = tmp_path / "cmp.png"
    assert (
        main(
            [
                "summarize",
                str(tmp_path / "random"),
                str(tmp_path / "information"),
                "--at",
                "5,10",
                "--plot",
                str(plot),
            ]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert "| random | w1 |" in table and "| information | alpha1 |" in table
    assert plot.stat().st_size > 10_000


def test_driving_world_experiment_with_mode_likelihood(tmp_path):
    db = tmp_path / "q.npz"
    assert main(["build-queries", "--n", "300", "--seed", "3", "--out", str(db)]) == 0
    out = tmp_path / "drive"
    args = [
        "simulate",
        "--world",
        "driving",
        "--database",
        str(db),
        "--queries",
        "5",
        "--truths",
        "2",
        "--samples",
        "200",
        "--mode-likelihood",
        "0.6",
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(args) == 0
    rows = read(out / "results.csv")
    assert {r["world"] for r in rows} == {"driving"}
    assert all(abs(float(r["truth_p_mode1"]) - 0.6) <= 0.01 for r in rows)
    meta = json.loads((out / "config.json").read_text())
    assert "sha256=" in meta["database"]


def test_screened_selection_runs_and_is_recorded(tmp_path):
    out = tmp_path / "screened"
    args = ["simulate", "--queries", "4", "--truths", "1", "--samples", "200", "--quiet"]
    args += ["--database-size", "400", "--screen", "50:40", "--out", str(out)]
    assert main(args) == 0
    assert json.loads((out / "config.json").read_text())["screen"] == "50:40"
    rows = read(out / "results.csv")
    assert [r["iteration"] for r in rows] == ["0", "1", "2", "3", "4"]
    assert len({r["query"] for r in rows[1:]}) == 4 and all(float(r["score"]) > 0 for r in rows[1:])
