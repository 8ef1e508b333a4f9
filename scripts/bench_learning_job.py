"""CPU of one query-ending answer's numerical job in the study server (not a test).

Creates a study (M = 1000, information gain with the default screening, the default
10 000-query database, ``--queries`` queries), then walks ``--participants`` participants
through it with the in-process app (TestClient, ``RDYN_LEARNING_WORKERS=0`` so the job runs in
the request's thread and its thread CPU can be read), and reports the median thread CPU of
``steps.compute_update`` (the whole job), of the SMC update, of the query selection and of the
job outside the selection (the update, the snapshot's encoding and decoding, the evidence after
the last query).

This is the work a learning process does per query-ending answer; ``make bench-load`` runs
it ~7 times per second at the peak of 200 participants answering every 12-18 s.

    .venv/bin/python scripts/bench_learning_job.py --participants 10 --queries 4
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from bench_study import open_study  # noqa: E402

from app.study.learning import posterior as post  # noqa: E402
from app.study.learning import runtime, steps  # noqa: E402
from app.web.app import create_app  # noqa: E402
from app.web.cli import ensure_query_db  # noqa: E402
from app.web.settings import Settings  # noqa: E402

QUERY_DB = ROOT / "data" / "queries-s2-n10000-seed0.npz"


def timed(owner: Any, name: str, key: str, into: dict[str, list[float]]) -> None:  # noqa: ANN401
    """Wrap ``owner.name`` to record its thread CPU seconds under ``key``."""
    fn: Callable[..., Any] = getattr(owner, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:  # noqa: ANN401
        c0 = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            into[key].append(time.thread_time() - c0)

    setattr(owner, name, wrapper)


def timed_outside(owner: Any, name: str, inner: Any, inner_name: str, key: str,  # noqa: ANN401
                  into: dict[str, list[float]]) -> None:  # fmt: skip
    """Wrap ``owner.name`` to record its thread CPU seconds less those of the calls to
    ``inner.inner_name`` it makes, under ``key`` (the job outside the query selection)."""
    fn: Callable[..., Any] = getattr(owner, name)
    inner_fn: Callable[..., Any] = getattr(inner, inner_name)
    spent = [0.0]

    def inner_wrapper(*args: Any, **kwargs: Any) -> Any:  # noqa: ANN401
        c0 = time.thread_time()
        try:
            return inner_fn(*args, **kwargs)
        finally:
            spent[0] += time.thread_time() - c0

    def wrapper(*args: Any, **kwargs: Any) -> Any:  # noqa: ANN401
        spent[0], c0 = 0.0, time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            into[key].append(time.thread_time() - c0 - spent[0])

    setattr(inner, inner_name, inner_wrapper)
    setattr(owner, name, wrapper)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--participants", type=int, default=10)
    p.add_argument("--queries", type=int, default=4)
    p.add_argument("--samples", type=int, default=1000)
    args = p.parse_args(argv)
    ensure_query_db(QUERY_DB)
    cpu: dict[str, list[float]] = defaultdict(list)
    timed(steps, "compute_update", "whole job (update + selection)", cpu)
    timed(post, "advance", "SMC update", cpu)
    timed(runtime.LearningRuntime, "select", "query selection", cpu)
    timed_outside(steps, "compute_update", runtime.LearningRuntime, "select",
                  "job outside the selection", cpu)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="rdyn-job-") as tmp:
        url = f"sqlite:///{tmp}/bench.sqlite3"
        config = {
            "n_queries": args.queries,
            "n_ratings": 0,
            "samples": args.samples,
            "acquisition": "information",
            "query_db": str(QUERY_DB),
        }
        open_study(url, config)
        settings = Settings(
            environment="test",
            secret_key="bench-not-a-placeholder",
            database_url=url,
            admin_token="bench-admin-token-not-used",
            selection_workers=1,
            learning_workers=0,
            planner_workers=0,
        )
        with TestClient(create_app(settings)) as client:
            cpu.clear()  # not the start-up's warm-up
            for i in range(args.participants):
                client.cookies.clear()
                token = client.post("/api/v1/studies/bench/participants", json={}).json()["token"]
                headers = {"Authorization": f"Bearer {token}"}

                def send(path: str, body: dict, h: dict = headers) -> dict:
                    response = client.post(f"/api/v1/participant/{path}", json=body, headers=h)
                    response.raise_for_status()
                    return response.json()

                send("consent", {"agree": True})
                send("advance", {})
                state = send("advance", {"choice": "A", "rt_ms": 1000})
                while state["phase"] == "learning":
                    step = state["step"]
                    choice = "AB"[(i + step["query_index"] + step["subquery"]) % 2]
                    body = {
                        "query_index": step["query_index"],
                        "subquery": step["subquery"],
                        "choice": choice,
                        "rt_ms": 2000,
                    }
                    state = send("answers", body)
    print(f"{args.participants} participants x {args.queries} queries, M = {args.samples}")
    for key, values in cpu.items():
        median, p90 = statistics.median(values), sorted(values)[int(0.9 * (len(values) - 1))]
        print(f"  {key:32s} n = {len(values):4d}  median CPU {1000 * median:6.1f} ms", end="")
        print(f"  p90 {1000 * p90:6.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
