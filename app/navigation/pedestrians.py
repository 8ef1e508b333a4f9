"""The pedestrians: behaviours with random parameters and a social-force walking law.

A pedestrian's state is (x, y, θ, vₓ, v_y); its behaviour is the six numbers ``PARAMS``: a goal
(g_x, g_y), a desired speed, the time it starts walking (s from the query's start), and a stop
window [t_stop, t_stop + stop_for) in which it stands still (someone stops suddenly). Each step
(``step``) it accelerates towards its preferred velocity (towards the goal at the desired speed
while active, slowing within ``ARRIVE`` of the goal) with time constant ``TAU``, is pushed away
from the other pedestrians and the robot (exponential social forces, people give the robot more
room), steps aside to its right for someone ahead of it (the robot included), and slides along
walls (``scene.keep_on_floor``). Pedestrians react to the robot, so each option of a query
has its own pedestrian motion, always continuing its parent's end state: a query is continuous
for every agent.

A query's *family* (``FAMILIES``) sets its main pedestrians; the others are background
(``BEHAVIOURS`` lists every behaviour label).
"""

from __future__ import annotations

import numpy as np

from app.navigation import robot as rb
from app.navigation.scene import (
    CORRIDOR_Y,
    DOORS,
    FLOOR_X,
    HALL_WIDTH,
    keep_on_floor,
)

RADIUS = 0.25
PEDESTRIANS = 3
TAU = 0.4
ARRIVE = 0.8
PUSH_PED, RANGE_PED = 2.0, 0.3
PUSH_ROBOT, RANGE_ROBOT = 2.5, 0.45
SIDESTEP_PED, SIDESTEP_ROBOT, SIDESTEP_RANGE = 0.6, 1.4, 0.8
MAX_TURN_STEP = 0.35
"""Largest heading change per step (rad), so a turning person does not flicker."""
NEVER = 99.0
PARAMS = ("goal_x", "goal_y", "speed", "t_start", "t_stop", "stop_for")
FAMILIES = ("walk_towards", "walk_across", "run_across", "stop_suddenly", "group", "stand_talk")
BEHAVIOURS = FAMILIES + ("walk_along", "oncoming_wall_side", "stand")
STATE_COLUMNS = 5
WALK_OFF = (FLOOR_X[0] + 0.5, FLOOR_X[1] - 0.5)
"""x goals of people walking along the hallway: beyond the view, where they walk out of it."""


def step(peds: np.ndarray, params: np.ndarray, robot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """One step of every pedestrian (module docstring).

    Args:
        peds: (B, P, 5) states; params: (B, P, 6) behaviours; robot: (B, 4) robot states;
        t: (B,) time since the query's start (s).

    Returns:
        (B, P, 5) the next states.
    """
    pos, vel, heading = peds[..., :2], peds[..., 3:5], peds[..., 2]
    g = params[..., :2] - pos
    dist = np.linalg.norm(g, axis=-1)
    e = g / np.maximum(dist, 1e-9)[..., None]
    tt = t[:, None]
    stopped = (tt >= params[..., 4]) & (tt < params[..., 4] + params[..., 5])
    active = (tt >= params[..., 3]) & ~stopped
    pref = (params[..., 2] * active * np.clip(dist / ARRIVE, 0.0, 1.0))[..., None] * e
    force = (pref - vel) / TAU
    walking = np.linalg.norm(pref, axis=-1, keepdims=True) > 0.3  # not arriving or standing
    right = np.stack([e[..., 1], -e[..., 0]], axis=-1)
    # other pedestrians
    rel = pos[:, None, :, :] - pos[:, :, None, :]  # [b, i, j] = pos_j - pos_i
    d = np.linalg.norm(rel, axis=-1)
    np.einsum("bii->bi", d)[:] = np.inf
    u = rel / np.where(np.isfinite(d), d, 1.0)[..., None]
    gap = d - 2 * RADIUS
    force -= ((PUSH_PED * np.exp(-gap / RANGE_PED))[..., None] * u).sum(axis=2)
    force += walking * _sidestep(rel, gap, e, right, SIDESTEP_PED).sum(axis=2)
    # the robot
    rel_r = (robot[:, None, :2] - pos)[:, :, None, :]
    d_r = np.linalg.norm(rel_r, axis=-1)
    gap_r = d_r - RADIUS - rb.RADIUS
    force -= ((PUSH_ROBOT * np.exp(-gap_r / RANGE_ROBOT))[..., None] * rel_r / d_r[..., None])[
        :, :, 0
    ]
    force += walking * _sidestep(rel_r, gap_r, e, right, SIDESTEP_ROBOT)[:, :, 0]
    vel = vel + rb.DT * force
    cap = np.maximum(1.2 * params[..., 2], 0.6)[..., None]
    speed = np.linalg.norm(vel, axis=-1, keepdims=True)
    vel = vel * np.minimum(1.0, cap / np.maximum(speed, 1e-9))
    new = keep_on_floor(pos + rb.DT * vel, RADIUS)
    vel = (new - pos) / rb.DT
    speed = np.linalg.norm(vel, axis=-1)
    target = np.arctan2(vel[..., 1], vel[..., 0])
    turn = np.clip(_wrap(target - heading), -MAX_TURN_STEP, MAX_TURN_STEP)
    heading = np.where(speed > 0.2, heading + turn, heading)
    return np.concatenate([new, heading[..., None], vel], axis=-1)


def _sidestep(rel, gap, e, right, strength: float) -> np.ndarray:
    """Step to the right (or left, if the other is already on the right) for someone ahead:
    rel (B, P, J, 2) other minus self, gap (B, P, J) between the discs (inf for oneself),
    e/right (B, P, 2) → (B, P, J, 2)."""
    ahead = np.einsum("bpjk,bpk->bpj", rel, e)
    lateral = np.einsum("bpjk,bpk->bpj", rel, right)
    side = np.where(lateral > 0.05, -1.0, 1.0)
    gap = np.where(np.isfinite(gap), gap, 1e9)
    mag = strength * np.exp(-np.maximum(gap, 0.0) / SIDESTEP_RANGE) * ((ahead > 0) & (ahead < 3))
    return (mag * side)[..., None] * right[:, :, None, :]


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _walker(x, y, gx, gy, speed, t_start=0.0, t_stop=NEVER, stop_for=0.0):
    """State (n, 5) and params (n, 6) of walkers starting at (x, y) towards (gx, gy)."""
    x, y, gx, gy, speed = np.broadcast_arrays(*map(np.asarray, (x, y, gx, gy, speed)))
    t_start = np.broadcast_to(t_start, x.shape)
    heading = np.arctan2(gy - y, gx - x)
    v = np.where(t_start <= 0, speed, 0.0)
    state = np.stack([x, y, heading, v * np.cos(heading), v * np.sin(heading)], axis=-1)
    params = np.stack(
        np.broadcast_arrays(gx, gy, speed, t_start, t_stop, stop_for), axis=-1
    ).astype(float)
    return state, params


def _crossers(rng, n: int, speed, t_start):
    door = np.asarray(DOORS)[rng.integers(0, len(DOORS), n)]
    up = rng.uniform(size=n) < 0.5
    y0 = np.where(up, -1.1, HALL_WIDTH + 1.1)
    gy = np.where(up, CORRIDOR_Y[1] - 0.3, CORRIDOR_Y[0] + 0.3)
    x = door + rng.uniform(-0.15, 0.15, n)
    return _walker(x, y0, x, gy, speed, t_start)


def _family(rng, name: str, n: int, robot0: np.ndarray) -> tuple[list, list, list]:
    """The main pedestrians of ``n`` queries of one family: lists of (state, params, kind)."""
    ry = robot0[:, 1]
    kind = BEHAVIOURS.index(name)
    if name == "walk_towards":
        y = np.clip(ry + rng.uniform(-0.6, 0.6, n), 0.6, HALL_WIDTH - 0.6)
        s, p = _walker(rng.uniform(9, 12.5, n), y, WALK_OFF[0], y + rng.uniform(-0.3, 0.3, n),
                       rng.uniform(1.0, 1.4, n))  # fmt: skip
        return [s], [p], [kind]
    if name in ("walk_across", "run_across"):
        run = name == "run_across"
        speed = rng.uniform(2.2, 2.8, n) if run else rng.uniform(1.0, 1.4, n)
        s, p = _crossers(rng, n, speed, rng.uniform(1.0, 5.5, n) if run else rng.uniform(0, 4, n))
        return [s], [p], [kind]
    if name == "stop_suddenly":
        y = np.clip(ry + rng.uniform(-0.4, 0.4, n), 0.6, HALL_WIDTH - 0.6)
        s, p = _walker(robot0[:, 0] + rng.uniform(2.2, 4.0, n), y, WALK_OFF[1], y,
                       rng.uniform(0.6, 0.9, n), 0.0, rng.uniform(0.5, 5.0, n),
                       rng.uniform(1.5, 4.0, n))  # fmt: skip
        return [s], [p], [kind]
    if name == "group":
        x, yc = rng.uniform(9.5, 12.5, n), rng.uniform(1.0, HALL_WIDTH - 1.0, n)
        speed = rng.uniform(0.9, 1.2, n)
        out = [_walker(x, yc + dy, WALK_OFF[0], yc + dy, speed) for dy in (-0.4, 0.4)]
        return [o[0] for o in out], [o[1] for o in out], [kind, kind]
    if name == "stand_talk":
        x, yc = rng.uniform(4.5, 9.0, n), rng.uniform(0.9, HALL_WIDTH - 0.9, n)
        states, params = [], []
        for dx, facing in ((-0.45, 0.0), (0.45, np.pi)):
            s, p = _walker(x + dx, yc, x + dx, yc, 0.5)
            s[:, 2], s[:, 3:] = facing, 0.0
            states.append(s)
            params.append(p)
        return states, params, [kind, kind]
    raise ValueError(f"unknown pedestrian family {name!r}")


def _background(rng, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One background pedestrian for each of ``n`` queries: (state, params, kind)."""
    choice = rng.integers(0, 4, n)
    wall = np.where(rng.uniform(size=n) < 0.5, 0.5 + 0.4 * rng.uniform(size=n),
                    HALL_WIDTH - 0.5 - 0.4 * rng.uniform(size=n))  # fmt: skip
    along = _walker(rng.uniform(3, 8, n), rng.uniform(0.5, HALL_WIDTH - 0.5, n),
                    WALK_OFF[1], 0.0, rng.uniform(0.7, 1.1, n))  # fmt: skip
    along[1][:, 1] = along[0][:, 1]  # walks straight along the hallway
    along[0][:, 2:] = _walker(0, 0, 1, 0, along[1][:, 2])[0][:, 2:]
    oncoming = _walker(rng.uniform(8, 13, n), wall, WALK_OFF[0], wall, rng.uniform(0.9, 1.3, n))
    stand_y = np.where(wall < HALL_WIDTH / 2, 0.45, HALL_WIDTH - 0.45)
    stand = _walker(rng.uniform(3, 12, n), stand_y, 0.0, 0.0, 0.5)
    stand[1][:, :2] = stand[0][:, :2]
    stand[0][:, 2] = np.where(stand_y < HALL_WIDTH / 2, np.pi / 2, -np.pi / 2)
    stand[0][:, 3:] = 0.0
    across = _crossers(rng, n, rng.uniform(0.9, 1.3, n), rng.uniform(2.0, 7.0, n))
    options = (along, oncoming, stand, across)
    kinds = np.array([BEHAVIOURS.index(k) for k in
                      ("walk_along", "oncoming_wall_side", "stand", "walk_across")])  # fmt: skip
    state = np.choose(choice[:, None], [o[0] for o in options])
    params = np.choose(choice[:, None], [o[1] for o in options])
    return state, params, kinds[choice]


MIN_START_GAP = 0.3
"""Smallest gap (m) between two pedestrians at a query's start (a group walks 0.3 apart)."""
MIN_ROBOT_START_GAP = 1.5
"""Smallest gap (m) between the robot and a pedestrian at a query's start."""


def sample_scenarios(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``n`` scenarios, families balanced (shuffled): robot and pedestrian start states, the
    pedestrians' behaviours and kinds; starts closer than ``MIN_START_GAP`` /
    ``MIN_ROBOT_START_GAP`` are redrawn.

    Returns:
        {"family": (n,) int8, "robot0": (n, 4), "peds0": (n, P, 5), "ped_params": (n, P, 6),
        "ped_kind": (n, P) int8}.
    """
    family = rng.permutation(np.arange(n) % len(FAMILIES)).astype(np.int8)
    return draw_scenarios(family, rng)


def draw_scenarios(family: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Scenarios of the given families (see ``sample_scenarios``)."""
    n = len(family)
    out = {
        "family": np.asarray(family, dtype=np.int8),
        "robot0": np.zeros((n, 4)),
        "peds0": np.zeros((n, PEDESTRIANS, STATE_COLUMNS)),
        "ped_params": np.zeros((n, PEDESTRIANS, len(PARAMS))),
        "ped_kind": np.zeros((n, PEDESTRIANS), dtype=np.int8),
    }
    todo = np.arange(n)
    for _ in range(1000):
        if todo.size == 0:
            return out
        _draw_into(out, todo, rng)
        todo = todo[~_starts_apart(out["robot0"][todo], out["peds0"][todo])]
    raise RuntimeError("could not draw pedestrian starts apart")


def _draw_into(out: dict, rows: np.ndarray, rng: np.random.Generator) -> None:
    m = rows.size
    robot0 = np.stack([rng.uniform(0.8, 1.6, m), rng.uniform(1.0, HALL_WIDTH - 1.0, m),
                       rng.normal(0.0, 0.05, m), rng.uniform(0.5, 1.0, m)], axis=-1)  # fmt: skip
    out["robot0"][rows] = robot0
    for f, name in enumerate(FAMILIES):
        sel = rows[out["family"][rows] == f]
        if sel.size == 0:
            continue
        states, params, kinds = _family(rng, name, sel.size, out["robot0"][sel])
        for i in range(PEDESTRIANS):
            if i < len(states):
                s, p, k = states[i], params[i], np.full(sel.size, kinds[i])
            else:
                s, p, k = _background(rng, sel.size)
            out["peds0"][sel, i], out["ped_params"][sel, i], out["ped_kind"][sel, i] = s, p, k


def _starts_apart(robot0: np.ndarray, peds0: np.ndarray) -> np.ndarray:
    pos = peds0[..., :2]
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    np.einsum("bii->bi", d)[:] = np.inf
    d_r = np.linalg.norm(pos - robot0[:, None, :2], axis=-1)
    return ((d - 2 * RADIUS).min(axis=(1, 2)) >= MIN_START_GAP) & (
        (d_r - RADIUS - rb.RADIUS).min(axis=1) >= MIN_ROBOT_START_GAP
    )
