"""The ``rdyn-topdown/1`` clip of a navigation segment (``app.worlds.base``'s format).

States are rounded to ``DECIMALS`` decimals (1 mm), features to ``FEATURE_DECIMALS``; the robot
is the ego agent, labelled "you".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.navigation import pedestrians as pd
from app.navigation import robot as rb
from app.navigation.scene import BOUNDS, scene_json
from app.navigation.simulate import FEATURE_NAMES

CLIP_FORMAT = "rdyn-topdown/1"
DECIMALS = 3
FEATURE_DECIMALS = 5
ROBOT_FILL, PERSON_FILL = "#1f5fbf", "#e07b00"


def _rounded(values: np.ndarray, decimals: int) -> list:
    """Nested lists of Python floats, rounded; −0.0 is normalised to 0.0."""
    return (np.round(np.asarray(values, dtype=float), decimals) + 0.0).tolist()


def segment_clip(
    robot: np.ndarray,
    peds: np.ndarray,
    raw: np.ndarray,
    scaled: np.ndarray,
    *,
    feature_names: Sequence[str] = FEATURE_NAMES,
    t0: float = 0.0,
    extra: dict | None = None,
) -> dict:
    """The JSON-able clip of one segment: robot (T+1, 4), peds (P, T+1, 5), raw and scaled
    features (d,), its start ``t0`` (s) within its query and ``extra`` keys merged in."""
    agents = [
        {
            "id": "robot",
            "role": "ego",
            "label": "you",
            "shape": {"kind": "circle", "radius": rb.RADIUS},
            "fill": ROBOT_FILL,
            "states": _rounded(robot[:, :3], DECIMALS),
        }
    ]
    for i, person in enumerate(peds):
        agents.append(
            {
                "id": f"person{i + 1}",
                "role": "other",
                "shape": {"kind": "circle", "radius": pd.RADIUS},
                "fill": PERSON_FILL,
                "states": _rounded(person[:, :3], DECIMALS),
            }
        )
    clip = {
        "format": CLIP_FORMAT,
        "dt": rb.DT,
        "steps": int(len(robot) - 1),
        "t0": round(float(t0), 6),
        "bounds": list(BOUNDS),
        "scene": scene_json(),
        "agents": agents,
        "features": {
            "names": list(feature_names),
            "raw": _rounded(raw, FEATURE_DECIMALS),
            "scaled": _rounded(scaled, FEATURE_DECIMALS),
        },
    }
    clip.update(extra or {})
    return clip
