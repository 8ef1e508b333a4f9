"""α-targeted information gain: I(answer; α-cluster) against a brute-force computation from
the exact answer probabilities, its limits, the automatic switch, and the screened path."""

import numpy as np
import pytest

from app.core.acquisition import AlphaTargeting, QuerySelector, Screening, alpha_clusters
from app.core.kernel import _entropy
from app.core.model import ModelSpec, answer_probabilities, pack, transition_prior
from app.core.priors import BoundedUniformPrior

SPEC = ModelSpec.create(2, 3, 2)


def database(n=60, seed=0, spec=SPEC):
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, spec.n_nodes, spec.features))


def posterior(spec=SPEC, m=300, seed=1):
    rng = np.random.default_rng(seed)
    theta = BoundedUniformPrior(spec).sample(rng, m)
    return theta, rng.dirichlet(np.ones(m))


@pytest.mark.parametrize(
    "spec", [SPEC, ModelSpec.create(3, 2, 2, transition_prior("band", 3), mode_bias=True)]
)
def test_alpha_scores_match_a_brute_force_mutual_information(spec):
    feats = database(spec=spec)
    theta, weights = posterior(spec)
    sel = QuerySelector(feats, spec, "information", targeting=AlphaTargeting("alpha", groups=5))
    labels = alpha_clusters(theta, weights, spec, 5, np.random.default_rng(9))
    P = answer_probabilities(feats, theta, spec)  # (N, M, 2^s), float64
    mean = np.einsum("nma,m->na", P, weights)
    # clusters' answer laws use the within-cluster normalised weights
    within = 0.0
    for g in np.unique(labels):
        wg = weights[labels == g]
        within += wg.sum() * _entropy(np.einsum("nma,m->na", P[:, labels == g], wg / wg.sum()))
    brute = _entropy(mean) - within
    exact = sel.alpha_scores(theta, weights, np.random.default_rng(9), exact=True)
    np.testing.assert_allclose(exact, brute, atol=1e-9)
    fused = sel.alpha_scores(theta, weights, np.random.default_rng(9))
    np.testing.assert_allclose(fused, brute, atol=2e-4)
    full = sel.scores(theta, weights, exact=True)
    assert np.all(exact >= -1e-12) and np.all(exact <= full + 1e-12)


def test_alpha_scores_are_zero_when_alpha_is_known_and_full_when_only_alpha_varies():
    feats = database()
    rng = np.random.default_rng(4)
    w = rng.uniform(-0.5, 0.5, size=(200, 2, 3))
    alpha = np.tile([[[0.6, 0.2, -0.3]]], (200, 1, 1))
    sel = QuerySelector(feats, SPEC, "information", targeting=AlphaTargeting("alpha", groups=4))
    known = sel.alpha_scores(pack(w, alpha), None, rng, exact=True)
    np.testing.assert_allclose(known, 0.0, atol=1e-12)
    # w fixed, α one of four values: the clusters are the four values, I(a; g) = I(a; θ)
    four = np.array([[0.8, 0.1, 0.0], [0.5, -0.6, 0.2], [0.2, 0.4, 0.7], [0.1, -0.2, -0.9]])
    alpha = four[np.arange(200) % 4][:, None, :]
    theta = pack(np.tile(w[:1], (200, 1, 1)), alpha)
    only = sel.alpha_scores(theta, None, rng, exact=True)
    np.testing.assert_allclose(only, sel.scores(theta, exact=True), atol=1e-12)
    assert only.max() > 1e-3  # not vacuous: the answers do depend on α


def test_auto_switches_to_alpha_once_w_is_known_and_default_is_unchanged():
    feats = database()
    rng = np.random.default_rng(5)
    broad_alpha = BoundedUniformPrior(SPEC).sample(rng, 300)
    tight_w = broad_alpha.copy()
    tight_w[:, :6] = [0.5, 0.1, 0.2, -0.3, 0.4, 0.1] + 0.01 * rng.standard_normal((300, 6))
    auto = QuerySelector(feats, SPEC, "information", targeting=AlphaTargeting("auto"))
    plain = QuerySelector(feats, SPEC, "information")
    assert plain.targeting.target == "all"
    chosen = auto.select(tight_w, rng=np.random.default_rng(0))
    assert auto.last_target == "alpha"
    expected = auto.alpha_scores(tight_w, None, np.random.default_rng(0))
    assert chosen.index == int(np.nanargmax(expected))
    auto.select(broad_alpha, rng=np.random.default_rng(0))
    assert auto.last_target == "all"
    # the default selector scores information about θ, exactly as before
    base = plain.select(tight_w, rng=np.random.default_rng(0))
    assert plain.last_target == "all"
    np.testing.assert_array_equal(base.scores, plain.scores(tight_w))
    # volume removal and random ignore the targeting
    vol = QuerySelector(feats, SPEC, "volume", targeting=AlphaTargeting("alpha"))
    vol.select(tight_w, rng=np.random.default_rng(0))
    assert vol.last_target == "all"


def test_screened_alpha_selection_rescores_the_best_screened_queries():
    feats = database(n=200)
    theta, weights = posterior(m=400)
    sel = QuerySelector(
        feats, SPEC, "information", screen=Screening(64, 20), targeting=AlphaTargeting("alpha")
    )
    choice = sel.select(theta, weights, exclude=[0, 1, 2], rng=np.random.default_rng(3))
    assert choice.screened == 20 and choice.index not in (0, 1, 2)
    assert np.count_nonzero(~np.isnan(choice.scores)) == 20
    assert choice.score == np.nanmax(choice.scores) and choice.score >= 0


def test_alpha_clusters_are_weighted_and_bounded():
    theta, weights = posterior(m=50)
    labels = alpha_clusters(theta, weights, SPEC, 8, np.random.default_rng(0))
    assert labels.shape == (50,) and 2 <= np.unique(labels).size <= 8
    one = np.zeros(50)
    one[7] = 1.0  # one sample carries all the weight: one cluster
    assert np.unique(alpha_clusters(theta, one, SPEC, 8, np.random.default_rng(0))).size == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target": "w"}, "target must be one of"),
        ({"groups": 1}, "groups >= 2"),
        ({"ratio": 0}, "ratio > 0"),
    ],
)
def test_alpha_targeting_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AlphaTargeting(**kwargs)
