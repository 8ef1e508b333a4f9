"""Rating items: the paper's validation weights and continuations a person can judge.

A rating item (the paper's user study, section V-E; DESIGN.md section 2) is a q0 demo and the
planned continuations of its validation weights: ŵ_j and a perturbation of it for each shown
mode, and one random vector. Every continuation must pass ``quality.rating_clip_checks`` (the
query database's bar: on the asphalt, within 25°, clear of the other car; never reversing),
and no two may be near-identical (``DUPLICATE_DISTANCE``), or the comparison tells nothing.
:func:`plan_rating_item` plans the paper's draw, then repairs what fails: a drawn vector
(perturbed, random) is redrawn from its own distribution, a learned ŵ_j is replanned with more
restarts, and when ŵ_j itself cannot be shown (or two modes plan alike) from this demo, another
demo is drawn. What was done is returned as a JSON-able record, stored with the item.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.driving.dynamics import CAR_LENGTH, LANE_WIDTH, ROAD_EDGES, in_collision
from app.driving.features import FEATURE_NAMES
from app.driving.planner import OFFROAD_PENALTY, PlannedSegment, plan_validation, query_start
from app.driving.quality import RATING_CHECKS, rating_clip_checks

HELD_FEATURES = ("road_boundary", "proximity")
"""Components of ŵ_j kept fixed in the perturbed weights (staying on the road, collisions)."""
HELD = tuple(FEATURE_NAMES.index(name) for name in HELD_FEATURES)
"""Their indices (0 and 3): :func:`design`'s default ``held``."""
PERTURB_SCALE = 0.5
RANDOM_SCALE = 2.0
DUPLICATE_DISTANCE = CAR_LENGTH
"""Two continuations whose ego cars are never a car length apart (0.15 road units, 0.9 of a
lane) are near-identical: a person sees the same clip twice (with one car width, 0.075, clips
that ended half a lane apart still looked alike, frame by frame in Chromium)."""
MAX_REDRAWS = 6
"""Rounds of redrawing (each redraws every failing or duplicated drawn vector once)."""
WIDEN = 1.5
"""The n-th redraw of a vector draws with its spread times WIDEN^n, up to ``MAX_WIDEN``: a
saturated plan (full speed in lane, a stop) is the same for every nearby w, so the nearest
vectors that plan a visibly different clip lie a little farther out."""
MAX_WIDEN = RANDOM_SCALE / PERTURB_SCALE
"""A perturbation is never drawn wider than the random vector (4 × its spread)."""
MAX_DEMOS = 5
"""Demos tried per item while a check fails or two clips look alike (5: with 3, one item of 31
in the test over 169 vectors kept two look-alike drawn clips on the 0.03 database)."""
REPLAN_RESTARTS = 4
"""A learned ŵ_j that fails a check is replanned with this many times the restarts."""


def unit_scale(w_hats: np.ndarray) -> np.ndarray:
    """ŵ_j (k, d) divided by max(1, max_j ‖ŵ_j‖): the rating clips' feasibility penalty
    ``OFFROAD_PENALTY`` is weighed against rewards of ‖w‖ ≤ 1 (the unit prior bound it was
    tuned with), so posterior means under a wider prior bound (``priors.DEFAULT_BOUND``) are
    brought back to that scale. Directions are kept, and means already in the unit ball are
    returned unchanged (bit for bit), so studies with bound 1 plan exactly as before."""
    w_hats = np.asarray(w_hats, dtype=float)
    top = float(np.max(np.linalg.norm(w_hats, axis=-1)))
    return w_hats if top <= 1.0 else w_hats / top


def _perturbed(
    hat: np.ndarray, rng: np.random.Generator, widen: float = 1.0, held: Sequence[int] = HELD
) -> np.ndarray:
    """w^p ~ N(ŵ, (0.5 · widen · |ŵ|)²) elementwise, the ``held`` components (default
    ``HELD_FEATURES``) held at ŵ's (``widen`` > 1: a redraw, see ``WIDEN``)."""
    w = rng.normal(hat, PERTURB_SCALE * widen * np.abs(hat))
    if len(held):
        w[list(held)] = hat[list(held)]
    return w


def _random(hat: np.ndarray, rng: np.random.Generator, widen: float = 1.0) -> np.ndarray:
    """w_r ~ N(ŵ, (2 · widen · |ŵ|)²) elementwise (no component held)."""
    return rng.normal(hat, RANDOM_SCALE * widen * np.abs(hat))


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
    return mode_validation_weights([w_hat_1, w_hat_2], rng, random_centre=random_centre)


def mode_validation_weights(
    w_hats: Sequence[np.ndarray],
    rng: np.random.Generator,
    *,
    random_centre: int | None = None,
    modes: Sequence[int] | None = None,
) -> dict[str, np.ndarray]:
    """The paper's rating-question design generalised to k learned modes: k + k + 1 vectors.

    "w{j}" = ŵ_j and "w{j}_perturbed" (as in :func:`validation_weights`) for every mode j of
    ``modes`` (default all, 0-based indices into ``w_hats``; a subset keeps items short for
    large k), then one "random" vector centred on ŵ_c for c = ``random_centre`` or drawn
    uniformly among ``modes``. For k = 2 and all modes this is exactly
    :func:`validation_weights`, draw for draw (perturbations in mode order, the centre, the
    random vector).

    Args:
        w_hats: k reward-weight vectors (d,) (posterior means ŵ_1 … ŵ_k).
        rng: the generator all draws come from.
    """
    return design(w_hats, rng, random_centre=random_centre, modes=modes)[0]


def design(
    w_hats: Sequence[np.ndarray],
    rng: np.random.Generator,
    *,
    random_centre: int | None = None,
    modes: Sequence[int] | None = None,
    held: Sequence[int] = HELD,
) -> tuple[dict[str, np.ndarray], int]:
    """:func:`mode_validation_weights` and the random vector's centre (0-based mode), the
    perturbations holding the components ``held`` (indices; default driving's
    ``HELD_FEATURES``; ``()`` for a world whose every component is perturbed, e.g. the
    database rating items of ``app.worlds.db_rating``). Same draws, in the same order, for any
    ``held``."""
    hats = [np.asarray(w, dtype=float) for w in w_hats]
    chosen = list(range(len(hats))) if modes is None else [int(j) for j in modes]
    if not chosen or any(not 0 <= j < len(hats) for j in chosen) or len(set(chosen)) < len(chosen):
        raise ValueError(f"modes must be distinct indices in [0, {len(hats)})")
    out = {f"w{j + 1}": hats[j].copy() for j in chosen}
    for j in chosen:
        out[f"w{j + 1}_perturbed"] = _perturbed(hats[j], rng, held=held)
    drawn = random_centre is None
    centre = chosen[int(rng.integers(len(chosen)))] if drawn else int(random_centre)
    out["random"] = _random(hats[centre], rng)
    return out, centre


def demo_query(db, allowed: np.ndarray, rng: np.random.Generator, tries: int = 100) -> int:  # noqa: ANN001
    """A random demo of ``allowed`` whose q0 ends with the ego car on the road, clear of the
    other car (``db``: a ``QueryDatabase``)."""
    q = int(rng.choice(allowed))
    for _ in range(tries):
        ego, env = query_start(db, q)
        if abs(ego[0]) < ROAD_EDGES[1] - LANE_WIDTH / 2 and not in_collision(ego, env.state):
            return q
        q = int(rng.choice(allowed))
    return q


def path_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between two ego cars' positions over a clip (states (T, 4) each)."""
    return float(np.max(np.linalg.norm(np.asarray(a)[:, :2] - np.asarray(b)[:, :2], axis=-1)))


def _drawn(name: str) -> bool:
    return name == "random" or name.endswith("_perturbed")


@dataclass
class _Review:
    """What is wrong with an item's plans: failed checks by variant, near-identical pairs."""

    failed: dict[str, list[str]]
    duplicates: list[tuple[str, str, float]]

    @classmethod
    def of(cls, plans: dict[str, PlannedSegment]) -> _Review:
        names = list(plans)
        checks = rating_clip_checks(
            np.array([plans[n].states for n in names]),
            np.array([plans[n].env_states for n in names]),
        )
        failed = {
            n: [c for c in RATING_CHECKS if not checks[c][i]]
            for i, n in enumerate(names)
            if not all(checks[c][i] for c in RATING_CHECKS)
        }
        duplicates = []
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                d = path_distance(plans[a].states, plans[b].states)
                if d < DUPLICATE_DISTANCE:
                    duplicates.append((a, b, d))
        return cls(failed, duplicates)

    @property
    def ok(self) -> bool:
        return not self.failed and not self.duplicates

    def problems(self) -> int:
        return len(self.failed) + len(self.duplicates)

    def drawn_problems(self) -> int:
        """Problems a redraw could fix: a failing drawn vector, a pair with a drawn one."""
        pairs = sum(1 for a, b, _ in self.duplicates if _drawn(a) or _drawn(b))
        return sum(1 for n in self.failed if _drawn(n)) + pairs

    def to_redraw(self, redrawn: dict[str, int]) -> list[str]:
        """Drawn vectors to draw again: failing ones, and one of each near-identical pair (a
        learned ŵ_j is never redrawn; of two drawn ones the one redrawn less often so far, the
        random vector first on a tie: redrawing one side alone can land on the same clip)."""
        out = [n for n in self.failed if _drawn(n)]
        for a, b, _ in self.duplicates:
            if a in out or b in out or not (_drawn(a) or _drawn(b)):
                continue
            if _drawn(a) and _drawn(b):
                pick = min((b, a), key=lambda n: (redrawn.get(n, 0), n != "random"))
            else:
                pick = a if _drawn(a) else b
            out.append(pick)
        return out

    def record(self) -> dict:
        return {
            "failed": self.failed,
            "duplicates": [[a, b, round(d, 4)] for a, b, d in self.duplicates],
        }


@dataclass
class RatingPlan:
    """A planned rating item: its demo, the vectors and plans by variant name, the record."""

    db_query: int
    weights: dict[str, np.ndarray]
    plans: dict[str, PlannedSegment]
    record: dict


def plan_rating_item(
    db,  # noqa: ANN001
    w_hats: Sequence[np.ndarray],
    rng: np.random.Generator,
    *,
    allowed: np.ndarray,
    modes: Sequence[int] | None = None,
    restarts: int = 2,
) -> RatingPlan:
    """Plan a rating item whose continuations pass the checks and differ (module docstring).

    Args:
        db: the ``QueryDatabase``; allowed: the queries a demo may come from.
        w_hats: the learned ŵ_j (k, d), already on the penalty's scale (:func:`unit_scale`).
        rng: every draw (demo, vectors, planner starts) comes from it, so an item replays.
        modes: the modes shown (:func:`mode_validation_weights`); restarts: per vector.

    Returns the plan with ``record``: per demo tried, its query, the vectors redrawn (count by
    name; the n-th redraw is WIDEN^n wider), ŵ_j replanned, and what still failed;
    ``passed`` (every check, no near-identical pair), ``min_distance`` (closest pair of the
    item) and ``checks`` (the check names).
    """
    attempts, best = [], None
    for _ in range(MAX_DEMOS):
        q = demo_query(db, allowed, rng)
        weights, centre = design(w_hats, rng, modes=modes)
        plans = plan_validation(db, q, weights, rng, restarts=restarts, offroad=OFFROAD_PENALTY)
        review, redrawn, replanned = _repair(db, q, w_hats, centre, weights, plans, rng, restarts)
        attempts.append({"db_query": q, "redrawn": redrawn, "replanned": replanned,
                         **review.record()})  # fmt: skip
        if best is None or _rank(review) < _rank(best[3]):
            best = (q, weights, plans, review)
        if review.ok:
            break
    q, weights, plans, review = best
    names = list(plans)
    distances = [path_distance(plans[a].states, plans[b].states)
                 for i, a in enumerate(names) for b in names[i + 1 :]]  # fmt: skip
    record = {
        "passed": review.ok,
        "min_distance": round(min(distances), 4) if distances else None,
        "checks": list(RATING_CHECKS),
        "duplicate_distance": DUPLICATE_DISTANCE,
        "attempts": attempts,
    }
    return RatingPlan(q, weights, plans, record)


def _rank(review: _Review) -> tuple[int, int]:
    """Which demo's item to keep: fewest problems a redraw should have fixed (drawn vectors),
    then fewest in all (two learned modes that plan alike are the learning's, not planning's)."""
    return review.drawn_problems(), review.problems()


def _repair(db, q, w_hats, centre, weights, plans, rng, restarts):  # noqa: ANN001, ANN202
    """Redraw failing or duplicated drawn vectors and replan failing ŵ_j once, in place;
    (the last review, redraw counts by name, the ŵ_j replanned)."""
    hats = [np.asarray(w, dtype=float) for w in w_hats]
    redrawn: dict[str, int] = {}
    replanned: list[str] = []
    review = _Review.of(plans)
    for _ in range(MAX_REDRAWS):
        fixed = [n for n in review.failed if not _drawn(n) and n not in replanned]
        again = review.to_redraw(redrawn)
        if not again and not fixed:
            break
        for name in again:
            hat = hats[centre] if name == "random" else hats[int(name[1:].split("_")[0]) - 1]
            redrawn[name] = redrawn.get(name, 0) + 1
            widen = min(WIDEN ** redrawn[name], MAX_WIDEN)
            draw = _random if name == "random" else _perturbed
            weights[name] = draw(hat, rng, widen)
        more = {n: weights[n] for n in again}
        more_fixed = {n: weights[n] for n in fixed}
        if more:
            plans.update(plan_validation(db, q, more, rng, restarts=restarts,
                                         offroad=OFFROAD_PENALTY))  # fmt: skip
        if more_fixed:
            plans.update(plan_validation(db, q, more_fixed, rng,
                                         restarts=REPLAN_RESTARTS * restarts,
                                         offroad=OFFROAD_PENALTY))  # fmt: skip
            replanned.extend(fixed)
        review = _Review.of(plans)
    return review, redrawn, replanned
