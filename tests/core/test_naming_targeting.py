"""Naming-targeted information gain (``AlphaTargeting("naming")``): I(answer; θ) + λ ×
I(answer; naming) against a brute-force sum, when it switches on, and the screened path."""

import math

import numpy as np
import pytest

from app.core.acquisition import AlphaTargeting, QuerySelector, Screening
from app.core.model import ModelSpec, answer_probabilities, pack
from app.core.naming import aligned_concentration, naming_groups, relabel
from app.core.priors import BoundedUniformPrior
from app.core.samplers import systematic_resample

SPEC = ModelSpec.create(2, 3, 2)
W = np.array([[3.0, 0.0, 0.5], [0.0, 3.0, -0.5]])
TRUTH = pack(W[None], np.array([[[0.6, 0.8, 0.0]]]))[0]


def mirror(theta):
    """The other naming under the label order: α₁[0]'s sign flipped, the modes renamed back."""
    flipped = theta.copy()
    flipped[6] *= -1.0
    return relabel(flipped, SPEC, (1, 0))


def around(theta, n, seed, sd=0.05):
    return theta + sd * np.random.default_rng(seed).standard_normal((n, theta.size))


@pytest.fixture(scope="module")
def feats():
    return np.random.default_rng(0).uniform(-1, 1, size=(200, 7, 3))


def both_namings(sd=0.05):
    samples = np.vstack([around(TRUTH, 150, 1, sd), around(mirror(TRUTH), 100, 2, sd)])
    return samples, np.random.default_rng(3).uniform(0.5, 1.5, 250)


def brute_force(samples, weights, feats, lam):
    """I(a; θ) + λ I(a; g), answer by answer with math.log, from the exact probabilities."""
    P = answer_probabilities(feats, samples, SPEC)
    wts = weights / weights.sum()
    groups = naming_groups(samples, wts, SPEC)
    out = []
    for n in range(feats.shape[0]):
        mean = wts @ P[n]
        info_theta = sum(
            wts[m] * P[n, m, a] * math.log(P[n, m, a] / mean[a])
            for m in range(len(wts))
            for a in range(P.shape[2])
        )
        info_g = 0.0
        for g in np.unique(groups):
            pi = wts[groups == g].sum()
            p_g = wts[groups == g] @ P[n, groups == g] / pi
            info_g += sum(pi * p_g[a] * math.log(p_g[a] / mean[a]) for a in range(P.shape[2]))
        out.append(info_theta + lam * info_g)
    return np.array(out)


def test_naming_scores_match_a_brute_force_sum(feats):
    samples, weights = both_namings()
    sel = QuerySelector(feats, SPEC, "information", targeting=AlphaTargeting("naming"))
    expected = brute_force(samples, weights, feats, 10.0)
    exact = sel.naming_scores(samples, weights, exact=True)
    np.testing.assert_allclose(exact, expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sel.naming_scores(samples, weights), expected, atol=2e-3)
    rows = np.array([5, 17, 3])
    np.testing.assert_allclose(
        sel.naming_scores(samples, weights, exact=True, rows=rows), exact[rows]
    )


def test_with_two_namings_open_it_chooses_the_query_that_best_names_the_modes(feats):
    # Two namings of modes learned roughly (sd 0.6): plain information gain asks about θ
    # within the namings, the naming target about which naming holds.
    samples, weights = both_namings(sd=0.6)
    assert aligned_concentration(samples, weights, SPEC) > 0.9
    plain = QuerySelector(feats, SPEC, "information")
    named = QuerySelector(feats, SPEC, "information", targeting=AlphaTargeting("naming"))
    a = plain.select(samples, weights, rng=np.random.default_rng(0), exact=True)
    b = named.select(samples, weights, rng=np.random.default_rng(0), exact=True)
    assert named.last_target == "naming" and plain.last_target == "all"
    assert b.index == int(np.argmax(brute_force(samples, weights, feats, 10.0)))
    info_theta = plain.scores(samples, weights, exact=True)
    info_naming = brute_force(samples, weights, feats, 1.0) - info_theta
    assert b.index != a.index and info_theta[a.index] > info_theta[b.index]
    assert info_naming[b.index] > 1.3 * info_naming[a.index]
    assert info_naming[b.index] == pytest.approx(np.max(info_naming), rel=0.2)


def test_it_is_plain_information_gain_with_one_naming_or_before_the_modes_are_learned(feats):
    one = around(TRUTH, 250, seed=4)
    prior = BoundedUniformPrior(SPEC, bound=5.0).sample(np.random.default_rng(5), 250)
    assert np.unique(naming_groups(one, np.ones(250), SPEC)).size == 1
    assert aligned_concentration(prior, np.ones(250), SPEC) < 0.8
    plain = QuerySelector(feats, SPEC, "information")
    named = QuerySelector(feats, SPEC, "information", targeting=AlphaTargeting("naming"))
    for samples in (one, prior):
        a = plain.select(samples, None, rng=np.random.default_rng(1))
        b = named.select(samples, None, rng=np.random.default_rng(1))
        assert named.last_target == "all" and b.index == a.index
        np.testing.assert_array_equal(b.scores, a.scores)


def test_the_screened_path_targets_the_naming_too(feats):
    samples, weights = both_namings()
    named = QuerySelector(
        feats, SPEC, "information", screen=Screening(64, 20), targeting=AlphaTargeting("naming")
    )
    choice = named.select(samples, weights, rng=np.random.default_rng(2), exact=True)
    assert named.last_target == "naming" and choice.screened == 20
    rescored = np.flatnonzero(~np.isnan(choice.scores))
    assert rescored.size == 20 and choice.index in rescored
    exact = named.naming_scores(samples, weights, exact=True, rows=rescored)
    np.testing.assert_allclose(choice.scores[rescored], exact)


def test_the_screening_stage_ranks_by_the_naming_target_with_the_posteriors_namings(feats):
    # One candidate: the choice is the screening stage's best. It must be the best of the
    # naming scores of the draws, each draw keeping its naming in the whole posterior — not
    # the best of plain information gain on the draws (which differs on this posterior).
    samples, weights = both_namings(sd=0.6)
    named = QuerySelector(
        feats, SPEC, "information", screen=Screening(64, 1), targeting=AlphaTargeting("naming")
    )
    choice = named.select(samples, weights, rng=np.random.default_rng(7), exact=True)
    wts = weights / weights.sum()
    picked = systematic_resample(wts, np.random.default_rng(7), 64)
    groups = naming_groups(samples, wts, SPEC)[picked]
    draws = samples[picked]
    coarse = named.naming_scores(draws, None, exact=True, groups=groups)
    plain = named.scores(draws, None, exact=True)
    assert named.last_target == "naming" and choice.index == int(np.argmax(coarse))
    assert int(np.argmax(plain)) != choice.index


def test_a_naming_without_weight_does_not_switch_the_target_on(feats):
    samples, weights = both_namings()
    weights[150:] = 0.0  # the mirror naming's samples carry no weight
    named = QuerySelector(feats, SPEC, "information", targeting=AlphaTargeting("naming"))
    plain = QuerySelector(feats, SPEC, "information")
    b = named.select(samples, weights, rng=np.random.default_rng(3))
    a = plain.select(samples, weights, rng=np.random.default_rng(3))
    assert named.last_target == "all" and b.index == a.index


@pytest.mark.parametrize(
    "bad",
    [
        {"naming_weight": 0.0},
        {"naming_weight": math.inf},
        {"naming_weight": math.nan},
        {"concentration": 0.0},
        {"concentration": 1.5},
    ],
)
def test_bad_naming_settings_are_refused(bad):
    with pytest.raises(ValueError, match="naming targeting"):
        AlphaTargeting("naming", **bad)
