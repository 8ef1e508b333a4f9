"""More known-answer and property tests of app.core.model: the spec, packing, transitions,
the logistic function, the leaf recursion and the answer-tuple indexing."""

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


def test_factorised_path_refuses_a_general_G():
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3))
    with pytest.raises(ValueError, match="rows are all equal"):
        answer_probabilities_factorised(np.zeros((1, 7, 2)), np.zeros((1, spec.n_params)), spec)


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
