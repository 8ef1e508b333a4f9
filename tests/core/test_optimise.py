"""Queries optimised beyond the database (app.core.optimise): the answer probabilities and
information gain against the model's exact path, the analytic gradient against central finite
differences, and the optimiser's guarantees (never below its start, inside the box,
deterministic for a seed)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.kernel import exact_scores
from app.core.model import (
    ModelSpec,
    answer_probabilities,
    mode_biases,
    mode_utilities,
    transition_prior,
    unpack,
)
from app.core.optimise import (
    QueryOptimisation,
    answer_probabilities_one,
    information_and_gradient,
    information_gain,
    optimise_query,
    optimise_selection,
)

SPECS = [
    ModelSpec.create(2, 4, 2),  # the paper's: rows-equal G
    ModelSpec.create(3, 3, 2, transition_prior("band", 3), mode_bias=True),
    ModelSpec.create(2, 3, 3, transition_prior("identity", 2)),  # zeros in G
    ModelSpec.create(1, 4, 2),
]


def posterior(spec, m, seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(m, spec.n_params)), rng.uniform(0.2, 1.5, m)


def query(spec, seed):
    return np.random.default_rng(seed).uniform(-1, 1, (spec.n_nodes, spec.features))


@pytest.mark.parametrize("spec", SPECS, ids=["k2s2", "k3band-bias", "k2s3-identity", "k1"])
def test_probabilities_and_information_match_the_exact_forward_recursion(spec):
    theta, weights = posterior(spec, 40, 1)
    x = query(spec, 2)
    w, alpha = unpack(theta, spec.modes, spec.features)
    P, _ = answer_probabilities_one(x, w, mode_utilities(alpha), mode_biases(theta, spec), spec)
    np.testing.assert_allclose(P, answer_probabilities(x[None], theta, spec)[0], atol=1e-12)
    expected = exact_scores(x[None], theta, weights / weights.sum(), spec, "information")[0]
    info, _ = information_and_gradient(x, theta, weights, spec)
    assert info == pytest.approx(expected, abs=1e-12)
    assert information_gain(x, theta, weights, spec) == pytest.approx(expected, abs=1e-12)


def finite_differences(x, theta, weights, spec, h=1e-6):
    grad = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = h
        up = information_gain(x + e, theta, weights, spec)
        down = information_gain(x - e, theta, weights, spec)
        grad[i] = (up - down) / (2 * h)
    return grad


@settings(max_examples=20, deadline=None)
@given(spec_index=st.integers(0, len(SPECS) - 1), seed=st.integers(0, 10_000))
def test_the_gradient_matches_central_finite_differences(spec_index, seed):
    spec = SPECS[spec_index]
    theta, weights = posterior(spec, 30, seed)
    x = query(spec, seed + 1)
    _, grad = information_and_gradient(x, theta, weights, spec)
    fd = finite_differences(x, theta, weights, spec)
    np.testing.assert_allclose(grad, fd, atol=1e-7, rtol=1e-5)
    assert np.abs(grad).max() > 1e-4  # a query at random is not a stationary point


def test_a_query_of_the_wrong_shape_and_bad_settings_are_refused():
    spec = SPECS[0]
    theta, weights = posterior(spec, 10, 0)
    with pytest.raises(ValueError, match="a query must be"):
        information_and_gradient(np.zeros((3, spec.features)), theta, weights, spec)
    for bad in (
        {"starts": 0},
        {"iterations": 0},
        {"particles": 0},
        {"low": 1.0, "high": -1.0},
        {"high": np.inf},
    ):
        with pytest.raises(ValueError, match="query optimisation needs"):
            QueryOptimisation(**bad)
    feats = np.stack([query(spec, i) for i in range(5)])
    with pytest.raises(ValueError, match="scores of a selection"):
        optimise_selection(
            feats, np.full(5, np.nan), theta, weights, spec, QueryOptimisation(), rng_of(0)
        )


def rng_of(seed):
    return np.random.default_rng(seed)


@pytest.mark.parametrize("spec", SPECS[:3], ids=["k2s2", "k3band-bias", "k2s3-identity"])
def test_optimised_query_beats_its_start_inside_the_box(spec):
    theta, weights = posterior(spec, 300, 3)
    feats = np.random.default_rng(4).uniform(-1, 1, (60, spec.n_nodes, spec.features))
    scores = exact_scores(feats, theta, weights / weights.sum(), spec, "information")
    scores[::2] = np.nan  # not rescored / asked already: never a start
    options = QueryOptimisation(starts=3, particles=64, iterations=30)
    best = optimise_selection(feats, scores, theta, weights, spec, options, rng_of(5))
    starts = np.argsort(np.where(np.isnan(scores), np.inf, -scores))[:3]
    assert best.start in starts and not np.isnan(scores[best.start])
    assert best.start_score == pytest.approx(scores[best.start], abs=1e-12)
    assert best.score >= np.nanmax(scores) - 1e-12  # no worse than the best start
    assert best.score == pytest.approx(information_gain(best.features, theta, weights, spec))
    assert best.score > best.start_score + 1e-3  # the box holds better queries than the database
    assert best.features.shape == (spec.n_nodes, spec.features)
    assert np.all(best.features >= -1.0) and np.all(best.features <= 1.0)
    assert best.evaluations > 3


def test_a_narrower_box_is_respected_and_starts_outside_it_are_clipped():
    spec = SPECS[0]
    theta, weights = posterior(spec, 100, 6)
    options = QueryOptimisation(low=-0.25, high=0.5, iterations=20)
    x, spent = optimise_query(query(spec, 7) * 3.0, theta, weights, spec, options)
    assert spent >= 1 and np.all(x >= -0.25) and np.all(x <= 0.5)
    assert np.isclose(x, 0.5).any() or np.isclose(x, -0.25).any()  # pushed to the box's faces


def test_the_optimisation_is_deterministic_for_a_seed():
    spec = SPECS[0]
    theta, weights = posterior(spec, 300, 8)
    feats = np.random.default_rng(9).uniform(-1, 1, (40, spec.n_nodes, spec.features))
    scores = exact_scores(feats, theta, weights / weights.sum(), spec, "information")
    options = QueryOptimisation(starts=2, particles=50, iterations=20)
    runs = [optimise_selection(feats, scores, theta, weights, spec, options, rng_of(10))]
    runs.append(optimise_selection(feats, scores, theta, weights, spec, options, rng_of(10)))
    assert np.array_equal(runs[0].features, runs[1].features)
    assert runs[0].score == runs[1].score and runs[0].start == runs[1].start
    every = QueryOptimisation(starts=2, particles=None, iterations=20)  # all weighted samples
    best = optimise_selection(feats, scores, theta, weights, spec, every, rng_of(10))
    assert best.score >= np.max(scores) - 1e-12
