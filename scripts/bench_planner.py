"""Benchmark of the rating-item planner and the compiled rollout (issue 13), on one core.

Measures, in one run and pinned to CPU 0 (like ``taskset -c 0``) with BLAS limited to one
thread:
1. the first exact-planner item in a fresh process (numba's on-disk cache loaded, or compiled
   when the cache is missing), as wall time;
2. one rating item (5 validation weights from two ŵ draws, restarts=2, the rating-clip
   penalty, from a q0 demo of the database): CPU time per item of the planners of
   ``app.driving.reference``: the finite-difference reference (``method="fd"``, the planner
   the issue started from), the compiled objective with forward-mode tangents under scipy's
   L-BFGS-B (``method="forward"``), with the reverse-mode adjoint under scipy's L-BFGS-B
   (``method="scipy"``, the previous default) and under the compiled L-BFGS-B
   (``method="exact"``, production's ``planner.COMPILED``), same items,
   same seeds, interleaved — medians; and the server's whole rating item
   (``rating.plan_rating_item``: the demo, the checks and their repairs, issue 27) for the
   same ŵ pairs;
2b. one objective + gradient evaluation (compiled, µs) by each exact mode, on the iterates
   of those items' first run;
3. simulating a whole query database's trees (``tree.simulate_tree`` over all queries, as the
   build does per round) with the numpy rollout and with the compiled
   ``compiled.world.env_segment`` drop-in — medians;
4. one clip re-simulation (``db.tree_states`` of one query) both ways — medians;
5. a query's clips (``db.query_clips``: re-simulation and the 7 clips' JSON) with the numpy
   footprint checks and with the compiled ``compiled.contacts`` — median per query.
Prints a table and writes results/bench_planner.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from unittest import mock

import numpy as np
from threadpoolctl import threadpool_limits

from app.driving import clips, tree
from app.driving.compiled.batch import BatchObjective
from app.driving.compiled.objective import GRADIENTS
from app.driving.compiled.world import segment_plans
from app.driving.dynamics import in_collision, rollout
from app.driving.planner import OFFROAD_PENALTY, query_start
from app.driving.quality import gaps
from app.driving.querydb import QueryDatabase, build_query_database
from app.driving.rating import plan_rating_item, validation_weights
from app.driving.reference import plan_validation
from app.driving.scenarios import env_segment

FIRST_CALL = """
import time
t0 = time.perf_counter()
import numpy as np
from app.driving.planner import EnvCar, plan_continuations
t1 = time.perf_counter()
env = EnvCar(np.array([0.17, 0.3, np.pi / 2, 0.5]), 0, np.array([1.0, 0.2, 0.9, 0.3]))
plan_continuations([np.ones(5)], np.array([0.0, 0.0, np.pi / 2, 0.5]), env,
                   feature_mean=np.zeros(5), feature_std=np.ones(5),
                   rng=np.random.default_rng(0), restarts=2, offroad=50.0)
t2 = time.perf_counter()
print(t1 - t0, t2 - t1)
"""


def ball(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=5)
    return v / np.linalg.norm(v) * rng.uniform() ** 0.2


def cpu(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def med_ms(values: list[float]) -> float:
    return 1000 * statistics.median(values)


METHODS = ("fd", "forward", "scipy", "exact")
"""``reference.METHODS`` in the bench's order (the reference first, production last)."""


def demos(db: QueryDatabase, n: int) -> list[int]:
    out = []
    for q in range(len(db)):
        ego, _ = query_start(db, q)
        if abs(ego[0]) < 0.25 and abs(ego[2] - np.pi / 2) < np.radians(30):
            out.append(q)
        if len(out) == n:
            break
    return out


def bench_items(db: QueryDatabase, n_items: int) -> dict:
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {m: [] for m in METHODS}
    server: list[float] = []
    for q in demos(db, n_items):
        weights = validation_weights(ball(rng), ball(rng), rng)
        seed = int(rng.integers(1 << 30))
        for method in METHODS:
            times[method].append(cpu(lambda m=method, q=q, w=weights, s=seed: plan_validation(
                db, q, w, np.random.default_rng(s), restarts=2, offroad=OFFROAD_PENALTY,
                method=m)))  # fmt: skip
        hats = [weights["w1"], weights["w2"]]
        server.append(cpu(lambda h=hats, s=seed: plan_rating_item(
            db, h, np.random.default_rng(s), allowed=np.arange(len(db)), restarts=2)))  # fmt: skip
    med = {m: med_ms(v) for m, v in times.items()}
    return {"items": len(times["fd"]), "fd_ms": med["fd"], "forward_ms": med["forward"],
            "scipy_ms": med["scipy"], "exact_ms": med["exact"],
            "per_item_ms": {m: [1000 * t for t in v]
                                                      for m, v in times.items()},
            "speedup": med["fd"] / med["exact"], "server_item_ms": med_ms(server)}  # fmt: skip


def bench_objective(db: QueryDatabase, repeats: int = 200) -> dict:
    """CPU µs of one compiled objective + gradient (B = 10 candidates per call) by mode."""
    ego, env = query_start(db, demos(db, 1)[0])
    plan = segment_plans(env.state[None], ego[None], [env.family], env.params[None])
    rng = np.random.default_rng(1)
    A = rng.normal(size=(10, 5)) / db.feature_std
    X = rng.uniform(-1, 1, (10, 10))
    out = {}
    for gradient in GRADIENTS:
        obj = BatchObjective(ego, env.state, plan[0], A, A @ db.feature_mean, OFFROAD_PENALTY,
                             gradient=gradient)  # fmt: skip
        call = functools.partial(obj.minimise_rows, np.arange(10), X, np.empty(10),
                                 np.empty((10, 10)))  # fmt: skip
        call()
        t = [cpu(lambda c=call: [c() for _ in range(10)]) for _ in range(repeats // 10)]
        out[f"{gradient}_us"] = statistics.median(t) / 100 * 1e6
    return out


def numpy_segments(ego0, controls, env0, family, params):  # noqa: ANN001, ANN201
    """The numpy pair the compiled ``compiled.world.simulate_segments`` replaced in the build
    and the clip re-simulation (``dynamics.rollout`` + ``scenarios.env_segment``)."""
    ego = rollout(ego0, controls)
    return ego, env_segment(env0, ego, family, params)


def bench_trees(db: QueryDatabase, repeats: int) -> dict:
    controls = db.controls.astype(np.float64)
    scen = db.scenarios

    def run():
        return tree.simulate_tree(scen, controls.copy(), db.subqueries)

    def one():
        return db.tree_states(len(db) // 2)

    with mock.patch.object(tree, "_simulate", numpy_segments):
        old = [cpu(run) for _ in range(repeats)]
        old_clip = [cpu(one) for _ in range(5 * repeats)]
    run()  # warm
    new = [cpu(run) for _ in range(repeats)]
    new_clip = [cpu(one) for _ in range(5 * repeats)]
    return {"queries": len(db), "numpy_ms": med_ms(old), "compiled_ms": med_ms(new),
            "clip_numpy_ms": med_ms(old_clip), "clip_compiled_ms": med_ms(new_clip)}  # fmt: skip


def numpy_contacts(ego, env):  # noqa: ANN001, ANN201
    """The numpy footprint checks the compiled ``compiled.contacts`` replaced in the clips."""
    return in_collision(ego, env), gaps(ego, env)


def bench_query_clips(db: QueryDatabase, repeats: int) -> dict:
    queries = np.linspace(0, len(db) - 1, 20).astype(int)

    def run():
        for q in queries:
            db.query_clips(int(q))

    with mock.patch.object(clips, "contacts", numpy_contacts):
        old = [cpu(run) for _ in range(repeats)]
    run()  # warm
    new = [cpu(run) for _ in range(repeats)]
    n = len(queries)
    return {"queries": n, "numpy_ms": med_ms(old) / n, "compiled_ms": med_ms(new) / n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", help="query database .npz (default: build n=2000, seed 0)")
    parser.add_argument("--items", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="results/bench_planner.json")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    first = subprocess.run(
        ["taskset", "-c", "0", sys.executable, "-c", FIRST_CALL], capture_output=True,
        text=True, env=env, check=True,
    ).stdout.split()  # fmt: skip
    with threadpool_limits(1):
        db = QueryDatabase.load(args.db) if args.db else build_query_database(2000, 2, 0)
        for method in METHODS[1:]:  # load (or compile) the compiled paths before timing
            plan_validation(db, 0, validation_weights(np.ones(5), np.ones(5),
                            np.random.default_rng(0)), np.random.default_rng(0), restarts=2,
                            offroad=OFFROAD_PENALTY, method=method)  # fmt: skip
        load_before = os.getloadavg()
        items = bench_items(db, args.items)
        objective = bench_objective(db)
        trees = bench_trees(db, args.repeats)
        query_clips = bench_query_clips(db, args.repeats)
    result = {
        "load_average": {"before_items": load_before, "end": os.getloadavg()},
        "first_call": {"import_s": float(first[0]), "first_item_s": float(first[1])},
        "rating_item": items,
        "objective_gradient": objective,
        "tree_simulation": trees,
        "query_clips": query_clips,
    }
    rows = [
        ("first exact item, fresh process (wall)", f"{float(first[1]) * 1000:.0f} ms",
         f"import {float(first[0]) * 1000:.0f} ms"),
        (f"rating item, median CPU of {items['items']}", f"{items['fd_ms']:.0f} ms (fd)",
         f"{items['forward_ms']:.1f} (forward) / {items['scipy_ms']:.1f} (adjoint, scipy) / "
         f"{items['exact_ms']:.1f} ms (exact: adjoint, compiled L-BFGS-B), "
         f"×{items['speedup']:.0f}"),
        ("server's item (plan_rating_item, repairs)", "",
         f"{items['server_item_ms']:.1f} ms (demo, checks, redraws)"),
        ("objective + gradient, one candidate", "",
         f"{objective['forward_us']:.1f} µs (forward) / "
         f"{objective['adjoint_us']:.1f} µs (adjoint)"),
        (f"simulate_tree, {trees['queries']} queries", f"{trees['numpy_ms']:.0f} ms (numpy)",
         f"{trees['compiled_ms']:.0f} ms (compiled)"),
        ("clip re-simulation (tree_states)", f"{trees['clip_numpy_ms']:.2f} ms (numpy)",
         f"{trees['clip_compiled_ms']:.2f} ms (compiled)"),
        ("a query's clips (query_clips, footprint checks)", f"{query_clips['numpy_ms']:.2f} ms "
         "(numpy)", f"{query_clips['compiled_ms']:.2f} ms (compiled contacts)"),
    ]  # fmt: skip
    print(f"load average {load_before[0]:.2f} (before the items), {os.getloadavg()[0]:.2f} (end);"
          " CPU 0 only, BLAS 1 thread, CPU time (time.process_time)")  # fmt: skip
    for row in rows:
        print(f"{row[0]:<44} {row[1]:>22}  {row[2]}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
