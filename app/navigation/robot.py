"""The robot (the participant's "you"): a unicycle and its manoeuvre library.

State (x, y, θ, v): position (m), heading (rad from +x) and forward speed (m/s); controls
acceleration a and turn rate ω, explicit Euler with ``DT``:
x' = v cos θ, y' = v sin θ, θ' = ω, v' = a, with v ∈ [0, ``MAX_SPEED``],
a ∈ [−``MAX_DECEL``, ``MAX_ACCEL``], |ω| ≤ ``MAX_TURN``.

A manoeuvre is a small controller: a target lateral position y* and a speed target v₁ until
t_switch (s from the segment's start), v₂ after it. The robot steers towards y* (heading
target clip(``K_Y``·(y* − y), ±``MAX_CROSS_HEADING``)) and tracks the speed target, both within
the bounds above. ``PARAMS`` name the four stored numbers of each segment; ``sample_manoeuvres``
draws them from a start state (and the pedestrians, for the swerve).
"""

from __future__ import annotations

import numpy as np

from app.navigation.scene import HALL_WIDTH

DT = 0.1
STEPS = 30
"""Steps per segment (3 s)."""
RADIUS = 0.3
MAX_SPEED = 1.3
MAX_ACCEL = 1.0
MAX_DECEL = 1.5
MAX_TURN = 1.2
MAX_CROSS_HEADING = 0.7
K_Y, K_HEADING, K_SPEED = 1.2, 2.5, 2.0
LANE_MIN, LANE_MAX = 0.65, HALL_WIDTH - 0.65
"""Range of the lateral targets y* (the robot keeps 0.35 m from the walls)."""
NO_SWITCH = 99.0

MANOEUVRES = (
    "go_fast",
    "cruise",
    "slow_down",
    "yield_stop",
    "pass_left",
    "pass_right",
    "wait_then_go",
    "swerve_wide",
)
PARAMS = ("v1", "y_target", "t_switch", "v2")


def controls(state: np.ndarray, params: np.ndarray, t: float) -> np.ndarray:
    """(a, ω) of the robots ``state`` (B, 4) under manoeuvre ``params`` (B, 4) at segment time
    ``t`` (s), (B, 2), within the bounds of the module docstring."""
    y, theta, v = state[:, 1], state[:, 2], state[:, 3]
    v_target = np.where(t < params[:, 2], params[:, 0], params[:, 3])
    heading_target = np.clip(K_Y * (params[:, 1] - y), -MAX_CROSS_HEADING, MAX_CROSS_HEADING)
    omega = np.clip(K_HEADING * (heading_target - theta), -MAX_TURN, MAX_TURN)
    accel = np.clip(K_SPEED * (v_target - v), -MAX_DECEL, MAX_ACCEL)
    return np.stack([accel, omega], axis=-1)


def step(state: np.ndarray, control: np.ndarray) -> np.ndarray:
    """One Euler step of the unicycle, (B, 4) → (B, 4)."""
    x, y, theta, v = state.T
    a, omega = control.T
    return np.stack(
        [
            x + DT * v * np.cos(theta),
            y + DT * v * np.sin(theta),
            theta + DT * omega,
            np.clip(v + DT * a, 0.0, MAX_SPEED),
        ],
        axis=-1,
    )


def sample_manoeuvres(
    robot0: np.ndarray, peds0: np.ndarray, rng: np.random.Generator, avoid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Draw a manoeuvre per segment start.

    Args:
        robot0: (B, 4) robot start states; peds0: (B, P, 5) pedestrian start states.
        avoid: (B,) manoeuvre index not to draw (the sibling option's), or −1.

    Returns:
        (manoeuvre (B,) int8, params (B, 4) float32 rounded, as stored).
    """
    b = len(robot0)
    m = rng.integers(0, len(MANOEUVRES), size=b)
    clash = m == avoid
    m[clash] = (m[clash] + rng.integers(1, len(MANOEUVRES), size=int(clash.sum()))) % len(
        MANOEUVRES
    )
    y0 = robot0[:, 1]
    u = rng.uniform(size=(b, 4))
    shift = 0.7 + 0.6 * u[:, 1]
    nearest = np.argmin(np.linalg.norm(peds0[:, :, :2] - robot0[:, None, :2], axis=-1), axis=1)
    ped_y = peds0[np.arange(b), nearest, 1]
    far_side = np.where(ped_y > HALL_WIDTH / 2, LANE_MIN, LANE_MAX)
    table = {
        "go_fast": (1.1 + 0.2 * u[:, 0], y0 + 0.4 * (u[:, 1] - 0.5), NO_SWITCH, 0.0),
        "cruise": (0.7 + 0.3 * u[:, 0], y0 + 0.2 * (u[:, 1] - 0.5), NO_SWITCH, 0.0),
        "slow_down": (0.2 + 0.3 * u[:, 0], y0 + 0.2 * (u[:, 1] - 0.5), NO_SWITCH, 0.0),
        "yield_stop": (0.0, y0 + 0.6 * (u[:, 1] - 0.5), NO_SWITCH, 0.0),
        "pass_left": (0.7 + 0.4 * u[:, 0], y0 + shift, NO_SWITCH, 0.0),
        "pass_right": (0.7 + 0.4 * u[:, 0], y0 - shift, NO_SWITCH, 0.0),
        "wait_then_go": (0.0, y0 + 0.2 * (u[:, 1] - 0.5), 0.8 + 1.2 * u[:, 2], 0.8 + 0.4 * u[:, 3]),
        "swerve_wide": (0.8 + 0.4 * u[:, 0], far_side, NO_SWITCH, 0.0),
    }
    params = np.zeros((b, 4))
    for i, name in enumerate(MANOEUVRES):
        rows = m == i
        for j, value in enumerate(table[name]):
            params[rows, j] = np.broadcast_to(value, (b,))[rows]
    params[:, 1] = np.clip(params[:, 1], LANE_MIN, LANE_MAX)
    return m.astype(np.int8), params.astype(np.float32)
