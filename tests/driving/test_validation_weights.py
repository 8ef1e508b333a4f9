"""Validation weights for any number of modes (issue 16, item 3)."""

from __future__ import annotations

import numpy as np
import pytest

from app.driving.features import FEATURE_NAMES
from app.driving.rating import HELD_FEATURES, mode_validation_weights, validation_weights


def _hats(k: int, seed: int = 0) -> list[np.ndarray]:
    return list(np.random.default_rng(seed).normal(size=(k, len(FEATURE_NAMES))))


@pytest.mark.parametrize("seed", range(5))
def test_two_modes_equal_the_papers_five_vectors_draw_for_draw(seed: int) -> None:
    hats = _hats(2, seed)
    old = validation_weights(hats[0], hats[1], np.random.default_rng(seed))
    new = mode_validation_weights(hats, np.random.default_rng(seed))
    assert list(old) == list(new) == ["w1", "w2", "w1_perturbed", "w2_perturbed", "random"]
    for name in old:
        np.testing.assert_array_equal(old[name], new[name])


@pytest.mark.parametrize("k", [1, 3, 4, 6])
def test_k_modes_give_k_plus_k_plus_one_vectors_with_the_held_components(k: int) -> None:
    hats = _hats(k, k)
    out = mode_validation_weights(hats, np.random.default_rng(1))
    assert len(out) == 2 * k + 1
    held = [FEATURE_NAMES.index(n) for n in HELD_FEATURES]
    for j in range(k):
        np.testing.assert_array_equal(out[f"w{j + 1}"], hats[j])
        np.testing.assert_array_equal(out[f"w{j + 1}_perturbed"][held], hats[j][held])
        assert not np.array_equal(out[f"w{j + 1}_perturbed"], hats[j])
    # the random vector is centred on one of the modes: its draws spread around every centre
    centres = []
    for s in range(200):
        r = mode_validation_weights(hats, np.random.default_rng(s))["random"]
        z = [np.abs((r - h) / (2 * np.abs(h))).max() for h in hats]
        centres.append(int(np.argmin(z)))
    assert len(set(centres)) == k


def test_a_subset_of_modes_keeps_items_short_and_bad_subsets_are_refused() -> None:
    hats = _hats(5)
    out = mode_validation_weights(hats, np.random.default_rng(0), modes=[0, 3])
    assert list(out) == ["w1", "w4", "w1_perturbed", "w4_perturbed", "random"]
    for bad in ([], [5], [1, 1], [-1]):
        with pytest.raises(ValueError, match="modes must be"):
            mode_validation_weights(hats, np.random.default_rng(0), modes=bad)
