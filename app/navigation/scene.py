"""The navigation world's scene: a 4 m wide hallway with two doorways on each side.

Coordinates in metres, x along the hallway (the robot's goal is the far end of the view, +x), y
across it (0 the right-hand wall seen from the robot, ``HALL_WIDTH`` the left). Side corridors
``DOOR_HALF_WIDTH`` either side of each ``DOORS`` x cross the hallway: people walk or run
across through them. The clip shows ``BOUNDS`` (14 m of hallway and 1.5 m of each corridor);
the floor goes on beyond the view (``FLOOR_X``, ``CORRIDOR_Y``), so people walk out of the
picture rather than stop at its edge.

The floor is the union of the hallway rectangle and the corridor rectangles. An agent of radius
r is on the floor when its centre lies in one of those rectangles shrunk by r (``on_floor``;
conservative at the doorway corners, where the eroded union is a little larger).
``keep_on_floor`` projects a pedestrian's centre back onto the floor (people slide along a wall
rather than through it).
"""

from __future__ import annotations

import numpy as np

HALL_LENGTH = 14.0
"""Length of the hallway in view (m)."""
HALL_WIDTH = 4.0
FLOOR_X = (-3.0, 17.0)
"""x extent of the hallway's floor (beyond the view at both ends)."""
DOORS = (5.0, 9.5)
"""x of the doorway centres (the same on both walls, so a crossing path is straight)."""
DOOR_HALF_WIDTH = 0.6
CORRIDOR_Y = (-3.0, 7.0)
"""y extent of the side corridors (beyond the view)."""
WALL_THICKNESS = 0.25
BOUNDS = (0.0, -1.5, HALL_LENGTH, HALL_WIDTH + 1.5)
"""[x_min, y_min, x_max, y_max] of the clip view (the whole floor)."""
GOAL_X = 13.5
"""The robot's goal line."""


def _wall_pieces() -> list[tuple[float, float, float, float]]:
    """Wall rectangles (x0, y0, x1, y1): the hallway's two walls between the doorways and the
    corridors' side walls."""
    edges = [FLOOR_X[0]]
    for d in DOORS:
        edges += [d - DOOR_HALF_WIDTH, d + DOOR_HALF_WIDTH]
    edges.append(FLOOR_X[1])
    t = WALL_THICKNESS
    pieces = []
    for x0, x1 in zip(edges[0::2], edges[1::2], strict=True):
        pieces.append((x0, -t, x1, 0.0))
        pieces.append((x0, HALL_WIDTH, x1, HALL_WIDTH + t))
    for d in DOORS:
        for x0, x1 in ((d - DOOR_HALF_WIDTH - t, d - DOOR_HALF_WIDTH),
                       (d + DOOR_HALF_WIDTH, d + DOOR_HALF_WIDTH + t)):  # fmt: skip
            pieces.append((x0, CORRIDOR_Y[0], x1, 0.0))
            pieces.append((x0, HALL_WIDTH, x1, CORRIDOR_Y[1]))
    return pieces


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


WALLS = tuple(_wall_pieces())
FLOOR = ((FLOOR_X[0], 0.0, FLOOR_X[1], HALL_WIDTH),) + tuple(
    (d - DOOR_HALF_WIDTH, CORRIDOR_Y[0], d + DOOR_HALF_WIDTH, CORRIDOR_Y[1]) for d in DOORS
)
"""Floor rectangles (x0, y0, x1, y1): the hallway and the corridors."""


def floor_outline() -> list[list[float]]:
    """The floor (hallway and corridors) as one polygon, counter-clockwise, so a renderer
    draws no edge across a doorway."""
    w, (y0, y1) = DOOR_HALF_WIDTH, CORRIDOR_Y
    points = [[FLOOR_X[0], 0.0]]
    for d in DOORS:
        points += [[d - w, 0.0], [d - w, y0], [d + w, y0], [d + w, 0.0]]
    points += [[FLOOR_X[1], 0.0], [FLOOR_X[1], HALL_WIDTH]]
    for d in reversed(DOORS):
        points += [[d + w, HALL_WIDTH], [d + w, y1], [d - w, y1], [d - w, HALL_WIDTH]]
    return points + [[FLOOR_X[0], HALL_WIDTH]]


def scene_json() -> dict:
    """The ``scene`` of a ``rdyn-topdown/1`` clip: the floor, the walls and the goal line."""
    return {
        "polygons": [{"points": floor_outline(), "kind": "floor"}]
        + [{"points": _rect(*r), "kind": "wall"} for r in WALLS],
        "lines": [
            {"points": [[GOAL_X, 0.0], [GOAL_X, HALL_WIDTH]], "kind": "marking", "dashed": True}
        ],
    }


def on_floor(xy: np.ndarray, radius: float | np.ndarray) -> np.ndarray:
    """Whether discs of ``radius`` centred at ``xy`` (..., 2) lie on the floor, (...,) bool."""
    x, y = xy[..., 0], xy[..., 1]
    r = np.asarray(radius)
    ok = np.zeros(np.shape(x), dtype=bool)
    for x0, y0, x1, y1 in FLOOR:
        ok |= (x >= x0 + r) & (x <= x1 - r) & (y >= y0 + r) & (y <= y1 - r)
    return ok


def keep_on_floor(xy: np.ndarray, radius: float) -> np.ndarray:
    """``xy`` (..., 2) moved to the nearest point where a disc of ``radius`` is on the floor
    (a projection that slides along walls; unchanged where already on the floor)."""
    x, y, r = xy[..., 0].copy(), xy[..., 1].copy(), radius
    doors = np.asarray(DOORS)
    nearest = doors[np.argmin(np.abs(x[..., None] - doors), axis=-1)]
    lo, hi = nearest - DOOR_HALF_WIDTH + r, nearest + DOOR_HALF_WIDTH - r
    outside = (y < r) | (y > HALL_WIDTH - r)
    x = np.where(outside, np.clip(x, lo, hi), x)
    in_strip = (x >= lo) & (x <= hi)
    y = np.where(
        in_strip, np.clip(y, CORRIDOR_Y[0] + r, CORRIDOR_Y[1] - r), np.clip(y, r, HALL_WIDTH - r)
    )
    x = np.clip(x, FLOOR_X[0] + r, FLOOR_X[1] - r)
    return np.stack([x, y], axis=-1)
