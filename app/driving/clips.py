"""JSON form of a driving segment for the browser (a "clip").

A clip holds only plain floats, ints, strings, lists and dicts, so ``json.dumps`` works. States
are rounded to ``DECIMALS`` decimals (1e-4 road units is far below a pixel) to keep clips small;
features are rounded to ``FEATURE_DECIMALS``.

Keys: ``format`` ("rdyn-clip/1"), ``dt`` (s), ``steps``, ``t0`` (s, segment start time within its
query), ``state_names`` ("x", "y", "theta", "v"), ``ego`` and ``env`` (lists of STEPS + 1 states,
row 0 the start), ``road`` (lane width, lane centres, edges), ``car`` (length, width),
``features`` (names, raw, scaled), ``scenario`` (environment-car family or None),
``collision`` ({"any": bool, "steps": [state indices at which the two footprints overlap]},
``dynamics.in_collision``; the player marks such clips), ``min_gap`` (smallest footprint gap,
road units, 0 on overlap) and any extra keys the caller adds (e.g. query, node, label,
manoeuvre).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.driving.compiled.contacts import contacts
from app.driving.dynamics import (
    CAR_LENGTH,
    CAR_WIDTH,
    DT,
    LANE_CENTRES,
    LANE_WIDTH,
    ROAD_EDGES,
    STATE_NAMES,
)
from app.driving.features import FEATURE_NAMES

CLIP_FORMAT = "rdyn-clip/1"
DECIMALS = 4
FEATURE_DECIMALS = 6


def _rounded(values: np.ndarray, decimals: int) -> list:
    """Nested lists of Python floats, rounded; -0.0 is normalised to 0.0."""
    return (np.round(np.asarray(values, dtype=float), decimals) + 0.0).tolist()


def road_geometry() -> dict:
    """The straight 3-lane road: lane width, lane centres (x) and road edges (x)."""
    return {
        "lane_width": LANE_WIDTH,
        "lane_centres": list(LANE_CENTRES),
        "edges": list(ROAD_EDGES),
        "direction": "+y",
    }


def segment_clip(
    ego_states: np.ndarray,
    env_states: np.ndarray,
    raw: np.ndarray,
    scaled: np.ndarray,
    *,
    feature_names: Sequence[str] = FEATURE_NAMES,
    scenario: str | None = None,
    t0: float = 0.0,
    extra: dict | None = None,
) -> dict:
    """The JSON-able clip of one segment.

    Args:
        ego_states, env_states: (T, 4) states (x, y, θ, v) of the ego and environment car.
        raw, scaled: (d,) raw and scaled features of the segment.
        feature_names: d names in feature order.
        scenario: the environment-car family, if any.
        t0: start time (s) of the segment within its query.
        extra: further JSON-able keys merged into the clip.
    """
    ego_states = np.asarray(ego_states, dtype=float)
    env_states = np.asarray(env_states, dtype=float)
    if ego_states.shape != env_states.shape or ego_states.shape[-1] != 4:
        raise ValueError("ego and environment states must both have shape (T, 4)")
    overlap, gap = contacts(ego_states, env_states)  # compiled (quality.gaps' values)
    hits = [int(i) for i in np.flatnonzero(overlap)]
    clip = {
        "format": CLIP_FORMAT,
        "dt": DT,
        "steps": int(len(ego_states) - 1),
        "t0": round(float(t0), 6),
        "state_names": list(STATE_NAMES),
        "ego": _rounded(ego_states, DECIMALS),
        "env": _rounded(env_states, DECIMALS),
        "road": road_geometry(),
        "car": {"length": CAR_LENGTH, "width": CAR_WIDTH},
        "features": {
            "names": list(feature_names),
            "raw": _rounded(raw, FEATURE_DECIMALS),
            "scaled": _rounded(scaled, FEATURE_DECIMALS),
        },
        "scenario": scenario,
        "collision": {"any": bool(hits), "steps": hits},
        "min_gap": round(float(gap.min()), DECIMALS),
    }
    clip.update(extra or {})
    return clip
