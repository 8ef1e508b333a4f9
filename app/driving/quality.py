"""Quality metrics of driving clips: on the asphalt, plausible heading, no overlap.

Functions take ego states (..., T, 4) and environment-car states (..., T, 4) of any number of
segments (database segments, planned rating clips) and return per-segment values; ``summary``
aggregates them into the figures of the query-database report (``rdyn querydb-report``).

Definitions (road units, radians):
- *on the asphalt*: in every state the car's footprint lies within the outer lane lines,
  |x| + lateral_extent(θ) ≤ ``ASPHALT_HALF_WIDTH`` (1.5 lanes);
- *on the road*: the same within the road edges (asphalt plus shoulders, ``ROAD_HALF_WIDTH``);
- *heading deviation*: |θ − π/2| wrapped to [0, π], the angle to the road direction (+y);
- *overlap*: ``dynamics.in_collision`` of the two footprints (touching counts);
- *gap*: ``dynamics.footprint_gap``, the distance between the footprints (0 when overlapping).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from app.driving.dynamics import (
    ASPHALT_HALF_WIDTH,
    CAR_LENGTH,
    CAR_WIDTH,
    LANE_WIDTH,
    ROAD_HALF_WIDTH,
    footprint_gap,
    in_collision,
    lateral_extent,
)
from app.driving.sampling import MANOEUVRES

MIN_CLEARANCE = 0.01
"""Smallest footprint gap (road units; a lane is 0.17) the two cars keep in every state of an
accepted segment (the query database's and rating clips' bar)."""
MAX_ACCEPTED_HEADING = math.radians(25.0)
"""Largest ego heading deviation from the road direction in an accepted segment."""
MAX_ENV_HEADING = math.radians(45.0)
"""Largest environment-car heading deviation in an accepted segment."""
HEADING_LIMITS = (math.radians(30.0), math.radians(45.0))
"""Heading deviations reported as shares of segments that exceed them."""
_FAR = math.hypot(CAR_LENGTH, CAR_WIDTH) + 0.1  # centre distance beyond which the gap is > 0.1


def heading_deviation(states: np.ndarray) -> np.ndarray:
    """|θ − π/2| wrapped to [0, π] per state: (..., 4) → (...)."""
    theta = np.asarray(states, dtype=float)[..., 2]
    return np.abs((theta - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi)


def outside(states: np.ndarray, half_width: float) -> np.ndarray:
    """How far (≥ 0) each state's footprint reaches beyond |x| = half_width: (..., 4) → (...)."""
    states = np.asarray(states, dtype=float)
    return np.maximum(np.abs(states[..., 0]) + lateral_extent(states[..., 2]) - half_width, 0.0)


def gaps(ego: np.ndarray, env: np.ndarray) -> np.ndarray:
    """Footprint gap per state (..., T, 4) × 2 → (..., T); exact below 0.1, else ≥ 0.1."""
    ego, env = np.broadcast_arrays(np.asarray(ego, dtype=float), np.asarray(env, dtype=float))
    centre = np.hypot(*(env[..., :2] - ego[..., :2]).T).T
    out = np.maximum(centre - _FAR + 0.1, 0.1)
    near = centre < _FAR
    if near.any():
        out[near] = footprint_gap(ego[near], env[near])
    return out


def segment_quality(ego: np.ndarray, env: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-segment quality of ego (and environment-car) trajectories.

    Args:
        ego: (..., T, 4) ego states; env: (..., T, 4) environment-car states, or None.

    Returns:
        dict of (...,) arrays: ``on_asphalt``, ``on_road`` (bool), ``max_heading`` (rad),
        ``ends_on_asphalt`` (bool); with env also ``collision`` (bool), ``collision_steps``
        (int count), ``min_gap`` (road units), ``env_on_road`` (bool), ``env_max_heading``.
    """
    ego = np.asarray(ego, dtype=float)
    out = {
        "on_asphalt": outside(ego, ASPHALT_HALF_WIDTH).max(axis=-1) <= 0.0,
        "on_road": outside(ego, ROAD_HALF_WIDTH).max(axis=-1) <= 0.0,
        "ends_on_asphalt": outside(ego[..., -1, :], ASPHALT_HALF_WIDTH) <= 0.0,
        "max_heading": heading_deviation(ego).max(axis=-1),
    }
    if env is None:
        return out
    env = np.asarray(env, dtype=float)
    hits = in_collision(ego, env)
    out["collision"] = hits.any(axis=-1)
    out["collision_steps"] = hits.sum(axis=-1)
    out["min_gap"] = gaps(ego, env).min(axis=-1)
    out["env_on_road"] = outside(env, ROAD_HALF_WIDTH).max(axis=-1) <= 0.0
    out["env_max_heading"] = heading_deviation(env).max(axis=-1)
    return out


def quantiles(values: np.ndarray, qs=(0.0, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)) -> dict:
    """Named quantiles {"q0": …, "q1": …, "q50": …, …} of a flat array (empty → {})."""
    values = np.asarray(values, dtype=float).ravel()
    if values.size == 0:
        return {}
    return {f"q{round(q * 100):g}": float(np.quantile(values, q)) for q in qs}


def summary(quality: dict[str, np.ndarray], allowed_off_asphalt: np.ndarray | None = None) -> dict:
    """Shares and distributions over all segments of ``segment_quality`` output.

    Args:
        quality: output of ``segment_quality`` (any leading shape).
        allowed_off_asphalt: optional bool mask (same shape) of segments labelled as leaving
            the asphalt on purpose (shoulder drifts); reported separately.

    Returns:
        JSON-able dict: ``segments``, ``on_asphalt``, ``on_road``, ``heading_over_30``,
        ``heading_over_45`` (shares), ``max_heading_deg``, and with an environment car
        ``overlaps`` (count of segments), ``overlap_share``, ``min_gap`` quantiles.
    """
    on_asphalt = np.asarray(quality["on_asphalt"]).ravel()
    heading = np.asarray(quality["max_heading"]).ravel()
    out = {
        "segments": int(on_asphalt.size),
        "on_asphalt": float(on_asphalt.mean()),
        "on_road": float(np.asarray(quality["on_road"]).mean()),
        "heading_over_30": float((heading > HEADING_LIMITS[0]).mean()),
        "heading_over_45": float((heading > HEADING_LIMITS[1]).mean()),
        "max_heading_deg": float(np.degrees(heading.max())),
    }
    if allowed_off_asphalt is not None:
        allowed = np.asarray(allowed_off_asphalt, dtype=bool).ravel()
        out["labelled_drifts"] = int(allowed.sum())
        out["on_asphalt_unlabelled"] = (
            float(on_asphalt[~allowed].mean()) if (~allowed).any() else 1.0
        )
    if "collision" in quality:
        hits = np.asarray(quality["collision"]).ravel()
        out["overlaps"] = int(hits.sum())
        out["overlap_share"] = float(hits.mean())
        out["min_gap"] = quantiles(quality["min_gap"])
        out["env_on_road"] = float(np.asarray(quality["env_on_road"]).mean())
        out["env_heading_over_30"] = float(
            (np.asarray(quality["env_max_heading"]) > HEADING_LIMITS[0]).mean()
        )
    return out


RATING_CHECKS = ("on_asphalt", "heading", "clearance", "forward", "env_on_road", "env_heading")
"""What every planned rating clip must pass (issue 27), the query database's bar for a segment
without a labelled drift plus never reversing: the ego's footprint on the asphalt, its heading
within ``MAX_ACCEPTED_HEADING`` of the road, a footprint gap of at least ``MIN_CLEARANCE`` to
the other car, speed ≥ 0 throughout; the other car on the road, within ``MAX_ENV_HEADING``."""


def rating_clip_checks(ego: np.ndarray, env: np.ndarray) -> dict[str, np.ndarray]:
    """Each of ``RATING_CHECKS`` per segment, (...,) bool, for ego and environment-car states
    (..., T, 4) × 2."""
    ego = np.asarray(ego, dtype=float)
    q = segment_quality(ego, env)
    return {
        "on_asphalt": q["on_asphalt"],
        "heading": q["max_heading"] <= MAX_ACCEPTED_HEADING,
        "clearance": q["min_gap"] >= MIN_CLEARANCE,
        "forward": ego[..., 3].min(axis=-1) >= 0.0,
        "env_on_road": q["env_on_road"],
        "env_heading": q["env_max_heading"] <= MAX_ENV_HEADING,
    }


def rating_clip_ok(ego: np.ndarray, env: np.ndarray) -> np.ndarray:
    """Whether segments (..., T, 4) × 2 pass every one of ``RATING_CHECKS``: (...,) bool."""
    checks = rating_clip_checks(ego, env)
    return np.logical_and.reduce([checks[name] for name in RATING_CHECKS])


CLEAR_CHOICE_SHIFT = 0.75 * LANE_WIDTH
"""How far apart across the road (at some moment) the two options of a clear choice drive."""


def clear_choice_query(db, *, skip: Sequence[int] = ()) -> int:  # noqa: ANN001
    """The first query of ``db`` (a ``QueryDatabase``; not in ``skip``) whose first sub-query's
    two options are a choice a person sees at once (issue 27 item 11: the practice query):
    neither drifts, and at some moment they are ``CLEAR_CHOICE_SHIFT`` (3/4 of a lane) apart
    across the road — a lane change against keeping the lane, not two speeds. Query 0 if none
    is (a database without lane changes)."""
    drift = MANOEUVRES.index("drift_shoulder")
    for q in range(len(db)):
        if q in skip or drift in (int(db.manoeuvre[q, 1]), int(db.manoeuvre[q, 2])):
            continue
        ego = db.tree_states(q).ego_states[0]
        if np.max(np.abs(ego[1, :, 0] - ego[2, :, 0])) >= CLEAR_CHOICE_SHIFT:
            return q
    return 0
