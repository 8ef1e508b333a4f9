"""scripts/soak.py end to end: a short soak against a real `rdyn serve` (SQLite, loopback)."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from app.driving.querydb import build_query_database

ROOT = Path(__file__).resolve().parents[1]


def soak(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "soak.py"), *args],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": path},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def query_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("querydb") / "queries-s2-n300-seed0.npz"
    build_query_database(300, 2, 0).save(path)
    return path


def test_a_short_soak_writes_samples_windows_plot_and_leaves_no_process(
    tmp_path: Path, query_db: Path
) -> None:
    out = tmp_path / "soak"
    args = "--participants 2 --queries 1 --ratings 1 --pause 0.2 0.5 --rating-pause 0.3 0.6"
    args += " --duration 20 --sample-seconds 2 --window-seconds 10 --warmup-seconds 6"
    args += " --join-seconds 1 --samples 200"
    done = soak([*args.split(), "--query-db", str(query_db), "--out", str(out)], timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr[-4000:]

    with (out / "samples.csv").open(newline="") as fh:
        samples = list(csv.DictReader(fh))
    assert len(samples) >= 5
    assert all(float(s["rss_mb"]) > 0 and int(s["fds"]) > 0 for s in samples)
    assert all(int(s["processes"]) >= 1 for s in samples)
    assert float(samples[-1]["t_s"]) >= 18  # sampled for the whole run
    with (out / "windows.csv").open(newline="") as fh:
        windows = list(csv.DictReader(fh))
    assert [w["window"] for w in windows] == ["0", "1"]
    assert sum(int(w["answer_n"]) for w in windows) > 0
    assert (out / "soak.png").stat().st_size > 10_000
    with (out / "processes.csv").open(newline="") as fh:
        processes = list(csv.DictReader(fh))
    assert {p["t_s"] for p in processes} == {s["t_s"] for s in samples}
    assert all(float(p["rss_mb"]) > 0 for p in processes)

    summary = json.loads((out / "summary.json").read_text())
    assert summary["exactly_once"] is True
    checks = summary["checks"]
    assert checks["acknowledged"] == checks["stored"] > 0
    assert checks["rated items stored"] == summary["rating_items_answered"] > 0
    assert summary["processes_seen"] >= 1 and summary["processes_left"] == []
    assert summary["sessions_started"] > 2  # participants who finished were replaced
    text = (out / "summary.txt").read_text()
    assert "every acknowledged answer stored exactly once: yes" in text
    assert "processes of the server left after stop: 0 of" in text
    assert text.strip() in done.stdout


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--duration", "0"),
        ("--sample-seconds", "-1"),
        ("--warmup-seconds", "30"),
        ("--priority", "20"),
    ],  # fmt: skip
)
def test_a_bad_option_is_one_clear_error_and_starts_nothing(
    tmp_path: Path, option: str, value: str
) -> None:
    out = tmp_path / "soak"
    done = soak(["--duration", "20", option, value, "--out", str(out)], timeout=120)
    assert done.returncode == 2
    assert option in done.stderr.splitlines()[-1]
    assert not out.exists()
