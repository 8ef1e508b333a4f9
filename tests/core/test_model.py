"""Known-answer and property tests of app.core.model: the answer probabilities against a
brute-force enumeration of mode paths (eq. 6) and eq. 9, then the spec, the transition priors
and the stationary law, packing, transitions, the logistic function, the leaf recursion and the
answer-tuple indexing."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.model import (
    ModelSpec,
    answer_index,
    answer_probabilities,
    answer_probabilities_factorised,
    choice_probabilities,
    leaf_probabilities,
    mode_biases,
    mode_utilities,
    pack,
    path_nodes,
    sigmoid,
    stationary_distribution,
    transition_matrices,
    transition_prior,
    unpack,
    validate_transition_prior,
)

# --- Answer probabilities by brute force ---------------------------------------------------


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
    band = ModelSpec.create(3, 2, 2, transition_prior("band", 3))
    with pytest.raises(ValueError, match="rows are all equal"):
        answer_probabilities_factorised(np.zeros((1, 7, 2)), np.zeros((1, band.n_params)), band)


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


# --- ModelSpec -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, message",
    [
        ((0, 2, 2), "must all be >= 1"),
        ((2, 0, 2), "must all be >= 1"),
        ((2, 2, 0), "must all be >= 1"),
    ],
)
def test_spec_refuses_non_positive_sizes(args, message):
    with pytest.raises(ValueError, match=message):
        ModelSpec.create(*args)


@pytest.mark.parametrize(
    "initial",
    [[0.5, 0.6], [1.2, -0.2], [1.0, 0.0, 0.0], [[0.5, 0.5]]],
)
def test_spec_refuses_an_initial_law_that_is_not_a_probability_vector(initial):
    with pytest.raises(ValueError, match="initial mode distribution"):
        ModelSpec.create(2, 3, 2, initial=initial)


def test_spec_sizes_and_parameter_names_agree():
    for k, d, s, bias in itertools.product((1, 2, 3), (1, 4), (1, 2, 3), (False, True)):
        if bias and k < 2:
            continue
        spec = ModelSpec.create(k, d, s, mode_bias=bias)
        names = spec.parameter_names()
        assert len(names) == spec.n_params == (2 * k - 1) * d + (k - 1 if bias else 0)
        assert len(set(names)) == len(names)
        assert spec.n_nodes == 2 ** (s + 1) - 1 and spec.n_answers == 2**s
        assert spec.n_bias == (k - 1 if bias else 0)
        assert names[0] == "w1[0]" and names[k * d - 1] == f"w{k}[{d - 1}]"
        if k > 1:
            assert names[k * d] == "alpha1[0]"
        # Default G is uniform, so the initial law is uniform too.
        np.testing.assert_allclose(spec.initial, np.full(k, 1 / k))
        assert spec.rows_equal


def test_rows_equal_is_false_for_a_band_prior_and_true_for_equal_rows():
    assert not ModelSpec.create(3, 2, 2, transition_prior("band", 3)).rows_equal
    G = np.tile([0.2, 0.3, 0.5], (3, 1))
    spec = ModelSpec.create(3, 2, 2, G)
    assert spec.rows_equal
    # Equal rows: the stationary law is that row.
    np.testing.assert_allclose(spec.initial, [0.2, 0.3, 0.5], atol=1e-12)


def test_initial_law_is_normalised_and_kept():
    spec = ModelSpec.create(2, 2, 1, initial=[0.25, 0.75])
    np.testing.assert_allclose(spec.initial, [0.25, 0.75])


# --- Transition priors and the stationary law ----------------------------------------------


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


def test_validate_transition_prior_messages():
    with pytest.raises(ValueError, match=r"G must be 2x2, got shape \(3, 3\)"):
        validate_transition_prior(np.eye(3), 2)
    with pytest.raises(ValueError, match="finite, non-negative"):
        validate_transition_prior(np.array([[np.nan, 1.0], [0.5, 0.5]]), 2)
    with pytest.raises(ValueError, match="finite, non-negative"):
        validate_transition_prior(np.array([[1.5, -0.5], [0.5, 0.5]]), 2)
    with pytest.raises(ValueError, match="row-stochastic"):
        validate_transition_prior(np.array([[0.5, 0.4], [0.5, 0.5]]), 2)
    validate_transition_prior(np.array([[0.5, 0.5], [0.1, 0.9]]), 2)  # no error


def test_named_priors_by_hand():
    np.testing.assert_allclose(transition_prior("identity", 3), np.eye(3))
    np.testing.assert_allclose(transition_prior("identity", 2), np.eye(2))
    np.testing.assert_allclose(transition_prior("uniform", 2), np.full((2, 2), 0.5))
    band = transition_prior("band", 4)
    expected = np.array(
        [
            [1 / 2, 1 / 2, 0, 0],
            [1 / 3, 1 / 3, 1 / 3, 0],
            [0, 1 / 3, 1 / 3, 1 / 3],
            [0, 0, 1 / 2, 1 / 2],
        ]
    )
    np.testing.assert_allclose(band, expected)
    np.testing.assert_allclose(transition_prior("band", 3)[0], [0.5, 0.5, 0.0])
    np.testing.assert_allclose(transition_prior(expected, 4), expected)
    with pytest.raises(ValueError, match="unknown transition prior 'ring'"):
        transition_prior("ring", 3)
    with pytest.raises(ValueError, match="row-stochastic"):
        transition_prior(np.ones((2, 2)), 2)


@settings(max_examples=40, deadline=None)
@given(k=st.integers(1, 5), seed=st.integers(0, 10_000))
def test_stationary_law_of_an_irreducible_chain_is_invariant(k, seed):
    G = np.random.default_rng(seed).dirichlet(np.ones(k), size=k) + 1e-3
    G /= G.sum(axis=1, keepdims=True)
    pi = stationary_distribution(G)
    assert pi.shape == (k,) and np.all(pi >= 0)
    assert pi.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(pi @ G, pi, atol=1e-10)


def test_stationary_law_with_a_transient_state_puts_no_mass_on_it():
    # State 0 leaks into the closed class {1, 2}; the stationary law ignores it.
    G = np.array([[0.5, 0.25, 0.25], [0.0, 0.2, 0.8], [0.0, 0.6, 0.4]])
    pi = stationary_distribution(G)
    assert pi[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(pi @ G, pi, atol=1e-12)
    # Known answer for the 2-state block: π ∝ (0.6, 0.8).
    np.testing.assert_allclose(pi[1:], [0.6 / 1.4, 0.8 / 1.4], atol=1e-12)


def test_stationary_law_averages_closed_classes():
    # Two absorbing blocks {0} and {1, 2}: each gets half of the mass.
    G = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [0.0, 0.5, 0.5]])
    np.testing.assert_allclose(stationary_distribution(G), [0.5, 0.25, 0.25], atol=1e-12)


# --- Packing -------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    k=st.integers(1, 4),
    d=st.integers(1, 5),
    M=st.integers(1, 6),
    bias=st.booleans(),
    seed=st.integers(0, 1000),
)
def test_pack_unpack_round_trip(k, d, M, bias, seed):
    bias = bias and k > 1
    spec = ModelSpec.create(k, d, 1, mode_bias=bias)
    theta = np.random.default_rng(seed).normal(size=(M, spec.n_params))
    w, alpha = unpack(theta, k, d)
    assert w.shape == (M, k, d) and alpha.shape == (M, k - 1, d)
    b = mode_biases(theta, spec)
    if bias:
        assert b.shape == (M, k) and np.all(b[:, -1] == 0.0)
        np.testing.assert_array_equal(pack(w, alpha, b[:, :-1]), theta)
    else:
        assert b is None
        np.testing.assert_array_equal(pack(w, alpha), theta)
    # The layout: w_j occupies entries j·d .. (j+1)·d − 1.
    np.testing.assert_array_equal(w[:, -1], theta[:, (k - 1) * d : k * d])


def test_mode_utilities_append_a_zero_last_mode():
    alpha = np.arange(12.0).reshape(2, 2, 3)
    beta = mode_utilities(alpha)
    assert beta.shape == (2, 3, 3)
    np.testing.assert_array_equal(beta[:, :2], alpha)
    np.testing.assert_array_equal(beta[:, 2], 0.0)


# --- Transitions and choices ---------------------------------------------------------------


def test_transition_matrices_by_hand():
    G = np.array([[0.5, 0.5], [0.2, 0.8]])
    beta = np.array([[[1.0, 0.0], [0.0, 0.0]]])  # mode 1 utility φ_0, mode 2 zero
    phi = np.array([np.log(3.0), 5.0])  # e^{β_1·φ} = 3
    T = transition_matrices(phi, beta, G)[0]
    np.testing.assert_allclose(T[0], [0.5 * 3 / (0.5 * 3 + 0.5), 0.5 / (0.5 * 3 + 0.5)])
    np.testing.assert_allclose(T[1], [0.2 * 3 / (0.2 * 3 + 0.8), 0.8 / (0.2 * 3 + 0.8)])
    # A bias of log 2 on mode 1 doubles its weight.
    Tb = transition_matrices(phi, beta, G, np.array([[np.log(2.0), 0.0]]))[0]
    np.testing.assert_allclose(Tb[0], [3 / 3.5, 0.5 / 3.5])


@settings(max_examples=30, deadline=None)
@given(k=st.integers(1, 4), seed=st.integers(0, 1000), scale=st.sampled_from([0.1, 1.0, 300.0]))
def test_transition_matrices_are_row_stochastic_and_respect_zeros_of_G(k, seed, scale):
    rng = np.random.default_rng(seed)
    G = transition_prior("band", k)
    beta = scale * rng.normal(size=(3, k, 4))
    phi = rng.normal(size=(5, 4))
    T = transition_matrices(phi, beta, G)
    assert T.shape == (5, 3, k, k)
    assert np.all(np.isfinite(T))
    np.testing.assert_allclose(T.sum(axis=-1), 1.0, atol=1e-12)
    assert np.all(T[..., G == 0] == 0.0)


def test_identity_G_never_switches_mode():
    beta = np.random.default_rng(0).normal(size=(2, 3, 2))
    T = transition_matrices(np.ones(2), beta, np.eye(3))
    np.testing.assert_allclose(T, np.broadcast_to(np.eye(3), T.shape))


def test_sigmoid_is_stable_and_symmetric():
    x = np.array([-1e4, -750.0, -30.0, -1.0, 0.0, 1.0, 30.0, 750.0, 1e4])
    with np.errstate(over="raise", invalid="raise", divide="raise"):  # underflow to 0 is fine
        y = sigmoid(x)
    assert np.all(np.isfinite(y)) and np.all((y >= 0) & (y <= 1))
    assert y[4] == 0.5 and y[0] == 0.0 and y[-1] == 1.0
    np.testing.assert_allclose(y[3], 1 / (1 + np.e))
    np.testing.assert_allclose(sigmoid(-x), 1.0 - y, atol=1e-15)
    assert np.all(np.diff(y) >= 0)
    # Integer input gives floats.
    assert sigmoid(np.array([0, 1])).dtype == float


def test_choice_probabilities_known_values():
    w = np.array([[[1.0, 0.0], [0.0, -2.0]]])  # (M=1, k=2, d=2)
    phi_a, phi_b = np.array([1.0, 1.0]), np.array([0.0, 0.0])
    p = choice_probabilities(phi_a, phi_b, w)
    np.testing.assert_allclose(p, [[1 / (1 + np.exp(-1.0)), 1 / (1 + np.exp(2.0))]])
    # Swapping the options gives the complement.
    np.testing.assert_allclose(choice_probabilities(phi_b, phi_a, w), 1.0 - p)


# --- Leaves, paths and indices -------------------------------------------------------------


@pytest.mark.parametrize("s", [1, 2, 3, 4])
def test_leaf_probabilities_equal_products_along_each_path(s):
    rng = np.random.default_rng(s)
    node_pA = rng.uniform(size=(3, 2**s - 1))
    leaves = leaf_probabilities(node_pA, s)
    assert leaves.shape == (3, 2**s)
    np.testing.assert_allclose(leaves.sum(axis=-1), 1.0)
    for answers in itertools.product((0, 1), repeat=s):
        node, p = 0, np.ones(3)
        for a in answers:
            p = p * (node_pA[:, node] if a == 0 else 1.0 - node_pA[:, node])
            node = 2 * node + 1 + a
        t = int(answer_index(np.array([answers]))[0])
        np.testing.assert_allclose(leaves[:, t], p)
        assert node == 2**s - 1 + t  # the leaf of answer tuple t


def test_path_nodes_and_answer_index_known_values():
    answers = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    assert answer_index(answers).tolist() == [0, 1, 2, 3]
    assert path_nodes(answers, 2).tolist() == [[0, 1, 3], [0, 1, 4], [0, 2, 5], [0, 2, 6]]
    assert answer_index(np.array([[1, 0, 1]])).tolist() == [5]
    assert path_nodes(np.array([[1, 0, 1]]), 3).tolist() == [[0, 2, 5, 12]]


@settings(max_examples=50, deadline=None)
@given(s=st.integers(1, 6), data=st.data())
def test_path_ends_at_the_leaf_of_the_answer_index(s, data):
    answers = np.array(data.draw(st.lists(st.integers(0, 1), min_size=s, max_size=s)))[None]
    nodes = path_nodes(answers, s)[0]
    assert nodes[0] == 0
    for i in range(s):  # each node is a child of the one before
        assert (nodes[i + 1] - 1) // 2 == nodes[i]
        assert nodes[i + 1] == 2 * nodes[i] + 1 + answers[0, i]
    assert nodes[-1] == 2**s - 1 + answer_index(answers)[0]


def test_answer_probabilities_do_not_depend_on_the_chunk_size():
    rng = np.random.default_rng(3)
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3))
    feats = rng.normal(size=(11, 7, 2))
    theta = rng.normal(size=(4, spec.n_params))
    whole = answer_probabilities(feats, theta, spec)
    for chunk in (1, 3, 11, 100):
        np.testing.assert_allclose(answer_probabilities(feats, theta, spec, chunk=chunk), whole)


def test_identical_options_give_fair_coin_answers():
    """When both options of every sub-query are the same trajectory, every answer is 1/2."""
    rng = np.random.default_rng(5)
    spec = ModelSpec.create(2, 3, 2, transition_prior("band", 2))
    q = rng.normal(size=(7, 3))
    q[2], q[4], q[6] = q[1], q[3], q[5]
    P = answer_probabilities(q[None], rng.normal(size=(3, spec.n_params)), spec)
    np.testing.assert_allclose(P, 0.25)


def test_one_mode_model_is_a_product_of_logistic_choices():
    spec = ModelSpec.create(1, 2, 2)
    w = np.array([0.7, -1.3])
    rng = np.random.default_rng(8)
    q = rng.normal(size=(7, 2))
    P = answer_probabilities(q[None], w[None], spec)[0, 0]

    def pa(n):
        return 1 / (1 + np.exp(-w @ (q[2 * n + 1] - q[2 * n + 2])))

    expected = [pa(0) * pa(1), pa(0) * (1 - pa(1)), (1 - pa(0)) * pa(2), (1 - pa(0)) * (1 - pa(2))]
    np.testing.assert_allclose(P, expected)
