"""Benchmark of the study server (`make bench`): time from an answer POST to the next step.

In-process app (httpx through Starlette's TestClient, driven by the one API client
``app.web.dryrun.client.ParticipantApi``) on a temporary SQLite file, the default
query database (n = 10 000, built if missing), M = 1000 posterior samples, information gain on
2 selection worker processes. A simulated participant (the better option under a fixed w)
answers 20 hierarchical queries; the last sub-query of each query triggers the posterior update
and the next selection. Prints the median and p90 of both kinds of answers (target: median
≤ 300 ms for the updating answers). Timings are of this machine at this moment: compare
within one run.

``--modes 3 --transition-prior band`` runs the same participant in a study with k = 3 and a
band G (issue 16; the study server builds its model from the study config, so this is the
path a researcher's k = 3 study takes); ``--query-db`` points at another database file of
s = 2 queries (built there if missing).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from sqlalchemy import select

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from bench_study import open_study  # noqa: E402

from app.study.db import make_engine, make_sessionmaker  # noqa: E402
from app.study.models import PosteriorSnapshot, QuerySelection  # noqa: E402
from app.web.app import create_app  # noqa: E402
from app.web.cli import ensure_query_db  # noqa: E402
from app.web.dryrun.client import ParticipantApi  # noqa: E402
from app.web.settings import Settings  # noqa: E402

QUERY_DB = ROOT / "data" / "queries-s2-n10000-seed0.npz"
QUERIES, SAMPLES = 20, 1000


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", type=int, default=2, help="modes k of the study (default 2)")
    parser.add_argument(
        "--transition-prior",
        default="uniform",
        help="uniform, identity or band (default uniform)",
    )
    parser.add_argument("--query-db", type=Path, default=QUERY_DB, help="s = 2 query database")
    parser.add_argument(
        "--prior-bound", type=int, default=5, help="the study's prior_bound (default 5; 1 = before)"
    )
    parser.add_argument(
        "--mode-jumps",
        choices=("yes", "no"),
        default="yes",
        help="the study's mode_jumps (default yes; no = before issue 15's default)",
    )
    args = parser.parse_args()
    query_db = args.query_db.resolve()
    ensure_query_db(query_db)
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.sqlite3"
        config = {
            "modes": args.modes,
            "transition_prior": args.transition_prior,
            "n_queries": QUERIES,
            "n_ratings": 0,
            "samples": SAMPLES,
            "acquisition": "information",
            "query_db": str(query_db),
            "prior_bound": args.prior_bound,
            "mode_jumps": args.mode_jumps,
        }
        open_study(url, config)
        settings = Settings(
            environment="test",
            secret_key="not-a-placeholder",
            database_url=url,
            selection_workers=2,
        )
        with TestClient(create_app(settings)) as client:
            updating, others, start = run_participant(client)
        engine = make_engine(url)
        with make_sessionmaker(engine)() as session:
            update_s = list(session.scalars(select(PosteriorSnapshot.seconds)))[1:]
            select_s = list(session.scalars(select(QuerySelection.seconds)))[1:]
        engine.dispose()
    print(
        f"study server benchmark: k={args.modes}, s=2, G {args.transition_prior}, {QUERIES} "
        f"queries, M={SAMPLES}, information gain, 2 workers, prior bound {args.prior_bound}, "
        f"mode jumps {args.mode_jumps}"
    )
    print(f"  learning starts (prior + first selection): {start * 1000:.0f} ms")
    for name, values in (
        ("answer ending a query (update + select)", updating),
        ("other answers", others),
    ):
        ms = [v * 1000 for v in values]
        print(
            f"  {name:42s} n={len(ms):3d}  median {statistics.median(ms):6.0f} ms"
            f"  p90 {percentile(ms, 90):6.0f} ms  max {max(ms):6.0f} ms"
        )
    print(
        f"  of which SMC update median {statistics.median(update_s) * 1000:.1f} ms, "
        f"selection median {statistics.median(select_s) * 1000:.0f} ms"
    )
    ok = statistics.median(updating) <= 0.300
    print(f"  target median <= 300 ms for updating answers: {'met' if ok else 'NOT met'}")
    return 0


def run_participant(client: TestClient) -> tuple[list[float], list[float], float]:
    participant = ParticipantApi(client, "bench", "bench")
    participant.act("consent", {"agree": True})
    participant.act("advance", {})
    t0 = time.perf_counter()
    state = participant.act("advance", {"choice": "A", "rt_ms": 1000})
    start = time.perf_counter() - t0
    w = np.array([-0.5, -0.6, 0.3, -0.5, 0.2])
    updating, others = [], []
    while state["phase"] == "learning":
        step = state["step"]
        a, b = (np.array(step["options"][k]["features"]["scaled"]) for k in "AB")
        body = {
            "query_index": step["query_index"],
            "subquery": step["subquery"],
            "choice": "A" if w @ a >= w @ b else "B",
            "rt_ms": 2000,
        }
        t0 = time.perf_counter()
        state = participant.act("answers", body)
        elapsed = time.perf_counter() - t0
        (updating if step["subquery"] == 2 else others).append(elapsed)
    assert state["phase"] == "done", state["phase"]
    return updating, others, start


if __name__ == "__main__":
    sys.exit(main())
