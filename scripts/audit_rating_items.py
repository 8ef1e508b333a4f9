"""Audit rating items as the study server plans them (issue 27 item 1; not a test).

    .venv/bin/python scripts/audit_rating_items.py [--items 30] [--modes 2] [--seed 0]
        [--db data/queries-s2-n10000-seed0.npz] [--baseline]

Draws ``--items`` posterior-mean-like ŵ (k = ``--modes`` directions uniformly at random, norms
0.2-3, brought to the penalty's scale as the server does), plans each item and counts, over
every continuation, what a person would see: reversing for >= 0.5 s, riding the shoulder
(footprint past the outer lane line) for >= 1 s, a heading beyond 25°, a gap below 0.01 to the
other car, and items with two continuations never a car length apart. Default: the server's
``app.driving.rating.plan_rating_item``. ``--baseline``: the paper's five planned once with
``planner.plan_validation`` and no repair (the server's path until issue 27; with
``PYTHONPATH`` pointing at an older checkout it plans with that code).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.append(str(Path(__file__).resolve().parents[1]))  # after PYTHONPATH (--baseline)

from app.driving.dynamics import (  # noqa: E402
    ASPHALT_HALF_WIDTH,
    CAR_LENGTH,
    LANE_WIDTH,
    ROAD_EDGES,
    in_collision,  # noqa: E402
)
from app.driving.planner import OFFROAD_PENALTY, plan_validation, query_start  # noqa: E402
from app.driving.quality import heading_deviation, outside, segment_quality  # noqa: E402
from app.driving.querydb import QueryDatabase  # noqa: E402

try:  # the rating module since issue 27; the planner before it
    from app.driving.rating import mode_validation_weights, unit_scale
except ImportError:  # pragma: no cover - an older checkout
    from app.driving.planner import mode_validation_weights, unit_scale


def _demo(db, rng: np.random.Generator) -> int:  # noqa: ANN001
    while True:
        q = int(rng.integers(len(db)))
        ego, env = query_start(db, q)
        if abs(ego[0]) < ROAD_EDGES[1] - LANE_WIDTH / 2 and not in_collision(ego, env.state):
            return q


def plan_items(db, n: int, k: int, seed: int, baseline: bool) -> tuple[list, list]:  # noqa: ANN001
    """(items as lists of planned segments, planning seconds) for ``n`` random ŵ."""
    rng = np.random.default_rng(seed)
    items, seconds = [], []
    for _ in range(n):
        w_hat = unit_scale(rng.normal(size=(k, 5)) * rng.uniform(0.2, 3.0))
        t0 = time.perf_counter()
        if baseline:
            q = _demo(db, rng)
            weights = mode_validation_weights(list(w_hat), rng)
            plans = plan_validation(db, q, weights, rng, restarts=2, offroad=OFFROAD_PENALTY)
        else:
            from app.driving.rating import plan_rating_item

            allowed = np.arange(len(db))
            plans = plan_rating_item(db, list(w_hat), rng, allowed=allowed, restarts=2).plans
        seconds.append(time.perf_counter() - t0)
        items.append(list(plans.values()))
    return items, seconds


def audit(items: list) -> dict[str, int]:
    """Counts over the items' continuations (see the module docstring)."""
    out = dict(clips=0, reverse=0, shoulder=0, heading=0, gap=0, items=len(items), alike=0)
    for segs in items:
        for s in segs:
            q = segment_quality(s.states, s.env_states)
            out["clips"] += 1
            out["reverse"] += int((s.states[:, 3] < 0).sum() >= 5)
            out["shoulder"] += int((outside(s.states, ASPHALT_HALF_WIDTH) > 0).sum() >= 10)
            out["heading"] += int(heading_deviation(s.states).max() > np.radians(25))
            out["gap"] += int(q["min_gap"] < 0.01)
        P = np.array([s.states[:, :2] for s in segs])
        d = np.linalg.norm(P[:, None] - P[None], axis=-1).max(axis=-1)
        out["alike"] += int((d[np.triu_indices(len(segs), 1)] < CAR_LENGTH).any())
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", default="data/queries-s2-n10000-seed0.npz")
    p.add_argument("--items", type=int, default=30)
    p.add_argument("--modes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--baseline", action="store_true", help="plan once, no repair (before)")
    args = p.parse_args()
    db = QueryDatabase.load(args.db)
    items, seconds = plan_items(db, args.items, args.modes, args.seed, args.baseline)
    c = audit(items)
    what = "baseline (plan once)" if args.baseline else "plan_rating_item"
    print(f"{what}: {c['items']} items, {c['clips']} continuations, seed {args.seed}")
    print(f"  reversing >= 0.5 s: {c['reverse']}   on the shoulder >= 1 s: {c['shoulder']}   "
          f"heading > 25 deg: {c['heading']}   gap < 0.01: {c['gap']}")  # fmt: skip
    print(f"  items with two continuations never a car length apart: {c['alike']}")
    print(f"  planning per item: median {statistics.median(seconds) * 1000:.0f} ms, "
          f"max {max(seconds) * 1000:.0f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
