"""CPU of one SMC update as the study server runs it, old and new code interleaved (not a test).

Replays a participant's answers to n − 1 queries of the default study (k = 2, s = 2, M = 1000,
the default 10 000-query database), stores the sampler as a snapshot, and times the job's
update half after the n-th answer: ``snapshots.decode_state``, ``posterior.advance`` and
``snapshots.encode`` (thread CPU). Each checkout runs in its own worker process (its code on
PYTHONPATH); the workers take turns, one update at a time, so both see the same machine load.

    /work/main/.venv/bin/python scripts/bench_smc_update.py --base /work/wt-base --answers 10 30 50
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
QUERY_DB = ROOT / "data" / "queries-s2-n10000-seed0.npz"


def worker() -> None:
    """Serve update timings: read 'n participant' lines, answer with the thread CPU (s)."""
    import numpy as np

    from app.driving.querydb import QueryDatabase
    from app.study.config import StudyConfig
    from app.study.learning import posterior as post
    from app.study.learning import snapshots

    db = QueryDatabase.load(QUERY_DB)
    config = StudyConfig()
    spec = config.model_spec()
    prior = post.study_prior(spec, None, config.prior_bound)
    rows: dict[tuple[int, int], tuple] = {}
    print("ready", flush=True)
    for line in sys.stdin:
        n, participant = (int(x) for x in line.split())
        if (n, participant) not in rows:
            rng = np.random.default_rng(participant)
            queries = rng.choice(len(db), n, replace=False)
            answered = [post.AnsweredQuery(int(q), [str(c) for c in rng.choice(["A", "B"], 2)])
                        for q in queries]  # fmt: skip
            smc, posterior = post.recompute(spec, db, participant, 1000, answered[:-1], prior)
            rows[(n, participant)] = (snapshots.encode(smc, posterior, n - 1), answered)
        row, answered = rows[(n, participant)]
        c0 = time.thread_time()
        state = snapshots.decode_state(row)
        smc, posterior = post.advance(spec, db, state, answered, prior)
        snapshots.encode(smc, posterior, n)
        print(json.dumps(time.thread_time() - c0), flush=True)


def start(checkout: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    proc = subprocess.Popen([sys.executable, __file__, "--worker"], cwd=checkout, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def ask(proc: subprocess.Popen, n: int, participant: int) -> float:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(f"{n} {participant}\n")
    proc.stdin.flush()
    return float(json.loads(proc.stdout.readline()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", type=Path, default=Path("/work/wt-base"), help="the old checkout")
    p.add_argument("--new", type=Path, default=ROOT, help="the checkout under test")
    p.add_argument("--answers", type=int, nargs="+", default=[10, 30, 50])
    p.add_argument("--participants", type=int, default=6, help="answer sequences per n")
    p.add_argument("--repeats", type=int, default=5, help="timed updates per sequence")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker()
        return 0
    procs = {"old": start(args.base), "new": start(args.new)}
    try:
        for n in args.answers:
            cpu: dict[str, list[float]] = {"old": [], "new": []}
            for participant in range(args.participants):
                for name in procs:  # the snapshot to continue from, untimed
                    ask(procs[name], n, participant)
                for _ in range(args.repeats):
                    for name, proc in procs.items():
                        cpu[name].append(ask(proc, n, participant))
            old, new = (1000 * statistics.median(cpu[k]) for k in ("old", "new"))
            print(f"update after {n:3d} answers: median CPU old {old:6.1f} ms, new {new:6.1f} ms"
                  f"  ({old / new:.2f}x, {len(cpu['new'])} updates each)")  # fmt: skip
    finally:
        for proc in procs.values():
            assert proc.stdin is not None
            proc.stdin.close()
            proc.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
