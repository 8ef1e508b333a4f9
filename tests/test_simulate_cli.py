"""`rdyn simulate` and `rdyn summarize` end to end (in-process, real files)."""

import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main

ROOT = Path(__file__).resolve().parents[1]


def read(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def run_script(script: str, args: list[str], env: dict[str, str], timeout: int) -> None:
    """Run ``scripts/<script> ARGS`` with the environment plus ``env`` and the venv's rdyn."""
    rdyn = str(Path(sys.executable).parent / "rdyn")
    subprocess.run(
        ["bash", str(ROOT / "scripts" / script), *args],
        cwd=ROOT,
        env={**os.environ, "RDYN": rdyn, **env},
        check=True,
        capture_output=True,
        timeout=timeout,
    )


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
        (["--prior-bound", "0"], "prior-bound must be a positive number"),
        (["--prior-bound", "nan"], "prior-bound must be a positive number"),
        (["--stop-information", "-1"], "stop-information.*>= 0"),
        (["--stop-alpha-sd", "inf"], "stop-alpha-sd.*>= 0"),
        (["--stop-alpha-sd", "1", "--min-queries", "0"], "min_queries >= 1"),
        (
            ["--stop-information", "0.1", "--acquisition", "volume"],
            "needs --acquisition information",
        ),
        (["--lapse", "1"], "lapse rate must be in"),
        (["--lapse", "-0.1"], "lapse rate must be in"),
        (["--weak-answers", "--delta", "0"], "threshold must be > 0"),
        (["--user-lapse", "1.5"], "user-lapse must be in"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "--workers and --scheduler"),
        (["--scheduler-timeout", "0"], "scheduler-timeout must be > 0"),
        (["--samples", "150"], "--samples 150 with --sampler smc: .*multiple of populations"),
        (["--samples", "0", "--sampler", "mh", "--no-evidence"], "--samples must be >= 1"),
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


@pytest.mark.parametrize("bias", [False, True])
def test_learning_quality_machinery_end_to_end(tmp_path, capsys, bias):
    """Test-sized learning-quality run: seeded simulate (bias off and on), summarize with the
    worst truth, wall times and per-truth curves, and diagnose from the kept posteriors."""
    base = ["simulate", "--queries", "5", "--truths", "3", "--samples", "200", "--quiet"]
    base += ["--database-size", "300", "--seed", "11"] + (["--mode-bias"] if bias else [])
    for acq in ("information", "random"):
        assert main([*base, "--acquisition", acq, "--out", str(tmp_path / acq)]) == 0
    rows = read(tmp_path / "information" / "results.csv")
    assert len(rows) == 3 * 6 and all(float(r["elapsed_seconds"]) >= 0 for r in rows)
    assert {r["mode_bias"] for r in rows} == {"1" if bias else "0"}
    assert ("r_alpha1_b" in rows[0] and "b1_mean" in rows[0]) == bias
    if bias:
        assert all(abs(float(r["b1_mean"])) <= 3.0 for r in rows)
        assert len({r["b1_true"] for r in rows}) == 3  # each truth has its own bias
    # Seeded: the same command gives the same learning curves.
    assert main([*base, "--acquisition", "information", "--out", str(tmp_path / "again")]) == 0
    again = read(tmp_path / "again" / "results.csv")
    assert [r["r_w1"] for r in again] == [r["r_w1"] for r in rows]
    post = np.load(tmp_path / "information" / "posterior.npz")
    P = 15 + (1 if bias else 0)
    assert post["samples"].shape == (3, 200, P) and post["asked"].shape == (3, 5)
    assert (tmp_path / "information" / "truths.png").stat().st_size > 10_000
    capsys.readouterr()
    curves = tmp_path / "curves.png"
    runs = [str(tmp_path / "information"), str(tmp_path / "random")]
    assert main(["summarize", *runs, "--at", "2,5", "--curves", str(curves)]) == 0
    text = capsys.readouterr().out
    assert "worst truth" in text and "| information | w1 | 3 |" in text and ", #" in text
    assert "| random | 3 |" in text and "elapsed" in text  # the wall-time table
    assert curves.stat().st_size > 10_000
    # The paired lead over random, against a hand computation from the two CSVs.
    assert main(["summarize", *runs, "--at", "2,5", "--against", runs[1]]) == 0
    text = capsys.readouterr().out
    rand = {
        (r["truth"], r["iteration"]): float(r["r_alpha1"])
        for r in read(tmp_path / "random" / "results.csv")
    }
    diffs = [float(r["r_alpha1"]) - rand[(r["truth"], "5")] for r in rows if r["iteration"] == "5"]
    mean = sum(diffs) / 3
    se = (sum((d - mean) ** 2 for d in diffs) / 2 / 3) ** 0.5
    ahead = sum(d > 0 for d in diffs)
    assert "lead over random, paired by truth" in text
    lead = text.split("lead over random")[1].split("| run | truths |")[0].splitlines()
    row = next(x for x in lead if x.startswith("| information | alpha1 | 3 |"))
    assert row.endswith(f"| {mean:+.2f} ± {se:.2f} ({ahead}/3) |")
    assert not any(x.startswith("| random |") for x in lead)  # the baseline is not led over
    # Other truths cannot be paired: refused with a clear message.
    other = tmp_path / "other"
    shutil.copytree(tmp_path / "random", other)
    with np.load(other / "posterior.npz") as post:
        kept = {k: post[k] for k in post.files}
    kept["truths"] = kept["truths"] + 1.0
    np.savez(other / "posterior.npz", **kept)
    with pytest.raises(SystemExit, match="not run on the same truths"):
        main(["summarize", runs[0], "--against", str(other)])
    assert main(["diagnose", str(tmp_path / "information"), "--all"]) == 0
    records = json.loads((tmp_path / "information" / "diagnosis.json").read_text())
    assert [r["truth"] for r in records] == [0, 1, 2]
    assert all(
        r["verdict"]
        in ("none", "unidentifiable", "label switching", "mode collapse", "alpha at prior")
        for r in records
    )
    assert "| truth |" in capsys.readouterr().out
    assert main(["summarize", runs[0], "--exclude-unidentifiable"]) == 0
    assert "- information: diagnosed truths (rdyn diagnose): #0 " in capsys.readouterr().out
    assert main(["diagnose", str(tmp_path / "information"), "--below", "-2"]) == 0
    assert "no truth" in capsys.readouterr().out
    # r up to naming: a column per parameter, the same as diagnose's, tabulated instead of r
    # with --up-to-naming; a run without the columns is refused.
    for row in rows:
        assert {"rn_w1", "rn_w2", "rn_alpha1"} <= set(row) and -1 <= float(row["rn_w1"]) <= 1
    assert main(["diagnose", str(tmp_path / "information"), "--all"]) == 0
    text = capsys.readouterr().out
    assert "r up to naming" in text and "learned up to the naming of their modes" in text
    records = json.loads((tmp_path / "information" / "diagnosis.json").read_text())
    last = {int(r["truth"]): r for r in rows if int(r["iteration"]) == 5}
    for rec in records:
        for c in ("w1", "w2", "alpha1"):
            assert rec["r_up_to_naming"][c] == pytest.approx(float(last[rec["truth"]][f"rn_{c}"]))
        # the naming: its entropy (at most ln 2 for two modes) and the best query's information
        assert 0.0 <= rec["naming_entropy"] <= np.log(2) + 1e-9
        assert 0.0 <= rec["naming_median_information"] <= rec["naming_best_information"]
        assert rec["naming_best_information"] <= rec["naming_entropy"] + 1e-6
        assert sum(rec["naming_shares"]) == pytest.approx(1.0)
    assert main(["summarize", *runs, "--at", "5", "--up-to-naming", "--against", runs[1]]) == 0
    named = capsys.readouterr().out
    mean_rn = np.mean([float(r["rn_w1"]) for r in last.values()])
    assert f"{mean_rn:.2f}" in named.split("| information | w1 |")[1].split("\n")[0]
    old = tmp_path / "old"
    old.mkdir()
    with (tmp_path / "random" / "results.csv").open(newline="") as f:
        table = list(csv.reader(f))
    keep = [i for i, c in enumerate(table[0]) if not c.startswith("rn_")]
    with (old / "results.csv").open("w", newline="") as f:
        csv.writer(f).writerows([[row[i] for i in keep] for row in table])
    with pytest.raises(SystemExit, match="no r up to naming"):
        main(["summarize", str(old), "--up-to-naming"])


def test_mode_bias_needs_two_modes_and_reads_truth_biases(tmp_path):
    with pytest.raises(SystemExit, match="at least 2 modes"):
        main(["simulate", "--modes", "1", "--mode-bias", "--out", str(tmp_path / "x"), "--quiet"])
    path = tmp_path / "truths.json"
    path.write_text(
        json.dumps([{"w": [[1, 0, 0], [0, 1, 0]], "alpha": [[0.5, 0, 0]], "bias": [1.4]}])
    )
    out = tmp_path / "b"
    args = ["simulate", "--features", "3", "--queries", "2", "--samples", "100", "--quiet"]
    args += ["--mode-bias", "--truths-file", str(path), "--database-size", "100", "--out", str(out)]
    assert main(args) == 0
    assert {float(r["b1_true"]) for r in read(out / "results.csv")} == {1.4}


def test_paper_experiments_script_takes_truths_and_seed(tmp_path):
    """scripts/paper_experiments.sh TRUTHS SEED OUT at test size (env overrides)."""
    env = {"QUERIES": "3", "DATABASE_SIZE": "150", "SAMPLES": "100"}
    env |= {"SAMPLERS": "smc", "MODE_BIAS": "1", "TARGET": "naming"}
    out = tmp_path / "paper"
    run_script("paper_experiments.sh", ["2", "5", str(out)], env, timeout=600)
    summary = (out / "summary.md").read_text()
    assert "Seed 5, 2 truths, 3 queries" in summary and "| smc-information | w1 | 2 |" in summary
    assert "alpha1_b" in summary and (out / "truths.png").exists()
    assert "## smc-information" in (out / "diagnosis.md").read_text()
    meta = json.loads((out / "smc-random" / "config.json").read_text())
    assert meta["seed"] == 5 and meta["truths"] == 2 and meta["mode_bias"] == 1
    assert meta["alpha_target"] == "naming" and "target of information gain: naming" in summary


def test_driving_experiments_script_takes_truths_seed_and_out(tmp_path):
    """scripts/driving_experiments.sh TRUTHS SEED OUT at test size: summaries with per-truth
    curves, a diagnosis report, and every run on the given seed and truth count."""
    db = tmp_path / "q.npz"
    assert main(["build-queries", "--n", "120", "--seed", "3", "--out", str(db)]) == 0
    env = {"QUERIES": "3", "SAMPLES": "100", "JOBS": "1", "DB": str(db)}
    out = tmp_path / "driving"
    run_script("driving_experiments.sh", ["2", "4", str(out)], env, timeout=900)
    summary = (out / "summary.md").read_text()
    assert "Seed 4, 2 truths, 3 queries (H3: 3), M = 100" in summary
    assert "| oracle-information | w1 | 2 |" in summary and "| noisy-p0.7 | alpha1 | 2 |" in summary
    for name in ("h1-oracle", "h2-noisy", "h3-mode-likelihood"):
        assert (out / f"{name}-truths.png").stat().st_size > 5_000
    diagnosis = (out / "diagnosis.md").read_text()
    assert "## oracle-information" in diagnosis and "## noisy-p0.3" in diagnosis
    for run in ("oracle-random", "noisy-p0.5"):
        meta = json.loads((out / run / "config.json").read_text())
        assert meta["seed"] == 4 and meta["truths"] == 2 and meta["samples"] == 100
        assert (out / run / "diagnosis.json").exists()


def test_mode_jumps_are_the_smc_default_and_can_be_turned_off(tmp_path):
    """Without the flag the SMC jumps (issue 15) and the MH does not; --no-mode-jumps turns
    them off; config.json says which ran."""
    base = ["simulate", "--queries", "2", "--truths", "1", "--samples", "200", "--quiet"]
    base += ["--database-size", "100"]
    cases = {"default": [], "off": ["--no-mode-jumps"], "mh": ["--sampler", "mh"]}
    for name, extra in cases.items():
        assert main([*base, *extra, "--out", str(tmp_path / name)]) == 0
    recorded = {n: json.loads((tmp_path / n / "config.json").read_text()) for n in cases}
    assert {n: m["mode_jumps"] for n, m in recorded.items()} == {"default": 1, "off": 0, "mh": 0}


def test_mode_jumps_and_alpha_targeting_run_and_are_recorded(tmp_path):
    """--mode-jumps and --target auto at test size: recorded in config.json and per row."""
    out = tmp_path / "jumps"
    args = ["simulate", "--queries", "4", "--truths", "1", "--samples", "200", "--quiet"]
    args += ["--database-size", "150", "--mode-jumps", "--target", "alpha", "--out", str(out)]
    assert main(args) == 0
    meta = json.loads((out / "config.json").read_text())
    assert meta["mode_jumps"] == 1 and meta["alpha_target"] == "alpha"
    assert meta["alpha_groups"] == 8 and meta["alpha_ratio"] == 0.5
    rows = read(out / "results.csv")
    assert [r["target"] for r in rows] == ["", "alpha", "alpha", "alpha", "alpha"]
    assert all(int(r["mode_jumps"]) >= 0 for r in rows)
    with pytest.raises(SystemExit, match="needs --sampler smc"):
        main(args[:-1] + [str(tmp_path / "mh"), "--sampler", "mh"])
    with pytest.raises(SystemExit, match="groups >= 2"):
        main(args[:-1] + [str(tmp_path / "g"), "--alpha-groups", "1"])
    with pytest.raises(SystemExit, match="ratio > 0"):
        main(args[:-1] + [str(tmp_path / "r"), "--target", "auto", "--alpha-ratio", "0"])
    assert not (tmp_path / "mh").exists() and not (tmp_path / "r").exists()  # nothing written


def test_naming_targeting_runs_and_is_recorded(tmp_path):
    """--target naming at test size: the settings in config.json, the target per row (the
    naming only once the modes are learned up to it, so "all" or "naming"); bad settings are
    refused before anything is written."""
    out = tmp_path / "naming"
    args = ["simulate", "--queries", "6", "--truths", "1", "--samples", "200", "--quiet"]
    args += ["--database-size", "150", "--target", "naming", "--naming-weight", "5"]
    assert main([*args, "--naming-concentration", "0.01", "--out", str(out)]) == 0
    meta = json.loads((out / "config.json").read_text())
    assert meta["alpha_target"] == "naming" and meta["naming_weight"] == 5.0
    assert meta["naming_concentration"] == 0.01
    targets = [r["target"] for r in read(out / "results.csv")]
    assert targets[0] == "" and set(targets[1:]) <= {"all", "naming"} and "naming" in targets
    for bad in (["--naming-weight", "0"], ["--naming-concentration", "2"]):
        with pytest.raises(SystemExit, match="naming targeting needs"):
            main([*args, *bad, "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()


def test_the_prior_bound_is_used_and_recorded(tmp_path):
    """--prior-bound B: every kept posterior sample has ‖w_j‖, ‖α‖ ≤ B, and config.json says
    B (the default, priors.DEFAULT_BOUND, when not given; rdyn diagnose reads it back)."""
    from app.core.priors import DEFAULT_BOUND

    base = ["simulate", "--queries", "3", "--truths", "2", "--samples", "200", "--quiet"]
    base += ["--database-size", "200", "--acquisition", "random"]
    for bound, name in ((2.0, "two"), (None, "default")):
        extra = [] if bound is None else ["--prior-bound", str(bound)]
        assert main([*base, *extra, "--out", str(tmp_path / name)]) == 0
        meta = json.loads((tmp_path / name / "config.json").read_text())
        expect = DEFAULT_BOUND if bound is None else bound
        assert meta["prior_bound"] == expect
        samples = np.load(tmp_path / name / "posterior.npz")["samples"].astype(float)
        norms = np.linalg.norm(samples.reshape(2, 200, 3, 5), axis=-1)
        assert norms.max() <= expect * (1 + 1e-6) and norms.max() > 0.8 * expect
    assert main(["diagnose", str(tmp_path / "two"), "--all"]) == 0


def test_lapses_and_weak_answers_are_used_and_recorded(tmp_path):
    """--user-lapse, --lapse EPS and --weak-answers --delta D reach the user and the model:
    with a large δ the noisy user answers most sub-queries "about the same"."""
    base = ["simulate", "--queries", "4", "--truths", "2", "--samples", "200", "--quiet"]
    base += ["--database-size", "300", "--user", "noisy", "--screen", "32:16"]
    weak = ["--weak-answers", "--delta", "3", "--lapse", "0.1", "--user-lapse", "0.2"]
    assert main([*base, *weak, "--out", str(tmp_path / "weak")]) == 0
    rows = read(tmp_path / "weak" / "results.csv")
    assert {r["lapse"] for r in rows} == {"0.1"} and {r["user_lapse"] for r in rows} == {"0.2"}
    assert {r["weak_threshold"] for r in rows} == {"3.0"}
    same = [int(r["same_answers"]) for r in rows if r["iteration"] != "0"]
    assert len(same) == 8 and np.mean(same) / 2 > 0.5  # P(same) ≈ 0.8 here
    assert all(-1.0 <= float(r["r_w1"]) <= 1.0 for r in rows)
    assert main([*base, "--out", str(tmp_path / "plain")]) == 0
    plain = read(tmp_path / "plain" / "results.csv")
    assert "same_answers" not in plain[0] and plain[0]["lapse"] == "0.0"
    assert plain[0]["weak_threshold"] == ""


def test_answer_model_experiments_script_runs_every_setting(tmp_path):
    out = tmp_path / "answers"
    env = {"QUERIES": "2", "DATABASE_SIZE": "200", "SAMPLES": "40", "SCREEN": "16:8"}
    run_script("answer_model_experiments.sh", ["2", "7", str(out)], env, timeout=600)
    runs = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert runs == sorted(
        ["noisy", "noisy-same", "noisy-eps0.05", "noisy-eps0.1", "lapse0.1", "lapse0.2"]
        + ["lapse0.1-eps0.05", "lapse0.1-eps0.1", "lapse0.2-eps0.05", "lapse0.2-eps0.2"]
    )
    same = read(out / "noisy-same" / "results.csv")
    assert same[0]["weak_threshold"] == "0.75" and "same_answers" in same[0]
    assert read(out / "lapse0.2-eps0.2" / "results.csv")[0]["user_lapse"] == "0.2"
    assert "noisy-same" in (out / "summary.md").read_text()


def test_runs_in_folders_of_the_same_name_keep_apart(tmp_path, capsys):
    """`rdyn summarize a/ig b/ig`: two rows each, named by as much of their paths as differs
    (before, the second run replaced the first under the name "ig")."""
    from app.experiments.cli import run_names

    first = tmp_path / "a" / "ig"
    args = ["simulate", "--queries", "4", "--truths", "2", "--samples", "200", "--quiet"]
    main([*args, "--database-size", "300", "--out", str(first)])
    second = tmp_path / "b" / "ig"
    shutil.copytree(first, second)
    capsys.readouterr()
    assert main(["summarize", str(first), str(second), "--at", "4"]) == 0
    table = capsys.readouterr().out
    assert "| a/ig | w1 |" in table and "| b/ig | w1 |" in table
    csvs = [first / "results.csv", second / "results.csv", tmp_path / "c" / "random" / "x.csv"]
    names = run_names([*csvs, first / "results.csv"])
    assert sorted(names.values()) == ["a/ig", "b/ig", "random"]
    # two CSVs in one folder are told apart by their file names; a symlink keeps its name
    (tmp_path / "latest").symlink_to(first)
    two = [first / "results.csv", first / "other.csv", tmp_path / "latest" / "results.csv"]
    assert list(run_names(two).values()) == ["ig/results.csv", "ig/other.csv"]
    assert list(run_names([tmp_path / "latest" / "results.csv"]).values()) == ["latest"]
    shutil.copy(first / "results.csv", first / "other.csv")
    assert main(["summarize", str(first / "results.csv"), str(first / "other.csv")]) == 0
    assert "| ig/other.csv | w1 |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="given twice"):
        main(["summarize", str(first), str(first / "results.csv"), "--at", "4"])


def test_a_stopping_rule_ends_runs_early_and_the_summary_says_where(tmp_path, capsys):
    """--stop-alpha-sd with a threshold no posterior misses after the minimum: every truth
    stops at --min-queries, no row follows, the summary counts the queries used, and the
    asked queries of posterior.npz are padded with -1 where a run stopped."""
    base = ["simulate", "--queries", "6", "--truths", "2", "--samples", "100"]
    base += ["--database-size", "200", "--features", "3", "--quiet"]
    out = tmp_path / "stop"
    args = [*base, "--stop-alpha-sd", "100", "--min-queries", "3", "--out", str(out)]
    assert main(args) == 0
    rows = read(out / "results.csv")
    assert [r["iteration"] for r in rows] == ["0", "1", "2", "3"] * 2
    assert [r["stop"] for r in rows if r["iteration"] == "3"] == ["alpha_sd"] * 2
    printed = capsys.readouterr().out
    assert "queries used: 3.00 ± 0.00" in printed and "stopped by: alpha_sd 2" in printed
    with np.load(out / "posterior.npz") as post:
        assert post["asked"].shape == (2, 3) and (post["asked"] >= 0).all()
    full = tmp_path / "full"
    assert main([*base, "--out", str(full)]) == 0  # no rule: every truth to --queries
    assert [r["iteration"] for r in read(full / "results.csv")].count("6") == 2
    assert "queries used" not in capsys.readouterr().out


def test_issue29_learning_script_runs_and_pools_its_runs(tmp_path):
    """scripts/issue29_learning.sh at test size: the random-features runs and the selector
    that knows the truth on two seeds, pooled into one table by issue29_table.py."""
    out = tmp_path / "i29"
    env = {
        "RUNS": "base optimised weak ceiling",
        "SEEDS": "3 4",
        "TRUTHS": "1",
        "QUERIES": "3",
        "SAMPLES": "40",
        "DATABASE_SIZE": "200",
        "SCREEN": "16:8",
        "PY": sys.executable,
    }
    run_script("issue29_learning.sh", [str(out)], env, timeout=900)
    for name in ("base", "optimised", "weak", "ceiling"):
        for seed in ("3", "4"):
            rows = read(out / f"{name}-{seed}" / "results.csv")
            assert {"r_w1", "rn_alpha1", "naming_certainty"} <= set(rows[0])
    base = read(out / "base-3" / "results.csv")
    assert "log_bf_no_switch" in base[0] and "rplain_w1" in base[0]  # evidence, as stored
    summary = (out / "summary.md").read_text().splitlines()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in summary[2:]}
    assert set(rows) == {"base", "optimised", "weak", "ceiling"}
    assert all(line.split(" | ")[1] == "2" for line in rows.values())  # two truths pooled


def _script_module(name: str):  # noqa: ANN202
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_naming_calibration_counts_a_naming_as_the_truths_own_only_when_it_is():
    """scripts/rating_weights_alignment.py's calibration: samples at the truth are named as the
    truth, samples at the truth with its modes swapped are not; bands pool by certainty."""
    from app.core.model import ModelSpec
    from app.core.naming import relabel
    from app.core.users import draw_ground_truth

    script = _script_module("rating_weights_alignment")
    spec = ModelSpec.create(2, 4, 2)
    truth = draw_ground_truth(spec, np.random.default_rng(3))
    weights = np.full(5, 0.2)
    same = np.repeat(truth[None], 5, axis=0)
    swapped = np.repeat(relabel(truth, spec, (1, 0))[None], 5, axis=0)
    assert script.named_as_truth(same, weights, truth, spec)
    assert not script.named_as_truth(swapped, weights, truth, spec)
    bands = script.calibration(np.array([0.6, 0.95, 0.97, 1.0]), np.array([0.0, 1.0, 0.0, 1.0]))
    assert [(b[0], b[1], b[3]) for b in bands] == [
        ("[0.0, 0.7)", 1, 0.0),
        ("[0.9, 0.99)", 2, 0.5),
        ("[0.99, 1.0]", 1, 1.0),
    ]
    assert bands[1][2] == pytest.approx(0.96)


def test_rating_weights_alignment_script_pools_runs(tmp_path):
    """The script reads several runs' posterior.npz and prints the calibration table."""
    outs = []
    for seed in ("5", "6"):
        out = tmp_path / f"run{seed}"
        args = "simulate --truths 2 --queries 3 --samples 40 --database-size 200 --no-evidence"
        assert main([*args.split(), "--seed", seed, "--out", str(out), "--quiet"]) == 0
        outs.append(str(out / "posterior.npz"))
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "rating_weights_alignment.py"), *outs],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    assert "4 truths: mean naming certainty" in done.stdout
    assert "| naming certainty | truths | mean certainty | named as the truth |" in done.stdout


def test_prior_shape_eval_runs_rdyn_simulates_loop_and_its_priors_keep_the_support(tmp_path):
    """scripts/prior_shape_eval.py: with the default prior a truth's last row is the one
    ``rdyn simulate`` writes for it (the same database, truth and streams); every other prior
    draws inside the support, in the label order, with a finite density there."""
    from app.core.priors import in_support

    script = _script_module("prior_shape_eval")
    out = tmp_path / "sim"
    args = "simulate --truths 2 --queries 2 --samples 40 --database-size 200 --no-evidence"
    assert main([*args.split(), "--user", "noisy", "--seed", "3", "--out", str(out)]) == 0
    cli_last = [r for r in read(out / "results.csv") if r["truth"] == "1" and r["iteration"] == "2"]
    row = script._job(("uniform", 3, 1, "paper", 2, 200, 40))
    for col in ("r_w1", "r_w2", "r_alpha1", "rn_alpha1", "naming_certainty", "query"):
        assert float(row[col]) == pytest.approx(float(cli_last[0][col]), abs=1e-12)
    rng = np.random.default_rng(0)
    for name in script.PRIORS:
        prior = script.make_prior(name)
        draws = prior.sample(rng, 300)
        assert draws.shape == (300, script.SPEC.n_params)
        assert in_support(draws, script.SPEC, 5.0).all()
        assert np.isfinite(prior.log_prob(draws)).all()
    with pytest.raises(SystemExit, match="unknown prior"):
        script.make_prior("flat")


def test_samples_default_by_world_driving_as_a_new_studys(tmp_path):
    """Without --samples the driving world runs M = 2000, a new study's default, and random
    features 1000; config.json records the M used."""
    from app.experiments.worlds import DEFAULT_SAMPLES
    from app.study.config import StudyConfig

    assert DEFAULT_SAMPLES["driving"] == StudyConfig().samples == 2000
    db = tmp_path / "q.npz"
    assert main(["build-queries", "--n", "120", "--seed", "4", "--out", str(db)]) == 0
    base = ["simulate", "--queries", "1", "--truths", "1", "--no-evidence", "--quiet"]
    for world, extra, samples in (
        ("driving", ["--database", str(db)], 2000),
        ("random", ["--database-size", "100"], 1000),
    ):
        out = tmp_path / world
        assert main([*base, "--world", world, *extra, "--out", str(out)]) == 0
        assert json.loads((out / "config.json").read_text())["samples"] == samples
        assert {r["samples"] for r in read(out / "results.csv")} == {str(samples)}
