"""The one selection rule (``acquisition.choose_query``), shared by every selection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.acquisition import choose_query


def _old_rule(scores: np.ndarray, method: str, rng: np.random.Generator) -> int:
    """QuerySelector's rule before it moved here: the best, ties broken with rng."""
    key = scores if method == "volume" else -scores
    best = np.flatnonzero(key == np.nanmin(key))
    return int(best[0] if best.size == 1 else rng.choice(best))


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(st.sampled_from([0.1, 0.2, 0.3, np.nan]), min_size=1, max_size=12),
    method=st.sampled_from(["information", "volume"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_pool_one_is_the_old_rule_draw_for_draw(values, method, seed) -> None:  # noqa: ANN001
    scores = np.array(values)
    if np.isnan(scores).all():
        with pytest.raises(ValueError, match="no query may be chosen"):
            choose_query(scores, method, np.random.default_rng(seed))
        return
    idx, rank = choose_query(scores, method, np.random.default_rng(seed))
    assert idx == _old_rule(scores, method, np.random.default_rng(seed)) and rank == 0


def test_a_pool_draws_among_the_best_eligible_and_reports_the_rank() -> None:
    scores = np.array([0.5, np.nan, 0.9, 0.1, 0.7, 0.3])
    rng = np.random.default_rng(3)
    picks = [choose_query(scores, "information", rng, pool=3) for _ in range(300)]
    assert {p for p in picks} == {(2, 0), (4, 1), (0, 2)}  # NaN (index 1) is never chosen
    vol = {choose_query(scores, "volume", rng, pool=2) for _ in range(200)}
    assert vol == {(3, 0), (5, 1)}  # volume removal: smaller is better
    everything = {choose_query(scores, "information", rng, pool=99)[0] for _ in range(400)}
    assert everything == {0, 2, 3, 4, 5}
