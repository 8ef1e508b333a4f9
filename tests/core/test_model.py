"""Known-answer tests of the likelihood: brute-force enumeration of mode paths (eq. 6)."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.likelihood import AnswerData, log_likelihood_per_query
from app.core.model import (
    ModelSpec,
    answer_index,
    answer_probabilities,
    answer_probabilities_factorised,
    stationary_distribution,
    transition_prior,
)


def brute_force(features, theta, spec):
    """Eq. 6 written out: sum over every mode path (j_0..j_s) with plain Python loops."""
    k, d, s = spec.modes, spec.features, spec.subqueries
    w = theta[: k * d].reshape(k, d)
    beta = np.vstack([theta[k * d : (2 * k - 1) * d].reshape(k - 1, d), np.zeros((1, d))])
    # The mode-utility bias: constants c_j = b_j (c_k = 0) added to β_j·φ (eq. 3).
    c = np.append(theta[(2 * k - 1) * d :], 0.0) if spec.mode_bias else np.zeros(k)
    probs = np.zeros(2**s)
    for t, answers in enumerate(itertools.product((0, 1), repeat=s)):
        nodes = [0]
        for a in answers:
            nodes.append(2 * nodes[-1] + 1 + a)
        for path in itertools.product(range(k), repeat=s + 1):
            p = spec.initial[path[0]]
            for i in range(1, s + 1):
                phi_prev = features[nodes[i - 1]]
                util = [beta[j] @ phi_prev + c[j] for j in range(k)]
                num = spec.G[path[i - 1], path[i]] * np.exp(util[path[i]])
                den = sum(spec.G[path[i - 1], j] * np.exp(util[j]) for j in range(k))
                chosen, other = nodes[i], nodes[i] + (1 if nodes[i] % 2 == 1 else -1)
                r_c, r_o = w[path[i]] @ features[chosen], w[path[i]] @ features[other]
                p *= num / den * np.exp(r_c) / (np.exp(r_c) + np.exp(r_o))
            probs[t] += p
    return probs


def random_G(rng, k):
    return rng.dirichlet(np.ones(k), size=k)


@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("s", [1, 2, 3])
def test_forward_recursion_equals_brute_force(k, s):
    rng = np.random.default_rng(10 * k + s)
    d = 3
    spec = ModelSpec.create(k, d, s, random_G(rng, k))
    features = rng.normal(size=(4, spec.n_nodes, d))
    theta = rng.normal(size=(3, spec.n_params))
    P = answer_probabilities(features, theta, spec)
    assert P.shape == (4, 3, 2**s)
    for n in range(4):
        for m in range(3):
            np.testing.assert_allclose(
                P[n, m], brute_force(features[n], theta[m], spec), rtol=1e-10
            )
    np.testing.assert_allclose(P.sum(axis=-1), 1.0, rtol=1e-12)


@pytest.mark.parametrize("k", [2, 3])
@pytest.mark.parametrize("s", [1, 2, 3])
@pytest.mark.parametrize("G", ["uniform", "band", "random"])
def test_forward_recursion_with_mode_bias_equals_brute_force(k, s, G):
    rng = np.random.default_rng(100 * k + 10 * s + len(G))
    d = 3
    Gm = random_G(rng, k) if G == "random" else transition_prior(G, k)
    spec = ModelSpec.create(k, d, s, Gm, mode_bias=True)
    assert spec.n_params == (2 * k - 1) * d + k - 1
    assert spec.parameter_names()[-1] == f"b{k - 1}"
    features = rng.normal(size=(4, spec.n_nodes, d))
    theta = rng.normal(size=(3, spec.n_params))
    theta[:, -(k - 1) :] *= 2.0  # biases of the size H3 needs
    P = answer_probabilities(features, theta, spec)
    for n in range(4):
        for m in range(3):
            np.testing.assert_allclose(
                P[n, m], brute_force(features[n], theta[m], spec), rtol=1e-10
            )
    if spec.rows_equal:
        np.testing.assert_allclose(
            answer_probabilities_factorised(features, theta, spec), P, rtol=1e-10
        )
    # The bias matters: setting it to 0 gives the bias-free model's probabilities.
    plain = ModelSpec.create(k, d, s, Gm)
    zero = theta.copy()
    zero[:, -(k - 1) :] = 0.0
    np.testing.assert_allclose(
        answer_probabilities(features, zero, spec),
        answer_probabilities(features, theta[:, : plain.n_params], plain),
        rtol=1e-12,
    )
    assert not np.allclose(P, answer_probabilities(features, zero, spec))


def test_mode_bias_needs_two_modes():
    with pytest.raises(ValueError, match="at least 2 modes"):
        ModelSpec.create(1, 3, 2, mode_bias=True)
    assert ModelSpec.create(2, 3, 2, mode_bias=True).n_bias == 1
    assert ModelSpec.create(2, 3, 2).n_params == 9


def test_given_initial_distribution_is_used():
    rng = np.random.default_rng(3)
    spec = ModelSpec.create(3, 2, 2, random_G(rng, 3), initial=[0.7, 0.2, 0.1])
    features = rng.normal(size=(2, spec.n_nodes, 2))
    theta = rng.normal(size=(2, spec.n_params))
    P = answer_probabilities(features, theta, spec)
    np.testing.assert_allclose(P[1, 0], brute_force(features[1], theta[0], spec), rtol=1e-10)


def eq9(phi, w1, w2, alpha):
    """Eq. 9 for k=2, uniform G, s=2, transcribed term by term."""
    out = np.zeros(4)
    for t, (a1, a2) in enumerate(itertools.product((0, 1), repeat=2)):
        n1 = 1 + a1
        n2 = 2 * n1 + 1 + a2
        o1, o2 = (n1 + 1 if n1 % 2 else n1 - 1), (n2 + 1 if n2 % 2 else n2 - 1)
        total = 0.0
        for j1, j2 in itertools.product((0, 1), repeat=2):
            term = 1.0
            for chosen, other, prev, j in ((n1, o1, 0, j1), (n2, o2, n1, j2)):
                wm = w1 if j == 0 else w2
                choice = np.exp(wm @ phi[chosen]) / (
                    np.exp(wm @ phi[chosen]) + np.exp(wm @ phi[other])
                )
                b1, b2 = alpha @ phi[prev], 0.0
                mode = np.exp(b1 if j == 0 else b2) / (np.exp(b1) + np.exp(b2))
                term *= choice * mode
            total += term
        out[t] = total
    return out


def test_two_modes_uniform_G_equals_eq9():
    rng = np.random.default_rng(5)
    spec = ModelSpec.create(2, 5, 2)
    features = rng.uniform(-1, 1, size=(6, 7, 5))
    theta = rng.normal(size=(4, spec.n_params))
    general = answer_probabilities(features, theta, spec)
    fast = answer_probabilities_factorised(features, theta, spec)
    for n in range(6):
        for m in range(4):
            w1, w2, alpha = theta[m, :5], theta[m, 5:10], theta[m, 10:]
            np.testing.assert_allclose(general[n, m], eq9(features[n], w1, w2, alpha), rtol=1e-10)
    np.testing.assert_allclose(fast, general, rtol=1e-10)


def test_factorised_path_covers_any_rows_equal_G():
    rng = np.random.default_rng(6)
    row = rng.dirichlet(np.ones(3))
    spec = ModelSpec.create(3, 4, 3, np.tile(row, (3, 1)))
    features = rng.normal(size=(5, spec.n_nodes, 4))
    theta = rng.normal(size=(3, spec.n_params))
    np.testing.assert_allclose(
        answer_probabilities_factorised(features, theta, spec),
        answer_probabilities(features, theta, spec),
        rtol=1e-10,
    )
    with pytest.raises(ValueError, match="rows are all equal"):
        answer_probabilities_factorised(features, theta, ModelSpec.create(3, 4, 3, np.eye(3)))


@pytest.mark.parametrize("G", ["uniform", "band", "random"])
@pytest.mark.parametrize("k, bias", [(1, False), (2, False), (3, False), (2, True), (3, True)])
def test_log_likelihood_matches_probability_of_the_answers(G, k, bias):
    rng = np.random.default_rng(k)
    Gm = random_G(rng, k) if G == "random" else transition_prior(G, k)
    spec = ModelSpec.create(k, 3, 2, Gm, mode_bias=bias)
    features = rng.normal(size=(8, 7, 3))
    answers = rng.integers(0, 2, size=(8, 2))
    theta = rng.normal(size=(5, spec.n_params))
    data = AnswerData(spec).append(features, answers)
    ll = log_likelihood_per_query(theta, data)
    P = answer_probabilities(features, theta, spec)
    expected = np.log(P[np.arange(8), :, answer_index(answers)])
    np.testing.assert_allclose(ll, expected, rtol=1e-10)


def test_stationary_distribution():
    G = np.array([[0.9, 0.1], [0.3, 0.7]])
    pi = stationary_distribution(G)
    np.testing.assert_allclose(pi @ G, pi, atol=1e-12)
    np.testing.assert_allclose(pi, [0.75, 0.25], atol=1e-12)
    np.testing.assert_allclose(stationary_distribution(np.eye(3)), np.full(3, 1 / 3))
    # Two closed classes {0} and {1, 2}, and a transient state 3 that leaks into both.
    G2 = np.array([[1, 0, 0, 0], [0, 0.5, 0.5, 0], [0, 0.2, 0.8, 0], [0.3, 0.3, 0, 0.4]])
    pi2 = stationary_distribution(G2)
    np.testing.assert_allclose(pi2 @ G2, pi2, atol=1e-12)
    np.testing.assert_allclose(pi2, [0.5, 0.5 * 2 / 7, 0.5 * 5 / 7, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    "G, message",
    [
        (np.array([[0.5, 0.6], [0.5, 0.5]]), "row-stochastic"),
        (np.array([[1.5, -0.5], [0.5, 0.5]]), "non-negative"),
        (np.eye(3), "must be 2x2"),
    ],
)
def test_invalid_transition_prior_is_refused(G, message):
    with pytest.raises(ValueError, match=message):
        ModelSpec.create(2, 3, 2, G)


def test_transition_prior_names():
    np.testing.assert_allclose(transition_prior("band", 3)[0], [0.5, 0.5, 0.0])
    np.testing.assert_allclose(transition_prior("identity", 2), np.eye(2))
    with pytest.raises(ValueError, match="unknown transition prior"):
        transition_prior("banded", 2)


@settings(max_examples=40, deadline=None)
@given(
    k=st.integers(1, 3),
    s=st.integers(1, 3),
    seed=st.integers(0, 2**32 - 1),
    scale=st.floats(0.01, 20.0),
)
def test_probabilities_are_a_distribution_for_any_input(k, s, seed, scale):
    rng = np.random.default_rng(seed)
    spec = ModelSpec.create(k, 4, s, random_G(rng, k))
    features = scale * rng.normal(size=(3, spec.n_nodes, 4))
    theta = scale * rng.normal(size=(2, spec.n_params))
    P = answer_probabilities(features, theta, spec)
    assert np.all(np.isfinite(P)) and np.all(P >= 0) and np.all(P <= 1 + 1e-12)
    np.testing.assert_allclose(P.sum(axis=-1), 1.0, rtol=1e-9)
