"""`rdyn simulate --workers N`, `--scheduler` (a Dask LocalCluster), the per-truth store in
OUT/truths/ (resume, --fresh, a different run refused) and Ctrl-C/SIGTERM, with real
processes; the per-truth results equal the single-process run's and the old loop's
(:func:`app.core.experiment.run_experiment`) on every column but the timings."""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import distributed
import numpy as np
import pytest

from app.cli import build_parser, main
from app.core.acquisition import AlphaTargeting, Screening
from app.core.experiment import ExperimentConfig, run_experiment, truth_seed, truths_seed
from app.experiments import worlds

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"select_seconds", "update_seconds", "evidence_seconds", "optimise_seconds"}
TIMING |= {"elapsed_seconds"}
# Tiny runs: a few seconds each on one core.
BASE = ["simulate", "--samples", "100", "--database-size", "200", "--queries", "4"]
BASE += ["--user", "noisy", "--seed", "5", "--quiet"]


def read(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def untimed(path: Path) -> list[dict]:
    """results.csv without its timing columns."""
    return [{k: v for k, v in row.items() if k not in TIMING} for row in read(path)]


def same_results(a: Path, b: Path) -> None:
    """Two result folders hold the same rows (but timings) and the same last posteriors."""
    assert untimed(a / "results.csv") == untimed(b / "results.csv")
    with np.load(a / "posterior.npz") as pa, np.load(b / "posterior.npz") as pb:
        assert pa.files == pb.files
        for key in pa.files:
            np.testing.assert_array_equal(pa[key], pb[key])


def no_temporary_files(out: Path) -> None:
    assert not [p for p in out.rglob("*") if p.name.startswith(".rdyn-tmp-")]


def test_truth_seed_is_the_spawned_child_of_the_old_loop():
    """truth i's stream is SeedSequence(seed)'s (i + 2)-th spawned child (the first draws the
    truths), whatever the number of truths."""
    for seed in (0, 5, 2**40 + 3):
        parent = np.random.SeedSequence(seed)
        first = parent.spawn(1)[0]
        children = parent.spawn(7)
        assert (truths_seed(seed).generate_state(8) == first.generate_state(8)).all()
        for i, child in enumerate(children):
            mine = truth_seed(seed, i)
            assert (mine.generate_state(8) == child.generate_state(8)).all()
            draws = np.random.default_rng(mine).random(3)
            assert (draws == np.random.default_rng(child).random(3)).all()
    with pytest.raises(ValueError, match="index"):
        truth_seed(0, -1)


def test_workers_give_the_single_process_results_and_the_old_loops(tmp_path):
    """--workers 2 (one selection thread each) = --workers 1 (two threads) row by row; and
    both = run_experiment, the loop the command ran before the per-truth store."""
    args = [*BASE, "--truths", "3", "--mode-bias"]
    assert main([*args, "--workers", "2", "--out", str(tmp_path / "two")]) == 0
    assert main([*args, "--threads", "2", "--out", str(tmp_path / "one")]) == 0
    same_results(tmp_path / "one", tmp_path / "two")
    for name in ("one", "two"):
        found = sorted(p.name for p in (tmp_path / name / "truths").iterdir())
        assert found == ["config.json"] + [
            f"truth-000{i}.{e}" for i in range(3) for e in ("csv", "npz")
        ]
        no_temporary_files(tmp_path / name)
    # The old loop, from the same options.
    ns = build_parser().parse_args([*args, "--out", str(tmp_path / "x")])
    features, spec, _ = worlds.load_world(ns)
    config = ExperimentConfig(
        acquisition="information",
        user="noisy",
        queries=4,
        truths=3,
        samples=100,
        seed=5,
        screen=Screening(),
        sampler_options={"mode_jumps": True},
        evidence=True,
        targeting=AlphaTargeting("all", 8, 0.5, 10.0, 0.8),  # the CLI's defaults
    )
    old = run_experiment(features, spec, config)
    rows = read(tmp_path / "one" / "results.csv")
    assert len(rows) == len(old) == 3 * 5
    for new, before in zip(rows, old, strict=True):
        for key, value in before.items():
            if key not in TIMING:
                assert new[key] == str(value), key


def test_a_run_resumes_from_its_finished_truths_and_refuses_another_runs(tmp_path, capsys):
    out = tmp_path / "run"
    args = [*BASE, "--truths", "3", "--no-evidence", "--out", str(out)]
    assert main(args) == 0
    whole = untimed(out / "results.csv")
    store = out / "truths"
    kept = {p.name: p.read_bytes() for p in store.iterdir()}
    (store / "truth-0001.csv").unlink()  # as if the run had stopped before truth 1 ended
    capsys.readouterr()
    assert main(args) == 0
    assert "resuming: 2 of 3 truths already finished" in capsys.readouterr().err
    assert untimed(out / "results.csv") == whole
    for name in ("truth-0000.csv", "truth-0000.npz", "truth-0002.csv", "truth-0002.npz"):
        assert (store / name).read_bytes() == kept[name]  # not rerun
    rerun = untimed(store / "truth-0001.csv")  # the rows of results.csv, less the constants
    assert rerun == [{k: r[k] for k in rerun[0]} for r in whole if r["truth"] == "1"]
    # Another run's options: refused, naming what differs; nothing is changed.
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    other = [*args, "--samples", "120", "--acquisition", "random"]
    with pytest.raises(
        SystemExit,
        match=r"--acquisition information \(now random\).*--samples 100 \(now 120\).*--fresh",
    ):
        main(other)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # Speed options are not part of the run: resumed, with every truth finished.
    assert main([*args, "--workers", "2", "--threads", "1"]) == 0
    assert "resuming: 3 of 3" in capsys.readouterr().err
    # --fresh discards the finished truths and runs them all.
    assert main([*other, "--fresh"]) == 0
    assert "resuming" not in capsys.readouterr().err
    assert {r["acquisition"] for r in read(out / "results.csv")} == {"random"}
    assert len(read(store / "truth-0002.csv")) == 5


def test_progress_reports_finished_truths_and_an_eta(tmp_path, capsys):
    args = [a for a in BASE if a != "--quiet"]
    assert main([*args, "--truths", "2", "--no-evidence", "--out", str(tmp_path / "p")]) == 0
    err = capsys.readouterr().err
    assert "1/2 truths finished" in err and "2/2 truths finished" in err
    assert "s/truth eta " in err


def interrupt_then_finish(tmp_path: Path, where: list[str], sig: int) -> None:
    """A real `python -m app.cli simulate` running its truths ``where`` (--workers 2, or
    --scheduler ADDRESS), signalled once a truth is written: exit 130, the finished truths
    whole, results for them; the same command finishes the rest and gives the results of an
    uninterrupted --workers 1 run."""
    out = tmp_path / "run"
    args = [*BASE, "--truths", "6", "--queries", "8", "--no-evidence"]
    command = [sys.executable, "-m", "app.cli", *args, *where, "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 120
    while not list((out / "truths").glob("truth-*.csv")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no truth finished in time"
        time.sleep(0.02)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    finished = sorted(int(p.stem[-4:]) for p in (out / "truths").glob("truth-*.csv"))
    assert 1 <= len(finished) < 6
    assert f"interrupted: {len(finished)} of 6 truths finished; run the same command" in err
    for i in finished:  # whole files
        rows = read(out / "truths" / f"truth-{i:04d}.csv")
        assert [r["iteration"] for r in rows] == [str(n) for n in range(9)]
        with np.load(out / "truths" / f"truth-{i:04d}.npz") as kept:
            assert kept["samples"].shape == (100, 15) and kept["asked"].shape == (8,)
    assert sorted({int(r["truth"]) for r in read(out / "results.csv")}) == finished
    assert json.loads((out / "config.json").read_text())["finished_truths"] == len(finished)
    no_temporary_files(out)
    # The same command again: only the rest, and the uninterrupted run's results.
    rerun = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert f"resuming: {len(finished)} of 6 truths already finished" in rerun.stderr
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    same_results(out, tmp_path / "whole")
    assert "finished_truths" not in json.loads((out / "config.json").read_text())


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupting_workers_keeps_the_finished_truths_and_the_rerun_finishes(tmp_path, sig):
    interrupt_then_finish(tmp_path, ["--workers", "2"], sig)


def test_a_dask_cluster_gives_the_single_process_results_and_resumes(tmp_path):
    """--scheduler on a LocalCluster of two worker processes: the per-truth results of
    --workers 1; interrupted, it keeps the finished truths and the rerun finishes the rest,
    as with --workers."""
    args = [*BASE, "--truths", "3", "--no-evidence"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        address = cluster.scheduler_address
        assert main([*args, "--scheduler", address, "--out", str(tmp_path / "cluster")]) == 0
        same_results(tmp_path / "one", tmp_path / "cluster")
        interrupt_then_finish(tmp_path / "interrupted", ["--scheduler", address], signal.SIGINT)


def test_an_unreachable_scheduler_is_refused_naming_it(tmp_path):
    import socket

    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    args = [*BASE, "--scheduler", address, "--scheduler-timeout", "1", "--out", str(tmp_path / "x")]
    with pytest.raises(
        SystemExit, match=f"cannot reach the Dask scheduler at {address} within 1 s"
    ):
        main(args)
    assert not (tmp_path / "x").exists()


def test_the_study_servers_screening_is_the_default(tmp_path):
    """No --screen: Screening's defaults (the study's screen_particles:screen_candidates),
    recorded; the same results as asking for them; --screen 0 scores everything, "0"."""
    from app.study.config import StudyConfig

    study = StudyConfig()
    assert (study.screen_particles, study.screen_candidates) == (
        Screening().particles,
        Screening().candidates,
    )
    expect = f"{Screening().particles}:{Screening().candidates}"
    args = [*BASE, "--truths", "1", "--samples", "200", "--database-size", "300", "--no-evidence"]
    runs = {"default": [], "explicit": ["--screen", expect], "none": ["--screen", "0"]}
    for name, extra in runs.items():
        assert main([*args, *extra, "--out", str(tmp_path / name)]) == 0
    screen = {n: json.loads((tmp_path / n / "config.json").read_text())["screen"] for n in runs}
    assert screen == {"default": expect, "explicit": expect, "none": "0"}
    assert {r["screen"] for r in read(tmp_path / "none" / "results.csv")} == {"0"}
    same_results(tmp_path / "default", tmp_path / "explicit")
    help_text = build_parser()._subparsers._group_actions[0].choices["simulate"].format_help()
    assert f"default {expect}" in " ".join(help_text.split())


def test_the_fingerprint_leaves_out_speed_and_place_options():
    from app.experiments.runner import NOT_RESULTS, fingerprint

    ns = argparse.Namespace(samples=100, workers=4, threads=1, out=Path("a"), database=Path("b"))
    finger = fingerprint(ns, {"database": "db"})
    assert finger == {"options": {"database": "b", "samples": 100}, "database": "db"}
    assert {"workers", "threads", "quiet", "scheduler", "out", "fresh"} <= NOT_RESULTS
