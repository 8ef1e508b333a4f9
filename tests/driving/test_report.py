"""The query-database report (app.driving.report), the clip-quality measures it aggregates
(app.driving.quality), and the `rdyn build-queries` command's settings and errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.cli import main
from app.driving import report as report_module
from app.driving.dynamics import (
    ASPHALT_HALF_WIDTH,
    CAR_LENGTH,
    CAR_WIDTH,
    DT,
    ROAD_HALF_WIDTH,
    STEPS,
    footprint_gap,
)
from app.driving.quality import (
    HEADING_LIMITS,
    gaps,
    heading_deviation,
    outside,
    quantiles,
    segment_quality,
    summary,
)
from app.driving.querydb import QueryDatabase, option_distance
from app.driving.report import (
    database_quality,
    database_report,
    feature_spread,
    markdown,
    option_differences,
    summary_lines,
)
from app.driving.sampling import MANOEUVRES
from app.driving.scenarios import FAMILIES
from tests.driving.helpers import random_poses


@pytest.fixture(scope="module")
def report(small_db):
    return database_report(small_db)


# --- The report against its definitions ---------------------------------------------------


def test_header_and_counts(small_db, report):
    d = report["database"]
    assert d == {
        "queries": 40,
        "subqueries": 2,
        "segments_per_query": 7,
        "seed": 11,
        "checksum": small_db.checksum,
        "min_option_distance": small_db.min_option_distance,
        "drift_fraction": small_db.drift_fraction,
    }
    assert list(report["manoeuvres"]) == list(MANOEUVRES)
    assert sum(report["manoeuvres"].values()) == 40 * 7
    for i, name in enumerate(MANOEUVRES):
        assert report["manoeuvres"][name] == int((small_db.manoeuvre == i).sum())
    assert list(report["families"]) == list(FAMILIES)
    assert sum(report["families"].values()) == 40
    assert all(count == 8 for count in report["families"].values())  # 40 queries, 5 families


def test_quality_equals_segment_quality_of_every_resimulated_segment(small_db, report):
    q = database_quality(small_db)
    assert q["on_asphalt"].shape == (40, 7)
    for query in (0, 17, 39):
        tree = small_db.tree_states(query)
        one = segment_quality(tree.ego_states[0], tree.env_states[0])
        for key, values in one.items():
            np.testing.assert_array_equal(q[key][query], values, err_msg=key)
    drift = small_db.manoeuvre == MANOEUVRES.index("drift_shoulder")
    assert report["quality"] == summary(q, drift)
    assert report["quality"]["segments"] == 280
    assert report["quality"]["labelled_drifts"] == int(drift.sum())


def test_quality_does_not_depend_on_the_chunk_size(small_db, monkeypatch):
    whole = database_quality(small_db)
    monkeypatch.setattr(report_module, "CHUNK", 7)  # 40 queries: 5 full chunks and one of 5
    chunked = database_quality(small_db)
    assert set(chunked) == set(whole)
    for key in whole:
        np.testing.assert_array_equal(chunked[key], whole[key])


def test_option_differences_by_brute_force(small_db):
    out = option_differences(small_db)
    assert out["pairs"] == 40 * 3
    distances, per_feature = [], [[] for _ in small_db.feature_names]
    for q in range(len(small_db)):
        for p in range(3):
            a, b = small_db.raw_features[q, 2 * p + 1], small_db.raw_features[q, 2 * p + 2]
            distances.append(option_distance(a, b, small_db.feature_std))
            for i, diff in enumerate(
                np.abs(small_db.features[q, 2 * p + 1] - small_db.features[q, 2 * p + 2])
            ):
                per_feature[i].append(diff)
    assert out["distance"] == pytest.approx(quantiles(np.array(distances)))
    assert out["distance"]["q0"] >= small_db.min_option_distance
    for i, name in enumerate(small_db.feature_names):
        f = out["per_feature"][name]
        values = np.array(per_feature[i])
        assert f["q50"] == pytest.approx(np.median(values))
        assert f["share_above_0.5"] == pytest.approx(np.mean(values > 0.5))
        assert set(f) == {"q25", "q50", "q75", "q95", "share_above_0.5"}


def test_feature_spread_is_the_scaling_and_scaled_quantiles(small_db):
    spread = feature_spread(small_db)
    assert list(spread) == list(small_db.feature_names)
    for i, f in enumerate(spread.values()):
        assert f["raw_mean"] == pytest.approx(small_db.feature_mean[i])
        assert f["raw_std"] == pytest.approx(small_db.feature_std[i])
        scaled = small_db.features[..., i].ravel()
        assert f["scaled"]["q0"] == pytest.approx(scaled.min())
        assert f["scaled"]["q100"] == pytest.approx(scaled.max())
        assert f["scaled"]["q50"] == pytest.approx(np.median(scaled))
        # Standardised: mean 0, so the median lies between min and max around 0.
        assert f["scaled"]["q0"] < 0 < f["scaled"]["q100"]


def test_summary_lines_quote_the_report(report):
    lines = summary_lines(report)
    q = report["quality"]
    assert len(lines) == 5
    assert lines[0].startswith(f"segments fully on the asphalt: {100 * q['on_asphalt']:.2f} %")
    assert f"({q['labelled_drifts']} labelled shoulder drifts" in lines[0]
    assert f"(max {q['max_heading_deg']:.1f}°)" in lines[1]
    assert lines[2].startswith(f"overlaps: {q['overlaps']};")
    assert f"(min {q['min_gap']['q0']:.3f})" in lines[2]
    for name in report["feature_spread"]:
        assert name in lines[3]
    dist = report["option_difference"]["distance"]
    assert lines[4] == (
        f"option distance q5/median/q95: {dist['q5']:.2f} / {dist['q50']:.2f} / {dist['q95']:.2f}"
    )


def test_markdown_has_every_section_and_row(report):
    text = markdown(report)
    assert text.startswith("# Query database report\n") and text.endswith("\n")
    assert f"checksum `{report['database']['checksum']}`" in text
    assert "40 queries, s = 2 (7 segments each), seed 11" in text
    for heading in (
        "## Credibility",
        "## Manoeuvres and families",
        "## Feature spread",
        "## Option differences",
    ):
        assert heading in text
    for name, count in report["manoeuvres"].items():
        assert f"| {name} | {count} |" in text
    for name, count in report["families"].items():
        assert f"| {name} | {count} |" in text
    for name in report["feature_spread"]:
        assert sum(line.startswith(f"| {name} |") for line in text.splitlines()) == 2
    # The gap and distance quantile tables: header, rule and one row of 8 values each.
    lines = text.splitlines()
    heads = [
        i
        for i, line in enumerate(lines)
        if line == "| q0 | q1 | q5 | q25 | q50 | q75 | q95 | q100 |"
    ]
    assert len(heads) == 2
    for i in heads:
        assert lines[i + 1] == "|" + "---|" * 8
        assert len(lines[i + 2].strip("|").split("|")) == 8
    # Every table row has as many cells as its header.
    assert f"| segments | {report['quality']['segments']} |" in text


# --- Quality measures by hand -------------------------------------------------------------


def straight(x: float, y0: float = 0.0, v: float = 0.5, theta: float = np.pi / 2) -> np.ndarray:
    t = np.arange(STEPS + 1) * DT
    return np.stack([np.full_like(t, x), y0 + v * t, np.full_like(t, theta), np.full_like(t, v)], 1)


def test_heading_deviation_wraps_to_zero_pi():
    theta = np.array(
        [np.pi / 2, np.pi / 2 + 2 * np.pi, -3 * np.pi / 2, 0.0, np.pi, -np.pi / 2, 3.0]
    )
    states = np.zeros((len(theta), 4))
    states[:, 2] = theta
    np.testing.assert_allclose(
        heading_deviation(states),
        [0.0, 0.0, 0.0, np.pi / 2, np.pi / 2, np.pi, 3.0 - np.pi / 2],
        atol=1e-12,
    )


def test_outside_by_hand():
    up = np.array([[0.2, 0.0, np.pi / 2, 0.0], [-0.3, 0.0, np.pi / 2, 0.0], [0.0, 0.0, 0.0, 0.0]])
    reach = outside(up, ASPHALT_HALF_WIDTH)
    assert reach[0] == 0.0  # 0.2 + 0.0375 inside 0.255
    assert reach[1] == pytest.approx(0.3 + CAR_WIDTH / 2 - ASPHALT_HALF_WIDTH)
    assert reach[2] == 0.0  # a car across the road at x = 0 reaches 0.075
    sideways = np.array([[0.2, 0.0, 0.0, 0.0]])
    assert outside(sideways, ASPHALT_HALF_WIDTH)[0] == pytest.approx(
        0.2 + CAR_LENGTH / 2 - ASPHALT_HALF_WIDTH
    )
    assert outside(up, ROAD_HALF_WIDTH).tolist() == [0.0, 0.0, 0.0]


def test_gaps_are_exact_below_a_tenth_and_a_lower_bound_beyond():
    """``gaps`` promises the footprint gap where it is below 0.1 and otherwise a value of at
    least 0.1 that never exceeds the true gap (so thresholds below 0.1 are decided exactly)."""
    rng = np.random.default_rng(12)
    a, b = random_poses(rng, 3000, 0.5), random_poses(rng, 3000, 0.5)
    exact = footprint_gap(a, b)
    got = gaps(a, b)
    near = exact < 0.1
    assert near.sum() > 100 and (~near).sum() > 100
    np.testing.assert_allclose(got[near], exact[near], rtol=0, atol=1e-12)
    assert np.all(got[~near] >= 0.1) and np.all(got[~near] <= exact[~near] + 1e-12)
    # Aligned cars in one lane, centres 3 apart: the bound is the centre distance less the
    # footprints' diagonal, below the true gap 3 − CAR_LENGTH.
    far = gaps(straight(0.0), straight(0.0, y0=3.0))
    np.testing.assert_allclose(far, 3.0 - math.hypot(CAR_LENGTH, CAR_WIDTH), atol=1e-12)


def test_segment_quality_without_the_other_car_has_only_ego_measures():
    q = segment_quality(np.stack([straight(0.0), straight(0.3)]))
    assert set(q) == {"on_asphalt", "on_road", "ends_on_asphalt", "max_heading"}
    assert q["on_asphalt"].tolist() == [True, False]
    assert q["on_road"].tolist() == [True, True]
    assert q["ends_on_asphalt"].tolist() == [True, False]


def test_summary_known_values_without_and_with_an_environment_car():
    ego_only = {
        "on_asphalt": np.array([True, True, False, True]),
        "on_road": np.array([True, True, True, False]),
        "max_heading": np.radians([10.0, 31.0, 46.0, 0.0]),
    }
    s = summary(ego_only)
    assert s == pytest.approx(
        {
            "segments": 4,
            "on_asphalt": 0.75,
            "on_road": 0.75,
            "heading_over_30": 0.5,
            "heading_over_45": 0.25,
            "max_heading_deg": 46.0,
        }
    )
    # Every segment labelled as a drift: the unlabelled share is vacuously 1.
    s = summary(ego_only, np.ones(4, dtype=bool))
    assert s["labelled_drifts"] == 4 and s["on_asphalt_unlabelled"] == 1.0
    with_env = dict(
        ego_only,
        collision=np.array([False, True, False, False]),
        min_gap=np.array([0.2, 0.0, 0.05, 0.3]),
        env_on_road=np.array([True, True, True, False]),
        env_max_heading=np.radians([0.0, 35.0, 0.0, 0.0]),
    )
    s = summary(with_env)
    assert s["overlaps"] == 1 and s["overlap_share"] == 0.25
    assert s["env_on_road"] == 0.75 and s["env_heading_over_30"] == 0.25
    assert s["min_gap"]["q0"] == 0.0 and s["min_gap"]["q100"] == 0.3
    assert pytest.approx((math.radians(30), math.radians(45))) == HEADING_LIMITS


def test_quantiles_names_values_and_empty_input():
    values = np.arange(101.0)
    q = quantiles(values)
    assert list(q) == ["q0", "q1", "q5", "q25", "q50", "q75", "q95", "q100"]
    assert q == pytest.approx(
        {"q0": 0, "q1": 1, "q5": 5, "q25": 25, "q50": 50, "q75": 75, "q95": 95, "q100": 100}
    )
    assert quantiles(values.reshape(1, 101), (0.5,)) == {"q50": 50.0}
    assert quantiles(np.array([])) == {}


# --- `rdyn build-queries` settings --------------------------------------------------------


def test_build_queries_passes_its_settings_through(tmp_path, capsys):
    out = tmp_path / "q.npz"
    code = main(
        [
            "build-queries", "--n", "5", "--subqueries", "1", "--seed", "7", "--out", str(out),
            "--min-distance", "0.25", "--drift-fraction", "0.5",
        ]
    )  # fmt: skip
    assert code == 0
    db = QueryDatabase.load(out)
    assert (len(db), db.subqueries, db.seed) == (5, 1, 7)
    assert db.min_option_distance == 0.25 and db.drift_fraction == 0.5
    printed = capsys.readouterr().out
    assert printed.startswith("building 5 queries, s=1, seed=7\n")
    assert "  simulating 5 queries x 3 segments" in printed  # progress lines are indented
    assert "queries: 5 (3 segments each)" in printed
    assert printed.rstrip().splitlines()[-5].startswith("  segments fully on the asphalt")


@pytest.mark.parametrize("args", [["--subqueries", "0"], ["--n", "-3"]])
def test_build_queries_refuses_empty_sizes_and_writes_nothing(tmp_path, capsys, args):
    out = tmp_path / "never.npz"
    assert main(["build-queries", *args, "--out", str(out)]) == 2
    assert "--n and --subqueries must be at least 1" in capsys.readouterr().err
    assert not out.exists()


def test_build_queries_rejects_non_numeric_arguments(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["build-queries", "--n", "many"])
    assert exc.value.code == 2
    assert "invalid int value: 'many'" in capsys.readouterr().err
