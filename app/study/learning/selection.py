"""Query selection shared by a process's participants: a locked selector that keeps the
shared prior's scores, and the first query drawn from the pool of the best."""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from app.core.acquisition import QuerySelector, Selection, choose_query

SCORE_CACHE = 8  # scores kept per selector: the shared prior's (one per M and prior)


@dataclass
class LockedSelector:
    """A QuerySelector with a lock: its kernel's buffers and workers are not thread-safe.

    The scores of a posterior seen before (same samples and weights, byte for byte: in
    practice the shared prior sample of ``posterior.new_sampler``) are reused, so the first
    selection of every participant after the first costs no numerical work and never waits
    for the lock. Those are full scores (never screened); exclusions and ties are applied per
    call as ``QuerySelector.select`` does.
    """

    selector: QuerySelector
    lock: threading.Lock = field(default_factory=threading.Lock)
    scores: OrderedDict = field(default_factory=OrderedDict)
    guard: threading.Lock = field(default_factory=threading.Lock)

    def select(  # noqa: ANN201
        self,
        theta,  # noqa: ANN001
        weights,  # noqa: ANN001
        *,
        exclude: list[int],
        rng,  # noqa: ANN001
        shared: bool = False,
        screen=None,  # noqa: ANN001
        pool: int = 1,
    ):
        """Select the best query not excluded (see QuerySelector.select, with ``screen``);
        ``shared``: the posterior is one many participants have (the prior), so its scores
        are computed in full once and kept (no screening), and the query is drawn with
        ``rng`` among the ``pool`` best (``pick_from_pool``), so participants who share the
        prior do not all start with the same query."""
        if self.selector.method == "random" or not shared:
            with self.lock:
                return self.selector.select(theta, weights, exclude=exclude, rng=rng, screen=screen)
        key = _digest(theta, weights)
        with self.guard:
            cached = self.scores.get(key)
        if cached is None:
            with self.lock:
                with self.guard:
                    cached = self.scores.get(key)
                if cached is None:
                    cached = self.selector.scores(theta, weights)
        with self.guard:
            self.scores[key] = cached
            self.scores.move_to_end(key)
            while len(self.scores) > SCORE_CACHE:
                self.scores.popitem(last=False)
        return pick_from_pool(cached, self.selector.method, exclude, rng, pool)


def _digest(theta: np.ndarray, weights: np.ndarray | None) -> bytes:
    h = hashlib.sha256(np.ascontiguousarray(theta, dtype=float).tobytes())
    h.update(b"-" if weights is None else np.ascontiguousarray(weights, dtype=float).tobytes())
    return h.digest()


@dataclass
class PoolSelection(Selection):
    """A selection drawn from the ``pool`` best queries; ``rank`` is the chosen query's place
    among the allowed ones by score (0 = the best)."""

    rank: int = 0
    pool: int = 1


def pick_from_pool(
    all_scores: np.ndarray,
    method: str,
    exclude: list[int],
    rng: np.random.Generator,
    pool: int = 1,
) -> PoolSelection:
    """A query drawn uniformly with ``rng`` among the ``pool`` best allowed by precomputed
    scores (pool 1: the best, ties broken with ``rng``, as QuerySelector.select does).

    Every participant of a study starts from the same prior, so its scores are the same for
    all of them; with pool 1 everyone got the same first query (and one clip a person could
    not judge opened every session). The draw comes from the participant's own selection RNG,
    so the session still replays from its seed, and the rank is stored with the selection.
    """
    excluded = np.zeros(all_scores.shape[0], dtype=bool)
    excluded[list(exclude)] = True
    if excluded.all():
        raise ValueError("every query in the database has been asked")
    scores = all_scores.copy()
    scores[excluded] = np.nan
    idx, rank = choose_query(scores, method, rng, pool)  # the core's one selection rule
    return PoolSelection(idx, float(scores[idx]), scores, rank=rank, pool=max(1, pool))
