"""Evidence columns of simulation runs: the study's draws unchanged, replayable per truth."""

import csv
import json

import numpy as np

from app.cli import main
from app.core.experiment import ExperimentConfig, random_feature_database, run_experiment
from app.core.model import ModelSpec

SPEC = ModelSpec.create(2, 2, 2)
FEATURES = random_feature_database(300, SPEC, np.random.default_rng(0))
EVIDENCE = ("log_evidence", "log_evidence_one_mode", "log_evidence_no_switch")


def run(evidence, queries=5, truths=2, seed=3):
    config = ExperimentConfig(
        user="noisy",
        queries=queries,
        truths=truths,
        samples=200,
        seed=seed,
        threads=1,
        sampler_options={"mode_jumps": True},
        evidence=evidence,
    )
    return run_experiment(FEATURES, SPEC, config)


def test_the_evidence_changes_nothing_the_study_model_does():
    with_ev, without = run(True), run(False)
    for a, b in zip(with_ev, without, strict=True):
        same = [k for k in b if not k.endswith("_seconds")]
        np.testing.assert_equal({k: a[k] for k in same}, {k: b[k] for k in same})
        assert all(k in a for k in (*EVIDENCE, "log_bf_one_mode", "log_bf_no_switch"))
        assert a["log_bf_one_mode"] == a["log_evidence"] - a["log_evidence_one_mode"]
    first = [r for r in with_ev if r["iteration"] == 0]
    assert all(r[k] == 0.0 for r in first for k in EVIDENCE)  # no answers: p(D) = 1
    later = [r for r in with_ev if r["iteration"] > 0]
    assert all(r[k] < 0 for r in later for k in EVIDENCE)


def test_every_truths_evidence_replays():
    rows, again = run(True, queries=4, truths=2), run(True, queries=4, truths=2)
    for col in ("log_evidence", "log_bf_one_mode", "log_bf_no_switch"):
        assert [r[col] for r in rows] == [r[col] for r in again]
    assert len({r["log_bf_no_switch"] for r in rows if r["iteration"] == 4}) == 2


def test_simulate_writes_the_columns_and_can_skip_them(tmp_path):
    base = "simulate --queries 3 --truths 2 --samples 200 --threads 1 --database-size 300"
    on, off = tmp_path / "on", tmp_path / "off"
    assert main([*base.split(), "--out", str(on), "--quiet"]) == 0
    assert main([*base.split(), "--no-evidence", "--out", str(off), "--quiet"]) == 0
    with (on / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert all(np.isfinite(float(r["log_bf_no_switch"])) for r in rows)
    assert json.loads((on / "config.json").read_text())["evidence"] == 1
    with (off / "results.csv").open() as fh:
        header = next(csv.reader(fh))
    assert "log_evidence" not in header and "r_w1" in header
