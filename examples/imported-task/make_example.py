"""Regenerate this example's trajectory files, image frames and spec.yaml (deterministic).

A robot carries a cup across a room (10 m x 6 m) while a person walks; each option passes the
person on one side at some speed. Features (computed here from the trajectories, as a lab
would from its own data): progress (m along x), clearance (mean distance to the person, m),
speed (mean, m/s) and jerkiness (mean absolute heading change per step, rad). Query 5's clips
are image sequences (PNG frames) to show the media route. Run from the repository root:
``python examples/imported-task/make_example.py``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, ImageDraw

HERE = Path(__file__).resolve().parent
SUBQUERIES, QUERIES, STEPS, DT = 2, 6, 20, 0.1
HEADER = """\
# The example of docs/worlds.md ("Your own task"), written by make_example.py. Import it with
#   rdyn import-queries examples/imported-task/spec.yaml --out data/example.npz
title: Robot carrying a cup past a person
description: A robot crosses a room with a cup while a person walks about.
subqueries: 2                # each query: a context clip, then 2 choices (7 clips)
features:                    # the order of every node's feature values
  - {name: progress, description: metres gained towards the far wall}
  - {name: clearance, description: mean distance to the person (m)}
  - {name: speed, description: mean speed (m/s)}
  - {name: jerkiness, description: mean heading change per step (rad)}
# scaling: standardise       # the default: (value - mean) / std over every node
text:                        # the participant page's words (optional)
  agent: the blue robot
  task: The clips show two ways the robot could carry on across the room.
  instructions: >-
    Watch the robot (blue) carry a cup past a person (orange). After each pair of clips,
    choose the one you would rather the robot did.
topdown:                     # defaults for every trajectory file
  dt: 0.1                    # seconds per step (CSV files give their own times)
  bounds: [0, 0, 10, 6]      # x_min, y_min, x_max, y_max: always in view
  scene:
    polygons:
      - {kind: floor, points: [[0, 0], [10, 0], [10, 6], [0, 6]]}
      - {kind: obstacle, points: [[4.5, 5.2], [5.5, 5.2], [5.5, 6], [4.5, 6]]}
    lines:
      - {kind: wall, points: [[0, 0], [10, 0], [10, 6], [0, 6], [0, 0]]}
      - {kind: marking, dashed: true, points: [[9, 0.5], [9, 5.5]]}
  agents:                    # by the id used in the files
    robot: {role: ego, label: robot, shape: {kind: circle, radius: 0.3}}
    person: {role: other, shape: {kind: circle, radius: 0.25}, fill: "#c05020"}
# Per query, its 7 nodes in heap order: q0 (context), q1A, q1B, q2A|A, q2B|A, q2A|B, q2B|B.
# Each node: its feature values and one clip (trajectory, video or images).
"""


def segment(start, person, rng):
    """(robot states, person states, features) of one clip starting at the given states."""
    side, speed = rng.choice([-1.0, 1.0]), rng.uniform(0.6, 2.0)
    robot, other = [list(start)], [list(person)]
    for _ in range(STEPS):
        x, y, _h = robot[-1]
        px, py, ph = other[-1]
        goal_y = float(np.clip(py + side * 1.2, 0.5, 5.5))
        heading = math.atan2((goal_y - y) * 0.5, 1.0)
        robot.append(
            [
                min(x + speed * DT * math.cos(heading), 9.7),
                float(np.clip(y + speed * DT * math.sin(heading), 0.4, 5.6)),
                heading,
            ]
        )
        other.append([px, float(np.clip(py + 0.8 * DT * math.sin(ph), 0.4, 5.6)), ph])
    r, o = np.array(robot), np.array(other)
    features = [
        round(float(r[-1, 0] - r[0, 0]), 4),
        round(float(np.mean(np.hypot(*(r[:, :2] - o[:, :2]).T))), 4),
        round(float(np.mean(np.hypot(*np.diff(r[:, :2], axis=0).T)) / DT), 4),
        round(float(np.mean(np.abs(np.diff(r[:, 2])))), 4),
    ]
    return r, o, features


def frames(folder: Path, robot, person):
    """Four small PNG frames of a clip (every fifth state), drawn from above."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, k in enumerate(range(0, STEPS + 1, 5)[:4]):
        im = Image.new("RGB", (80, 48), (235, 235, 228))
        draw = ImageDraw.Draw(im)
        for (x, y, _h), colour in ((robot[k], (40, 90, 200)), (person[k], (192, 80, 32))):
            cx, cy = x * 8, 48 - y * 8
            draw.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=colour)
        im.save(folder / f"frame-{i}.png", optimize=True)


def main() -> None:
    rng = np.random.default_rng(30)
    queries = []
    for q in range(QUERIES):
        robot0 = [0.6, float(rng.uniform(1.5, 4.5)), 0.0]
        person0 = [
            float(rng.uniform(4, 6)),
            float(rng.uniform(1.5, 4.5)),
            rng.choice([-1.57, 1.57]),
        ]
        ends, nodes = {}, []
        for n in range(2 ** (SUBQUERIES + 1) - 1):
            start = (robot0, person0) if n == 0 else ends[(n - 1) // 2]
            r, o, feats = segment(*start, rng)
            ends[n] = (list(r[-1]), list(o[-1]))
            name = f"q{q}-n{n}"
            if q == QUERIES - 1:
                frames(HERE / "frames" / name, r, o)
                nodes.append({"features": feats, "images": f"frames/{name}", "fps": 2.5})
            elif n % 3 == 2:  # some as CSV, the rest JSON
                with open(HERE / "trajectories" / f"{name}.csv", "w", newline="") as fh:
                    w = csv.writer(fh)
                    w.writerow(["agent", "t", "x", "y", "heading"])
                    for agent, states in (("robot", r), ("person", o)):
                        for i, (x, y, h) in enumerate(states):
                            w.writerow(
                                [agent, round(i * DT, 3), round(x, 3), round(y, 3), round(h, 3)]
                            )
                nodes.append({"features": feats, "trajectory": f"trajectories/{name}.csv"})
            else:
                agents = [
                    {"id": a, "states": [[round(v, 3) for v in row] for row in s]}
                    for a, s in (("robot", r), ("person", o))
                ]
                (HERE / "trajectories" / f"{name}.json").write_text(json.dumps({"agents": agents}))
                nodes.append({"features": feats, "trajectory": f"trajectories/{name}.json"})
        queries.append({"nodes": nodes})
    with open(HERE / "spec.yaml", "w") as fh:
        fh.write(HEADER)
        yaml.safe_dump({"queries": queries}, fh, sort_keys=False, default_flow_style=None)


if __name__ == "__main__":
    (HERE / "trajectories").mkdir(exist_ok=True)
    main()
