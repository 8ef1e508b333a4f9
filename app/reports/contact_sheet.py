"""A contact sheet of query-database clips: every segment of a query tree as a filmstrip.

Each query is one row of small top-down panels in heap order (q0, q1A, q1B, q2A|A, …), drawn
to scale on the three-lane road (asphalt, shoulders, grass). In each panel the ego car (blue)
and the environment car (orange) are drawn at 0, 1, …, 5 s, later ones darker, with the ego's
path as a line; the panel title gives the node and the ego's manoeuvre, red when the two
cars overlap.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from app.driving.dynamics import (  # noqa: E402
    ASPHALT_HALF_WIDTH,
    LANE_CENTRES,
    LANE_WIDTH,
    ROAD_HALF_WIDTH,
    footprint_corners,
    in_collision,
)
from app.driving.sampling import MANOEUVRES  # noqa: E402
from app.driving.tree import node_label  # noqa: E402

VIEW_HALF_WIDTH = 0.42
"""Half-width (road units) of a panel; the clip player shows at least ±0.4."""
PANEL_HEIGHT = 5.4
"""Road length shown in a panel, centred on the ego car's path (5 s at the top speed 1 is 5)."""
SNAPSHOTS = range(0, 51, 10)
EGO, ENV = "#1f5fbf", "#e07b00"
SHORT = {
    "keep_lane": "keep",
    "speed_up": "faster",
    "brake": "brake",
    "change_lane_left": "lane ←",
    "change_lane_right": "lane →",
    "follow": "follow",
    "overtake": "overtake",
    "merge_behind": "merge behind",
    "merge_in_front": "merge ahead",
    "hesitate": "hesitate",
    "nudge": "nudge",
    "drift_shoulder": "DRIFT",
}


def _road(ax, y0: float, y1: float) -> None:
    ax.add_patch(Rectangle((-1, y0), 2, y1 - y0, color="#9cc47a", zorder=0))
    ax.add_patch(
        Rectangle((-ROAD_HALF_WIDTH, y0), 2 * ROAD_HALF_WIDTH, y1 - y0, color="#cfc7b4", zorder=1)
    )
    ax.add_patch(
        Rectangle(
            (-ASPHALT_HALF_WIDTH, y0), 2 * ASPHALT_HALF_WIDTH, y1 - y0, color="#5b5f66", zorder=1
        )
    )
    for x in (-ASPHALT_HALF_WIDTH, ASPHALT_HALF_WIDTH):
        ax.plot([x, x], [y0, y1], color="white", lw=0.6, zorder=2)
    for x in np.array(LANE_CENTRES[:-1]) + LANE_WIDTH / 2:
        ax.plot([x, x], [y0, y1], color="white", lw=0.5, ls=(0, (4, 4)), zorder=2)


def _cars(ax, states: np.ndarray, color: str) -> None:
    for i, t in enumerate(SNAPSHOTS):
        alpha = 0.25 + 0.75 * i / (len(SNAPSHOTS) - 1)
        corners = footprint_corners(states[t])
        ax.add_patch(
            Polygon(corners, closed=True, fc=color, ec="black", lw=0.2, alpha=alpha, zorder=4)
        )
        nose = states[t, :2] + 0.06 * np.array([np.cos(states[t, 2]), np.sin(states[t, 2])])
        ax.plot(
            *zip(states[t, :2], nose, strict=True), color="white", lw=0.4, zorder=5, alpha=alpha
        )


def draw_segment(ax, ego: np.ndarray, env: np.ndarray, title: str) -> None:
    """One panel: a segment's ego and environment-car states (T, 4) each."""
    mid = 0.5 * (ego[:, 1].min() + ego[:, 1].max())
    y0, y1 = mid - PANEL_HEIGHT / 2, mid + PANEL_HEIGHT / 2
    _road(ax, y0 - 1, y1 + 1)
    ax.plot(ego[:, 0], ego[:, 1], color=EGO, lw=0.5, zorder=3)
    _cars(ax, env, ENV)
    _cars(ax, ego, EGO)
    hit = bool(in_collision(ego, env).any())
    ax.set_title(title, fontsize=4, color="red" if hit else "black", pad=1.5)
    ax.set_xlim(-VIEW_HALF_WIDTH, VIEW_HALF_WIDTH)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_linewidth(0.3)


def contact_sheet(
    db, out: str | Path, *, count: int = 24, seed: int = 0, columns: int = 4
) -> list[int]:
    """Write a PNG contact sheet of ``count`` random queries of ``db``; return their indices."""
    rng = np.random.default_rng(seed)
    queries = sorted(rng.choice(len(db), size=min(count, len(db)), replace=False).tolist())
    nodes = db.n_nodes
    rows = -(-len(queries) // columns)
    fig, axes = plt.subplots(
        rows, columns * nodes, figsize=(columns * nodes * 0.45, rows * 3.15), squeeze=False
    )
    for k, q in enumerate(queries):
        tree = db.tree_states(q)
        r, c0 = divmod(k, columns)
        for n in range(nodes):
            ax = axes[r, c0 * nodes + n]
            label = SHORT[MANOEUVRES[int(db.manoeuvre[q, n])]]
            head = f"#{q} {db.scenario_families[q]}\n" if n == 0 else "\n"
            draw_segment(
                ax, tree.ego_states[0, n], tree.env_states[0, n], f"{head}{node_label(n)} {label}"
            )
    for ax in axes.ravel()[len(queries) * nodes :]:
        ax.axis("off")
    title = (
        f"{len(queries)} random queries of the query database (checksum {db.checksum[:12]}…): "
        "ego blue, environment car orange, 0–5 s (darker = later)"
    )
    # about 17 characters of 7 pt text per inch: wrap the title on narrow sheets (few columns)
    fig.suptitle(textwrap.fill(title, max(20, int(columns * nodes * 0.45 * 17))), fontsize=7)
    fig.subplots_adjust(left=0.005, right=0.995, top=0.955, bottom=0.005, wspace=0.1, hspace=0.16)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150)
    plt.close(fig)
    return queries
