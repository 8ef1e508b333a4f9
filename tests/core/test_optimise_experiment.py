"""Optimised queries in an experiment (ExperimentConfig.optimise, rdyn simulate --optimise):
the rows, the guarantee against the start, the replay from a seed, and bad settings refused."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.core.acquisition import AlphaTargeting, Screening
from app.core.experiment import ExperimentConfig, random_feature_database, run_truth
from app.core.model import ModelSpec
from app.core.optimise import QueryOptimisation
from app.core.users import draw_ground_truth

SPEC = ModelSpec.create(2, 3, 2)


def run(seed, optimise):
    rng = np.random.default_rng(seed)
    feats = random_feature_database(120, SPEC, rng)
    truth = draw_ground_truth(SPEC, rng)
    config = ExperimentConfig(
        user="noisy",
        queries=5,
        samples=160,
        threads=1,
        screen=Screening(32, 16),
        optimise=optimise,
    )
    return run_truth(feats, truth, SPEC, config, np.random.default_rng(seed + 1))


def test_rows_record_the_optimised_score_against_its_start_and_replay_from_a_seed():
    options = QueryOptimisation(starts=2, particles=40, iterations=15)
    rows = run(3, options)
    assert len(rows) == 6 and np.isnan(rows[0]["start_score"])
    for row in rows[1:]:
        assert 0 <= row["query"] < 120  # the database query the optimised one started from
        assert row["score"] >= row["start_score"] - 1e-12
        assert 0 < row["optimise_seconds"] <= row["select_seconds"]
        assert row["optimise_evaluations"] >= 2  # at least one per start
    assert any(row["score"] > row["start_score"] + 1e-3 for row in rows[1:])
    again = run(3, options)
    keys = ("query", "score", "start_score", "r_w1", "r_alpha1", "naming_certainty")
    assert [[r[k] for k in keys] for r in rows[1:]] == [[r[k] for k in keys] for r in again[1:]]
    plain = run(3, None)  # the database's path has no optimisation columns
    assert "start_score" not in plain[1] and "optimise_seconds" not in plain[0]


@pytest.mark.parametrize(
    "config",
    [
        {"acquisition": "volume"},
        {"acquisition": "random"},
        {"targeting": AlphaTargeting("alpha")},
    ],
)
def test_optimisation_needs_information_gain_about_every_parameter(config):
    with pytest.raises(ValueError, match="query optimisation needs information gain"):
        ExperimentConfig(optimise=QueryOptimisation(), **config)


def test_simulate_with_optimise_writes_the_setting_and_the_columns(tmp_path):
    out = tmp_path / "opt"
    args = ["simulate", "--queries", "3", "--truths", "1", "--samples", "120", "--quiet"]
    args += ["--database-size", "100", "--screen", "32:16", "--threads", "1"]
    assert main([*args, "--optimise", "2:0:10", "--out", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["optimise"] == "2:0:10"
    with (out / "results.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["optimise"] for r in rows} == {"2:0:10"}
    assert all(float(r["score"]) >= float(r["start_score"]) - 1e-12 for r in rows[1:])


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--optimise", "3:256"], "STARTS:PARTICLES:ITERATIONS"),
        (["--optimise", "0:256:50"], "STARTS:PARTICLES:ITERATIONS"),
        (["--optimise", "3:-1:50"], "STARTS:PARTICLES:ITERATIONS"),
        (["--optimise", "3:256:50", "--acquisition", "volume"], "--acquisition information"),
        (["--optimise", "3:256:50", "--weak-answers"], "binary answer model"),
        (["--optimise", "3:256:50", "--lapse", "0.05"], "binary answer model"),
        (["--optimise", "3:256:50", "--target", "naming"], "--target all"),
        (["--optimise", "3:256:50", "--world", "driving", "--database", "{db}"], "rendered clip"),
    ],
)
def test_bad_optimise_settings_are_refused_before_anything_is_written(tmp_path, extra, message):
    db = tmp_path / "db.npz"  # any existing file: the refusal comes before it is read
    db.write_bytes(b"")
    extra = [e.replace("{db}", str(db)) for e in extra]
    with pytest.raises(SystemExit, match=message):
        main(["simulate", "--queries", "2", "--out", str(tmp_path / "x"), "--quiet", *extra])
    assert not (tmp_path / "x").exists()


def test_the_comparison_script_runs_at_test_size(tmp_path):
    """scripts/query_optimisation.sh with one truth and two queries: the three runs of a
    seed on the same truths, and the summary with both r tables and the paired leads."""
    root = Path(__file__).resolve().parents[2]
    rdyn = tmp_path / "rdyn"  # this checkout's CLI, whatever the installed script imports
    rdyn.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m app.cli "$@"\n')
    rdyn.chmod(0o755)
    out = tmp_path / "out"
    env = {"QUERIES": "2", "SAMPLES": "80", "DATABASE_SIZE": "150", "LARGE": "400"}
    env |= {"OPTIMISE": "1:0:5", "RDYN": str(rdyn), "PYTHONPATH": str(root)}
    subprocess.run(
        ["bash", str(root / "scripts" / "query_optimisation.sh"), "1", "7", str(out)],
        cwd=root,
        env={**os.environ, **env},
        check=True,
        capture_output=True,
        timeout=600,
    )
    for name in ("db150", "db400", "optimised"):
        assert (out / "s7" / name / "results.csv").exists()
    assert json.loads((out / "s7" / "optimised" / "config.json").read_text())["optimise"]
    summary = (out / "summary.md").read_text()
    assert "### r as reported" in summary and "### r up to naming" in summary
    assert summary.count("lead over db150, paired by truth") == 2
    assert summary.count("| optimised | w1 |") == 4 and summary.count("| db400 | alpha1 |") == 4
