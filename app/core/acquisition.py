"""Active query selection over a database of hierarchical queries (Section V).

* volume removal (eq. 11): argmin_q Σ_a (Σ_m P(a | θ_m, q))²  — equivalently argmax of the
  expected removed volume E_a E_θ[1 − P(a | θ, q)];
* information gain: argmax_q I(a; θ) = H(E_θ P(a)) − E_θ H(P(a | θ));
* random: uniform over the queries not yet asked.

A :class:`Screening` makes a selection two-stage (screen every query on a few posterior draws,
rescore the best candidates on the whole posterior) at about a sixth of the cost.

Scores are computed in chunks of queries so memory stays bounded for any database size, by
the fused float32 kernel of :mod:`app.core.kernel` (any k, s and G), optionally on several
worker processes (:mod:`app.core.parallel`); the float64 forward recursion of
:mod:`app.core.model` is the exact path and its test oracle.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from app.core.kernel import FusedKernel, exact_scores, scores_from_probabilities
from app.core.model import Array, ModelSpec
from app.core.naming import mode_concentration, naming_alignment, naming_groups
from app.core.parallel import ParallelKernel
from app.core.samplers import systematic_resample

METHODS = ("volume", "information", "random")
TARGETS = ("all", "alpha", "auto", "naming")  # what information gain is about (QuerySelector)
__all__ = [
    "METHODS",
    "TARGETS",
    "AlphaTargeting",
    "FusedKernel",
    "QuerySelector",
    "Screening",
    "Selection",
    "exact_scores",
    "scores_from_probabilities",
]


@dataclass
class Selection:
    """The chosen query, its score, and the scores of every query (NaN where excluded, or
    where a screened selection did not rescore the query; ``screened`` counts those rescored)."""

    index: int
    score: float
    scores: Array
    screened: int | None = None


@dataclass(frozen=True)
class Screening:
    """Two-stage selection: screen, then rescore the best few on the whole posterior.

    Every allowed query is scored on ``particles`` draws from the posterior (systematic
    resampling, so the draws are equally weighted), and the ``candidates`` best of them are
    scored again on all the samples with their weights; the best rescored query is chosen, so
    its score is the full-posterior one. With ``particles`` ≈ M/8 and ``candidates`` ≈ N/40 the
    cost is about a sixth of scoring everything (measured agreement: docs/core.md).
    """

    particles: int = 128
    candidates: int = 256

    def __post_init__(self) -> None:
        if self.particles < 1 or self.candidates < 1:
            raise ValueError("screening needs particles >= 1 and candidates >= 1")


@dataclass(frozen=True)
class AlphaTargeting:
    """What information gain (``information``) is about: every parameter, the mode dynamics
    (α and the biases) only, or every parameter with the naming of the modes weighted up.

    ``target`` "all" (the default everywhere): I(answer; θ). "alpha": I(answer; g(α)), where
    g puts the posterior samples into ``groups`` clusters by their α (and biases) with
    weighted k-means, so w is marginalised within each cluster; by the chain rule
    I(a; g) = I(a; θ) − Σ_g π_g I_g(a; θ), with I_g the information gain on cluster g's
    samples alone, so the fused kernel computes it in 1 + ``groups`` passes of total size 2M.
    "auto": "alpha" once w is known relative to α — the mean posterior variance of w's
    coordinates is below ``ratio`` × that of α's — and "all" before.
    "naming" (k ≥ 2): I(answer; θ) + ``naming_weight`` × I(answer; g), with g the naming of
    the modes each sample holds (:func:`app.core.naming.naming_groups`), once the modes
    are learned up to their naming — with the samples renamed to one naming
    (:func:`~app.core.naming.align_naming`) every mode's ‖E[w_j]‖ / E‖w_j‖ is at least
    ``concentration`` — and the posterior holds more than one naming; "all" otherwise. By the
    chain rule I(a; g) = I(a; θ) − Σ_g π_g I_g(a; θ) (1 + the number of namings held passes).
    """

    target: str = "all"
    groups: int = 8
    ratio: float = 0.5
    naming_weight: float = 10.0
    concentration: float = 0.8

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if self.groups < 2 or not self.ratio > 0:
            raise ValueError("alpha targeting needs groups >= 2 and ratio > 0")
        if not (0 < self.naming_weight < math.inf) or not 0 < self.concentration <= 1:
            raise ValueError("naming targeting needs naming_weight > 0 and 0 < concentration <= 1")


class QuerySelector:
    """Chooses the next query from a fixed database with a given acquisition method.

    features: (N, 2**(s+1) − 1, d). Scores come from the fused float32 kernel (on ``workers``
    processes when > 1); ``exact=True`` in :meth:`scores` / :meth:`select` uses the float64
    forward recursion instead. ``targeting`` (information gain only; default: about every
    parameter, the paper's) can aim the selection at α or at the naming of the modes, see
    :class:`AlphaTargeting`.
    """

    def __init__(
        self,
        features: Array,
        spec: ModelSpec,
        method: str = "information",
        threads: int = 1,
        workers: int = 1,
        screen: Screening | None = None,
        worker_setup: Callable[[], None] | None = None,
        targeting: AlphaTargeting | None = None,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"acquisition must be one of {METHODS}, got {method!r}")
        expected = (spec.n_nodes, spec.features)
        if features.ndim != 3 or features.shape[1:] != expected:
            raise ValueError(f"features must be (N, {expected[0]}, {expected[1]})")
        self.features, self.spec, self.method = np.asarray(features, dtype=float), spec, method
        self.threads, self.screen = threads, screen
        self.targeting = targeting if targeting is not None else AlphaTargeting()
        self.last_target = "all"  # what the last select() scored information about
        fast = method != "random"  # the fused kernel covers every k, s and G
        self.kernel: FusedKernel | ParallelKernel | None = None
        if fast and workers > 1:
            self.kernel = ParallelKernel(self.features, spec, workers, setup=worker_setup)
        elif fast:
            self.kernel = FusedKernel(self.features, spec)

    def close(self) -> None:
        """Release worker processes, if any."""
        if isinstance(self.kernel, ParallelKernel):
            self.kernel.close()

    def scores(
        self,
        theta: Array,
        weights: Array | None = None,
        exact: bool = False,
        rows: Array | None = None,
    ) -> Array:
        """Scores of every query, or of ``rows`` in their order (see
        :func:`scores_from_probabilities`)."""
        weights = _normalised(weights, theta.shape[0])
        if self.kernel is not None and not exact:
            return self.kernel.scores(theta, weights, self.method, threads=self.threads, rows=rows)
        features = self.features if rows is None else self.features[np.asarray(rows, dtype=np.intp)]
        return exact_scores(features, theta, weights, self.spec, self.method)

    def select(
        self,
        theta: Array,
        weights: Array | None = None,
        *,
        exclude: Iterable[int] = (),
        rng: np.random.Generator,
        exact: bool = False,
        screen: Screening | None | str = "default",
    ) -> Selection:
        """Pick the best query not in ``exclude`` (ties and ``random`` broken with ``rng``).

        With a screening (``screen``, by default ``self.screen``; None for none) and fewer
        screening particles than samples, fewer candidates than allowed queries, the selection
        is two-stage, see :class:`Screening`; the screening draws come from ``rng``.
        """
        N = self.features.shape[0]
        excluded = np.zeros(N, dtype=bool)
        excluded[list(exclude)] = True
        if excluded.all():
            raise ValueError("every query in the database has been asked")
        if self.method == "random":
            idx = int(rng.choice(np.flatnonzero(~excluded)))
            return Selection(idx, float("nan"), np.full(N, np.nan))
        M = theta.shape[0]
        target, groups = self._target(theta, _normalised(weights, M))
        self.last_target = target
        screen = self.screen if isinstance(screen, str) else screen
        if screen is not None and screen.particles < M and screen.candidates < (~excluded).sum():
            return self._screened(theta, weights, excluded, rng, exact, screen, target, groups)
        scores = self._targeted_scores(theta, weights, target, rng, exact, groups=groups)
        scores[excluded] = np.nan
        return self._best(scores, rng)

    def _target(self, theta: Array, weights: Array) -> tuple[str, Array | None]:
        """What this selection's information gain is about: "all", "alpha" or "naming" (with
        each sample's naming, :func:`~app.core.naming.naming_groups`)."""
        t = self.targeting
        if self.method != "information" or self.spec.modes < 2 or t.target == "all":
            return "all", None
        if t.target == "alpha":
            return "alpha", None
        if t.target == "naming":
            groups = self._open_naming(theta, weights)
            return ("all", None) if groups is None else ("naming", groups)
        kd = self.spec.modes * self.spec.features
        mean = weights @ theta
        var = weights @ (theta - mean) ** 2
        alpha = float(var[:kd].mean()) < t.ratio * float(var[kd:].mean())
        return ("alpha" if alpha else "all"), None

    def _open_naming(self, theta: Array, weights: Array) -> Array | None:
        """Each sample's naming when the modes are learned up to their naming and the
        posterior holds several namings with weight; None otherwise."""
        aligned, groups = naming_alignment(theta, weights, self.spec)
        if np.unique(groups[weights > 0]).size < 2:
            return None
        if mode_concentration(aligned, weights, self.spec) < self.targeting.concentration:
            return None
        return groups

    def _targeted_scores(
        self,
        theta: Array,
        weights: Array | None,
        target: str,
        rng: np.random.Generator,
        exact: bool,
        rows: Array | None = None,
        groups: Array | None = None,
    ) -> Array:
        if target == "alpha":
            return self.alpha_scores(theta, weights, rng, exact=exact, rows=rows)
        if target == "naming":
            return self.naming_scores(theta, weights, exact=exact, rows=rows, groups=groups)
        return self.scores(theta, weights, exact=exact, rows=rows)

    def naming_scores(
        self,
        theta: Array,
        weights: Array | None,
        *,
        exact: bool = False,
        rows: Array | None = None,
        groups: Array | None = None,
    ) -> Array:
        """I(answer; θ) + naming_weight × I(answer; naming) of every query (or of ``rows``),
        see :class:`AlphaTargeting`; ``groups`` (M,): each sample's naming
        (:func:`~app.core.naming.naming_groups` of these samples by default)."""
        weights = _normalised(weights, theta.shape[0])
        if groups is None:
            groups = naming_groups(theta, weights, self.spec)
        total = self.scores(theta, weights, exact=exact, rows=rows)
        within = np.zeros_like(total)
        for g in np.unique(groups):
            members = groups == g
            share = float(weights[members].sum())
            if members.sum() < 2 or share <= 0:
                continue  # one sample: no information within the group
            within += share * self.scores(theta[members], weights[members], exact=exact, rows=rows)
        return total + self.targeting.naming_weight * (total - within)

    def alpha_scores(
        self,
        theta: Array,
        weights: Array | None,
        rng: np.random.Generator,
        *,
        exact: bool = False,
        rows: Array | None = None,
    ) -> Array:
        """I(answer; α-cluster) of every query (or of ``rows``), see :class:`AlphaTargeting`."""
        weights = _normalised(weights, theta.shape[0])
        labels = alpha_clusters(theta, weights, self.spec, self.targeting.groups, rng)
        total = self.scores(theta, weights, exact=exact, rows=rows)
        for g in np.unique(labels):
            members = labels == g
            share = float(weights[members].sum())
            if members.sum() < 2 or share <= 0:
                continue  # one sample: no information within the cluster
            total -= share * self.scores(theta[members], weights[members], exact=exact, rows=rows)
        return total

    def _best(self, scores: Array, rng: np.random.Generator, screened: int | None = None):
        idx, _ = choose_query(scores, self.method, rng)
        return Selection(idx, float(scores[idx]), scores, screened)

    def _screened(
        self,
        theta: Array,
        weights: Array | None,
        excluded: Array,
        rng: np.random.Generator,
        exact: bool,
        screen: Screening,
        target: str = "all",
        groups: Array | None = None,
    ) -> Selection:
        # The rescoring gets the weights as given (normalised once, in scores()): its scores
        # are then those of a full selection bit for bit (the kernel sums in float64).
        picked = systematic_resample(_normalised(weights, theta.shape[0]), rng, screen.particles)
        draws = theta[picked]
        # Each draw keeps the naming it has in the whole posterior (a naming holding less than
        # about 1/particles of the mass may get no draw: then the screening ranks by I(a; θ)
        # alone, and the rescoring on all the samples still weighs the naming up).
        drawn = None if groups is None else groups[picked]
        coarse = self._targeted_scores(draws, None, target, rng, exact, groups=drawn)
        key = coarse if self.method == "volume" else -coarse
        key[excluded] = np.inf
        top = np.argpartition(key, screen.candidates - 1)[: screen.candidates]
        top.sort()
        scores = np.full(self.features.shape[0], np.nan)
        scores[top] = self._targeted_scores(theta, weights, target, rng, exact, top, groups)
        return self._best(scores, rng, screened=int(top.size))


def choose_query(
    scores: Array, method: str, rng: np.random.Generator, pool: int = 1
) -> tuple[int, int]:
    """The one selection rule: the index and rank of the query chosen from scores (N,).

    NaN marks a query that may not be chosen (asked already, or not rescored by a screened
    selection). Larger is better, except for ``volume`` (eq. 11, smaller is better). With
    ``pool`` 1 the best query, ties broken uniformly with ``rng`` (rank 0); with ``pool`` > 1
    a query drawn uniformly with ``rng`` among the ``pool`` best (ties ordered by index), and
    its rank among the eligible ones (0 = best): the study server draws each participant's
    first query so from the shared prior's scores.
    """
    key = np.asarray(scores, dtype=float) if method == "volume" else -np.asarray(scores, float)
    eligible = int(np.count_nonzero(~np.isnan(key)))
    if eligible == 0:
        raise ValueError("no query may be chosen")
    if pool <= 1:
        best = np.flatnonzero(key == np.nanmin(key))
        return int(best[0] if best.size == 1 else rng.choice(best)), 0
    ordered = np.lexsort((np.arange(key.size), np.where(np.isnan(key), np.inf, key)))
    rank = int(rng.integers(min(pool, eligible)))
    return int(ordered[rank]), rank


def alpha_clusters(
    theta: Array, weights: Array, spec: ModelSpec, groups: int, rng: np.random.Generator
) -> Array:
    """Cluster labels (M,) of the samples by their α (and mode biases): weighted k-means
    (k-means++ start from ``rng``, 20 Lloyd steps) with at most ``groups`` clusters."""
    x = np.asarray(theta, dtype=float)[:, spec.modes * spec.features :]
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    groups = int(min(groups, np.count_nonzero(w > 0)))
    centres = [x[rng.choice(x.shape[0], p=w)]]
    for _ in range(1, groups):
        d2 = np.min([np.sum((x - c) ** 2, axis=1) for c in centres], axis=0) * w
        if d2.sum() <= 0:
            break
        centres.append(x[rng.choice(x.shape[0], p=d2 / d2.sum())])
    c = np.array(centres)
    labels = np.zeros(x.shape[0], dtype=np.intp)
    for _ in range(20):
        labels = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(axis=2), axis=1)
        for g in range(c.shape[0]):
            mass = w[labels == g].sum()
            if mass > 0:
                c[g] = w[labels == g] @ x[labels == g] / mass
    return labels


def _normalised(weights: Array | None, M: int) -> Array:
    if weights is None:
        return np.full(M, 1.0 / M)
    weights = np.asarray(weights, dtype=float)
    return weights / weights.sum()
