"""A contact sheet of navigation queries: each query a row of top-down panels in heap order.

Each panel shows the hallway (floor light, walls dark, the goal line dashed), every agent's path
over the segment and its disc at 0, 1, 2 and 3 s (later ones darker): the robot blue, people
orange. The title gives the node, the robot's manoeuvre and, in red, any failed check.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from app.driving.tree import node_label  # noqa: E402
from app.navigation import pedestrians as pd  # noqa: E402
from app.navigation import robot as rb  # noqa: E402
from app.navigation.clips import PERSON_FILL, ROBOT_FILL  # noqa: E402
from app.navigation.report import CHECKS, check_segments  # noqa: E402
from app.navigation.scene import BOUNDS, FLOOR, GOAL_X, HALL_WIDTH, WALLS  # noqa: E402

SNAPSHOTS = range(0, rb.STEPS + 1, 10)


def _scene(ax) -> None:
    for x0, y0, x1, y1 in FLOOR:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="#ece6da", lw=0, zorder=0))
    for x0, y0, x1, y1 in WALLS:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="#555b63", lw=0, zorder=1))
    ax.plot([GOAL_X, GOAL_X], [0, HALL_WIDTH], color="#888", lw=0.5, ls=(0, (3, 3)), zorder=1)


def _agent(ax, states: np.ndarray, radius: float, color: str) -> None:
    ax.plot(states[:, 0], states[:, 1], color=color, lw=0.6, zorder=3)
    for i, t in enumerate(SNAPSHOTS):
        alpha = 0.25 + 0.75 * i / (len(SNAPSHOTS) - 1)
        x, y, th = states[t, :3]
        ax.add_patch(Circle((x, y), radius, fc=color, ec="black", lw=0.2, alpha=alpha, zorder=4))
        nose = (x + radius * np.cos(th), y + radius * np.sin(th))
        ax.plot([x, nose[0]], [y, nose[1]], color="white", lw=0.4, alpha=alpha, zorder=5)


def draw_segment(ax, robot: np.ndarray, peds: np.ndarray, title: str) -> None:
    """One panel: robot (T+1, 4) and pedestrian (P, T+1, 5) states of a segment."""
    _scene(ax)
    for person in peds:
        _agent(ax, person, pd.RADIUS, PERSON_FILL)
    _agent(ax, robot, rb.RADIUS, ROBOT_FILL)
    checks = check_segments(robot, peds)
    failed = [k for k in CHECKS if bool(checks[k])]
    ax.set_title(title + ("  " + ", ".join(failed) if failed else ""), fontsize=5,
                 color="red" if failed else "black", pad=1.5)  # fmt: skip
    ax.set_xlim(BOUNDS[0], BOUNDS[2])
    ax.set_ylim(BOUNDS[1], BOUNDS[3])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_linewidth(0.3)


def contact_sheet(db, out: str | Path, *, count: int = 12, seed: int = 0) -> list[int]:
    """Write a PNG of ``count`` random queries of ``db`` (one row each); return their indices."""
    rng = np.random.default_rng(seed)
    queries = sorted(rng.choice(len(db), size=min(count, len(db)), replace=False).tolist())
    nodes = db.n_nodes
    fig, axes = plt.subplots(
        len(queries), nodes, figsize=(nodes * 2.1, len(queries) * 1.25), squeeze=False
    )
    for r, q in enumerate(queries):
        tree = db.tree_states(q)
        for n in range(nodes):
            head = f"#{q} {pd.FAMILIES[int(db.family[q])]}: " if n == 0 else ""
            label = rb.MANOEUVRES[int(db.manoeuvre[q, n])]
            draw_segment(axes[r, n], tree.robot[n], tree.peds[n],
                         f"{head}{node_label(n)} {label}")  # fmt: skip
    fig.suptitle(
        f"{len(queries)} random navigation queries (checksum {db.checksum[:12]}…): robot blue, "
        "people orange, discs at 0/1/2/3 s (darker = later); each row q0, q1A, q1B, q2A|A, …",
        fontsize=7,
    )
    fig.subplots_adjust(left=0.005, right=0.995, top=0.95, bottom=0.005, wspace=0.04, hspace=0.3)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=160)
    plt.close(fig)
    return queries
