"""Locally optimal ego continuations for a reward w, and the validation weights of the study.

The planner maximises R(ξ) = w · φ_scaled(ξ) (the paper's linear reward, with the database's
feature scaling) over the ego's INTERVALS × 2 control parameters within [−1, 1], with scipy's
L-BFGS-B from several random starts (DESIGN.md section 2, "Validation trajectories"). The
gradient is a central finite difference, all 2·10 + 1 rollouts evaluated in one vectorised
batch; the runs of several starts and weight vectors go in lockstep, one batch for all of
them per round (the reactive environment car's per-step loop dominates a small batch). The
environment car is either reactive (an ``EnvCar``: it is re-simulated against every
candidate ego trajectory, as in the query database) or a fixed (STEPS + 1, 4) state array.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from app.driving.clips import segment_clip
from app.driving.dynamics import DT, INTERVALS, LANE_WIDTH, ROAD_EDGES, STEPS, rollout
from app.driving.features import FEATURE_NAMES, raw_features, scale_features
from app.driving.scenarios import FAMILIES, env_segment

FD_STEP = 1e-6
"""Central finite-difference step on the controls."""
HELD_FEATURES = ("road_boundary", "proximity")
"""Components of ŵ_j kept fixed in the perturbed weights (staying on the road, collisions)."""
PERTURB_SCALE = 0.5
RANDOM_SCALE = 2.0
OFFROAD_PENALTY = 50.0
"""Weight of the optional feasibility term for validation clips: mean squared distance beyond
the road edges, in lane widths. Not a reward feature: road_boundary is 0 far off the road, so
a plain w·φ optimum can leave the road entirely (seen in the participant pages). The study
server plans rating clips with it; the default planner is the paper's plain argmax of w·φ."""


@dataclass(frozen=True)
class EnvCar:
    """A reactive environment car at a segment start: state (4,), family index, params (4,)."""

    state: np.ndarray
    family: int
    params: np.ndarray


EnvModel = EnvCar | np.ndarray


@dataclass(frozen=True)
class PlannedSegment:
    """A planned ego segment: controls (INTERVALS, 2), states and env_states (STEPS + 1, 4),
    scaled and raw features (d,), the reward w · features, and the scenario family."""

    controls: np.ndarray
    states: np.ndarray
    env_states: np.ndarray
    features: np.ndarray
    raw_features: np.ndarray
    reward: float
    scenario: str | None = None

    def clip(self, *, t0: float = STEPS * DT, extra: dict | None = None) -> dict:
        """The JSON-able clip of the segment (default start time: after a q0 demo)."""
        return segment_clip(
            self.states,
            self.env_states,
            self.raw_features,
            self.features,
            scenario=self.scenario,
            t0=t0,
            extra=extra,
        )


def simulate_continuations(
    controls: np.ndarray, ego_state: np.ndarray, env: EnvModel
) -> tuple[np.ndarray, np.ndarray]:
    """Ego and environment states, each (B, STEPS + 1, 4), for controls (B, INTERVALS, 2)."""
    controls = np.asarray(controls, dtype=float)
    ego = rollout(np.broadcast_to(ego_state, (len(controls), 4)), controls)
    if isinstance(env, EnvCar):
        b = len(controls)
        family = np.full(b, env.family)
        env_states = env_segment(
            np.tile(env.state, (b, 1)), ego, family, np.tile(env.params, (b, 1))
        )
    else:
        env_states = np.broadcast_to(np.asarray(env, dtype=float), ego.shape)
    return ego, env_states


def continuation_rewards(
    w: np.ndarray,
    controls: np.ndarray,
    ego_state: np.ndarray,
    env: EnvModel,
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
) -> np.ndarray:
    """Rewards w · φ_scaled, shape (B,), of continuations with controls (B, INTERVALS, 2)."""
    ego, env_states = simulate_continuations(controls, ego_state, env)
    scaled = scale_features(raw_features(ego, env_states), feature_mean, feature_std)
    return scaled @ np.asarray(w, dtype=float)


def offroad_penalty(ego: np.ndarray) -> np.ndarray:
    """Mean squared distance (in lane widths) of the ego centre beyond the road edges: (B,)."""
    beyond = np.maximum(np.abs(ego[..., 0]) - ROAD_EDGES[1], 0.0) / LANE_WIDTH
    return np.mean(beyond**2, axis=-1)


def _rewards(batch, W, ego_state, env, mean, std, penalty) -> np.ndarray:
    """Reward − penalty·off-road of controls ``batch`` (B, 2·INTERVALS), row b scored with
    W[b]; row by row (sum of products, no BLAS), so a row's value does not depend on the
    batch it is in."""
    ego, env_states = simulate_continuations(batch.reshape(-1, INTERVALS, 2), ego_state, env)
    r = np.sum(scale_features(raw_features(ego, env_states), mean, std) * W, axis=1)
    if penalty:
        r = r - penalty * offroad_penalty(ego)
    return r


def _objectives(X, W, ego_state, env, mean, std, penalty):
    """Negative objectives (B,) and their central-difference gradients (B, k) at controls
    X (B, k) for reward weights W (B, d): all B·(2k + 1) rollouts in one batch."""
    B, k = X.shape
    steps = FD_STEP * np.eye(k)
    batch = np.concatenate([X[:, None], X[:, None] + steps, X[:, None] - steps], axis=1)
    W_rows = np.repeat(W, 2 * k + 1, axis=0)
    r = _rewards(batch.reshape(-1, k), W_rows, ego_state, env, mean, std, penalty)
    r = r.reshape(B, 2 * k + 1)
    return -r[:, 0], -(r[:, 1 : k + 1] - r[:, k + 1 :]) / (2 * FD_STEP)


class _Lockstep:
    """Runs several L-BFGS-B minimisations in lockstep, one thread each, evaluating all their
    pending objectives in one vectorised batch: the environment car's per-step Python loop
    is paid once per round instead of once per run. Each run sees exactly the values it would
    see alone (rows are scored independently), so the results equal sequential runs."""

    def __init__(self, evaluate, runs: int) -> None:
        self._evaluate = evaluate  # (ids, X) -> (f (B,), g (B, k))
        self._cond = threading.Condition()
        self._pending: dict[int, np.ndarray] = {}
        self._results: dict[int, tuple[float, np.ndarray]] = {}
        self._active = runs
        self._error: BaseException | None = None

    def objective(self, x: np.ndarray, run: int) -> tuple[float, np.ndarray]:
        with self._cond:
            self._pending[run] = np.array(x, dtype=float)
            self._flush()
            while run not in self._results:
                if self._error is not None:
                    raise RuntimeError("a batched planner evaluation failed") from self._error
                self._cond.wait()
            return self._results.pop(run)

    def finished(self) -> None:
        with self._cond:
            self._active -= 1
            self._flush()

    def _flush(self) -> None:
        """Evaluate once every active run is waiting (called with the condition held)."""
        if not self._pending or len(self._pending) < self._active or self._error is not None:
            return
        runs = sorted(self._pending)
        try:
            f, g = self._evaluate(runs, np.stack([self._pending[i] for i in runs]))
        except BaseException as exc:
            self._error = exc
            self._cond.notify_all()
            raise
        for j, run in enumerate(runs):
            self._results[run] = (float(f[j]), g[j])
        self._pending.clear()
        self._cond.notify_all()


def _minimise_all(starts: np.ndarray, W: np.ndarray, args: tuple, maxiter: int) -> list:
    """L-BFGS-B from every start (R, k), run r maximising with weights W[r]; the results."""
    bounds = [(-1.0, 1.0)] * starts.shape[1]
    ego_state, env, mean, std, penalty = args

    def evaluate(runs, X):
        return _objectives(X, W[runs], ego_state, env, mean, std, penalty)

    def lbfgs(fun, x0, fun_args=()):  # noqa: ANN001, ANN202
        return minimize(
            fun,
            x0,
            args=fun_args,
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": maxiter},
        )

    if len(starts) == 1:  # nothing to batch with: no thread
        return [lbfgs(lambda x: tuple(v[0] for v in evaluate([0], x[None])), starts[0])]
    lockstep = _Lockstep(evaluate, len(starts))
    results: list = [None] * len(starts)
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            results[i] = lbfgs(lockstep.objective, starts[i], (i,))
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            errors.append(exc)
        finally:
            lockstep.finished()

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(len(starts))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return results


def plan_continuations(
    ws: Sequence[np.ndarray],
    ego_state: np.ndarray,
    env: EnvModel,
    *,
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
    rng: np.random.Generator,
    restarts: int = 5,
    maxiter: int = 100,
    offroad: float = 0.0,
) -> list[PlannedSegment]:
    """The ego segment from ``ego_state`` that locally maximises w · φ_scaled (minus
    ``offroad`` × the mean squared lane widths beyond the road edges, when ``offroad`` > 0),
    for every w of ``ws``; all len(ws) × ``restarts`` L-BFGS-B runs go in lockstep.

    Args:
        ws: reward weight vectors (d,) on the scaled features.
        ego_state: (4,) ego state at the segment start.
        env: an ``EnvCar`` (reactive) or the environment car's fixed (STEPS + 1, 4) states.
        feature_mean, feature_std: (d,) scaling of the query database.
        rng: draws the uniform starting controls, (len(ws), restarts, 2·INTERVALS) in that
            order (deterministic for a seed).
        maxiter: L-BFGS-B iteration limit per start.
        offroad: weight of the feasibility term (e.g. ``OFFROAD_PENALTY`` for rating clips).
    """
    W = np.array([np.asarray(w, dtype=float) for w in ws])
    ego_state = np.asarray(ego_state, dtype=float)
    args = (ego_state, env, feature_mean, feature_std, offroad)
    starts = rng.uniform(-1.0, 1.0, size=(len(W), restarts, 2 * INTERVALS))
    results = _minimise_all(
        starts.reshape(-1, 2 * INTERVALS), np.repeat(W, restarts, 0), args, maxiter
    )
    out = []
    for j, w in enumerate(W):
        best = min(results[j * restarts : (j + 1) * restarts], key=lambda res: res.fun)
        controls = np.clip(best.x, -1.0, 1.0).reshape(INTERVALS, 2)
        out.append(_segment(controls, w, ego_state, env, feature_mean, feature_std))
    return out


def plan_continuation(
    w: np.ndarray,
    ego_state: np.ndarray,
    env: EnvModel,
    *,
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
    rng: np.random.Generator,
    restarts: int = 5,
    maxiter: int = 100,
    offroad: float = 0.0,
) -> PlannedSegment:
    """One w of :func:`plan_continuations` (its restarts still run in lockstep)."""
    return plan_continuations(
        [w],
        ego_state,
        env,
        feature_mean=feature_mean,
        feature_std=feature_std,
        rng=rng,
        restarts=restarts,
        maxiter=maxiter,
        offroad=offroad,
    )[0]


def _segment(controls, w, ego_state, env, mean, std) -> PlannedSegment:
    ego, env_states = simulate_continuations(controls[None], ego_state, env)
    raw = raw_features(ego, env_states)[0]
    scaled = scale_features(raw, mean, std)
    scenario = FAMILIES[env.family] if isinstance(env, EnvCar) else None
    return PlannedSegment(
        controls, ego[0], np.array(env_states[0]), scaled, raw, float(scaled @ w), scenario
    )


def plan_for_query(
    db,
    query_index: int,
    w: np.ndarray,
    rng: np.random.Generator,
    *,
    restarts: int = 5,
    offroad: float = 0.0,
) -> PlannedSegment:
    """Plan the continuation of query ``query_index``'s q0 demo for w (a validation clip).

    ``db`` is a ``QueryDatabase``; the segment starts at q0's last ego and environment-car
    states, with the query's reactive environment car and the database's scaling.
    """
    return _plan_from(db, query_start(db, query_index), [w], rng, restarts, offroad)[0]


def _plan_from(db, start, ws, rng, restarts: int, offroad: float) -> list[PlannedSegment]:
    """Plan from a query start (ego state, env car) with the database's feature scaling."""
    ego_state, env = start
    return plan_continuations(
        ws,
        ego_state,
        env,
        feature_mean=db.feature_mean,
        feature_std=db.feature_std,
        rng=rng,
        restarts=restarts,
        offroad=offroad,
    )


def query_start(db, query_index: int) -> tuple[np.ndarray, EnvCar]:
    """The ego state (4,) and ``EnvCar`` at the end of a database query's q0 demo."""
    tree = db.tree_states(query_index)
    env = EnvCar(tree.env_end[0, 0], int(db.family[query_index]), db.scenario_params[query_index])
    return tree.ego_end[0, 0], env


def validation_weights(
    w_hat_1: np.ndarray,
    w_hat_2: np.ndarray,
    rng: np.random.Generator,
    *,
    random_centre: int | None = None,
) -> dict[str, np.ndarray]:
    """The five reward vectors of one rating question (the paper's user study, section V-E).

    - "w1", "w2": copies of ŵ_1, ŵ_2 (posterior means);
    - "w1_perturbed", "w2_perturbed": w^p_j ~ N(ŵ_j, (0.5 |ŵ_j|)²) elementwise, except the
      road-boundary and proximity (collision) components, held at ŵ_j's values;
    - "random": w_r ~ N(ŵ_j, (2 |ŵ_j|)²) elementwise (no component held), centred on ŵ_j for
      j = ``random_centre`` (0 → ŵ_1, 1 → ŵ_2), or j uniformly at random when None.
    No vector is normalised: the planner's argmax does not depend on the scale of w.
    Draw order (for reproducibility): w1_perturbed, w2_perturbed, the centre, random.
    """
    hats = [np.asarray(w_hat_1, dtype=float), np.asarray(w_hat_2, dtype=float)]
    held = [FEATURE_NAMES.index(name) for name in HELD_FEATURES]
    out = {"w1": hats[0].copy(), "w2": hats[1].copy()}
    for j, hat in enumerate(hats, start=1):
        w = rng.normal(hat, PERTURB_SCALE * np.abs(hat))
        w[held] = hat[held]
        out[f"w{j}_perturbed"] = w
    centre = int(rng.integers(2)) if random_centre is None else int(random_centre)
    out["random"] = rng.normal(hats[centre], RANDOM_SCALE * np.abs(hats[centre]))
    return out


def plan_validation(
    db,
    query_index: int,
    weights: Mapping[str, np.ndarray],
    rng: np.random.Generator,
    *,
    restarts: int = 5,
    offroad: float = 0.0,
) -> dict[str, PlannedSegment]:
    """Plan the continuation of a query's q0 demo for each named weight vector (all runs in
    lockstep, see :func:`plan_continuations`)."""
    plans = _plan_from(
        db, query_start(db, query_index), list(weights.values()), rng, restarts, offroad
    )
    return dict(zip(weights, plans, strict=True))
