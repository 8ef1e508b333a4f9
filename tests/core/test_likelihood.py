"""Tests of app.core.likelihood: AnswerData's input checks, the path reduction, and the
three likelihood paths (two modes, rows-equal G, general G) against the answer probabilities."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.likelihood import (
    AnswerData,
    log_likelihood,
    log_likelihood_per_query,
    reduce_paths,
)
from app.core.model import ModelSpec, answer_index, answer_probabilities, transition_prior


def _answered(spec: ModelSpec, Q: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    feats = rng.normal(size=(Q, spec.n_nodes, spec.features))
    answers = rng.integers(0, 2, size=(Q, spec.subqueries))
    return feats, answers


def test_empty_data_has_zero_rows_and_zero_likelihood():
    spec = ModelSpec.create(2, 3, 2)
    data = AnswerData(spec)
    assert len(data) == 0
    assert data.parent.shape == (0, 2, 3) and data.delta.shape == (0, 2, 3)
    theta = np.zeros((4, spec.n_params))
    assert log_likelihood_per_query(theta, data).shape == (0, 4)
    np.testing.assert_array_equal(log_likelihood(theta, data), np.zeros(4))


def test_append_accepts_one_query_without_a_batch_axis():
    spec = ModelSpec.create(2, 3, 2)
    feats, answers = _answered(spec, 1, 0)
    one = AnswerData(spec).append(feats[0], answers[0])
    batch = AnswerData(spec).append(feats, answers)
    assert len(one) == 1
    np.testing.assert_array_equal(one.parent, batch.parent)
    np.testing.assert_array_equal(one.delta, batch.delta)
    np.testing.assert_array_equal(one.answers, batch.answers)


def test_append_returns_the_data_and_accumulates_in_order():
    spec = ModelSpec.create(2, 2, 2)
    feats, answers = _answered(spec, 5, 1)
    data = AnswerData(spec)
    assert data.append(feats[:2], answers[:2]) is data
    data.append(feats[2:], answers[2:])
    whole = AnswerData(spec).append(feats, answers)
    assert len(data) == 5
    np.testing.assert_array_equal(data.delta, whole.delta)
    np.testing.assert_array_equal(data.answers, answers)


@pytest.mark.parametrize(
    "feat_shape, ans_shape",
    [((2, 5, 3), (2, 2)), ((2, 7, 4), (2, 2)), ((2, 7, 3), (2, 3)), ((2, 7, 3), (3, 2))],
)
def test_append_refuses_wrong_shapes_and_changes_nothing(feat_shape, ans_shape):
    spec = ModelSpec.create(2, 3, 2)
    data = AnswerData(spec)
    with pytest.raises(ValueError, match=r"expected features \(Q, 7, 3\) and answers \(Q, 2\)"):
        data.append(np.zeros(feat_shape), np.zeros(ans_shape, dtype=int))
    assert len(data) == 0


@pytest.mark.parametrize("bad", [2, -1])
def test_append_refuses_answers_other_than_zero_or_one(bad):
    spec = ModelSpec.create(2, 3, 2)
    data = AnswerData(spec)
    with pytest.raises(ValueError, match="answers must be 0"):
        data.append(np.zeros((1, 7, 3)), np.array([[0, bad]]))
    assert len(data) == 0


def test_subset_selects_queries_and_keeps_the_spec():
    spec = ModelSpec.create(2, 3, 2)
    feats, answers = _answered(spec, 6, 2)
    data = AnswerData(spec).append(feats, answers)
    part = data.subset(np.array([4, 1]))
    assert part.spec is spec and len(part) == 2
    np.testing.assert_array_equal(part.answers, answers[[4, 1]])
    theta = np.random.default_rng(0).normal(size=(3, spec.n_params))
    np.testing.assert_allclose(
        log_likelihood_per_query(theta, part), log_likelihood_per_query(theta, data)[[4, 1]]
    )
    head = data.subset(slice(0, 3))
    np.testing.assert_array_equal(head.delta, data.delta[:3])
    # The subset is a copy: appending to it leaves the original alone.
    head.append(feats[0], answers[0])
    assert len(head) == 4 and len(data) == 6


def test_reduce_paths_by_hand():
    # Features: node n has the single feature value n (d = 1), s = 2.
    feats = np.arange(7.0).reshape(1, 7, 1)
    parent, delta = reduce_paths(feats, np.array([[1, 0]]), 2)
    # Answer B then A: path 0 -> 2 -> 5; the other options are 1 and 6.
    assert parent[0, :, 0].tolist() == [0.0, 2.0]
    assert delta[0, :, 0].tolist() == [2.0 - 1.0, 5.0 - 6.0]
    parent, delta = reduce_paths(feats, np.array([[0, 1]]), 2)
    assert parent[0, :, 0].tolist() == [0.0, 1.0]
    assert delta[0, :, 0].tolist() == [1.0 - 2.0, 4.0 - 3.0]


CASES = [
    ("two modes, uniform G", 2, "uniform", False),
    ("two modes, uniform G, bias", 2, "uniform", True),
    ("two modes, unequal rows", 2, np.array([[0.7, 0.3], [0.7, 0.3]]), False),
    ("three modes, rows equal", 3, np.tile([0.2, 0.5, 0.3], (3, 1)), True),
    ("three modes, band", 3, "band", False),
    ("three modes, band, bias", 3, "band", True),
    ("one mode", 1, "uniform", False),
    ("two modes, random G, bias", 2, np.random.default_rng(2).dirichlet(np.ones(2), size=2), True),
    ("three modes, random G", 3, np.random.default_rng(3).dirichlet(np.ones(3), size=3), False),
]


@pytest.mark.parametrize("name, k, G, bias", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("s", [1, 2, 3])
def test_every_likelihood_path_equals_the_log_answer_probability(name, k, G, bias, s):
    spec = ModelSpec.create(k, 3, s, transition_prior(G, k), mode_bias=bias)
    feats, answers = _answered(spec, 9, 7 * s + k)
    theta = np.random.default_rng(s).normal(size=(5, spec.n_params))
    got = log_likelihood_per_query(theta, AnswerData(spec).append(feats, answers))
    P = answer_probabilities(feats, theta, spec)  # (Q, M, 2**s)
    expected = np.log(P[np.arange(9), :, answer_index(answers)])
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)


def _log_sigmoid(x: np.ndarray) -> np.ndarray:
    return -np.logaddexp(0.0, -x)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.sampled_from([1.0, 10.0, 50.0]),
    bias=st.booleans(),
)
def test_two_mode_fast_path_equals_a_log_space_reference_for_large_features(seed, scale, bias):
    """The k = 2 closed form (eq. 9) is exact on the prior's support (‖w‖, ‖α‖ ≤ 1) also for
    large features: it equals eq. 9 written in log space with logaddexp, never NaN or > 0."""
    rng = np.random.default_rng(seed)
    G = np.array([[0.3, 0.7], [0.3, 0.7]])
    spec = ModelSpec.create(2, 3, 2, G, mode_bias=bias)
    feats, answers = _answered(spec, 6, seed)
    data = AnswerData(spec).append(scale * feats, answers)
    theta = rng.normal(size=(4, spec.n_params))
    theta[:, :9] /= np.linalg.norm(theta[:, :9].reshape(4, 3, 3), axis=-1).repeat(3, axis=1)
    fast = log_likelihood_per_query(theta, data)
    assert not np.any(np.isnan(fast)) and np.all(fast <= 1e-12)
    d = 3
    w1, w2, alpha = theta[:, :d], theta[:, d : 2 * d], theta[:, 2 * d : 3 * d]
    b = theta[:, 3 * d] if bias else np.zeros(4)
    za = np.einsum("qsd,md->qsm", data.parent, alpha) + b + np.log(0.3 / 0.7)
    u1 = np.einsum("qsd,md->qsm", data.delta, w1)
    u2 = np.einsum("qsd,md->qsm", data.delta, w2)
    ref = np.logaddexp(
        _log_sigmoid(za) + _log_sigmoid(u1), _log_sigmoid(-za) + _log_sigmoid(u2)
    ).sum(axis=1)
    ok = ref > -600  # beyond that the closed form's clipping (by design) saturates
    np.testing.assert_allclose(fast[ok], ref[ok], rtol=1e-8, atol=1e-10)


def test_two_mode_fast_path_never_returns_a_positive_log_likelihood():
    """Far outside the prior's support the k = 2 closed form once overflowed to +inf (the
    product e_a (1 + e_1) of two exponentials); each exponent is now clipped to ±350."""
    spec = ModelSpec.create(2, 1, 1)
    data = AnswerData(spec).append(np.array([[[1.0], [0.0], [1.0]]]), np.array([[0]]))
    # Δ = φ(chosen) − φ(other) = −1, parent φ = 1: exponents −w1·Δ = 400 and −α·φ = 400.
    theta = np.array([[400.0, 0.0, -400.0]])
    # Then p = σ(−400) ≈ 0 and P(A) = p σ(−400) + (1 − p) σ(0) = 1/2.
    ll = log_likelihood_per_query(theta, data)
    assert ll[0, 0] == pytest.approx(np.log(0.5))


def test_log_likelihood_sums_over_queries():
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3))
    feats, answers = _answered(spec, 7, 4)
    data = AnswerData(spec).append(feats, answers)
    theta = np.random.default_rng(1).normal(size=(3, spec.n_params))
    np.testing.assert_allclose(
        log_likelihood(theta, data), log_likelihood_per_query(theta, data).sum(axis=0)
    )
    split = log_likelihood(theta, data.subset(slice(0, 3))) + log_likelihood(
        theta, data.subset(slice(3, 7))
    )
    np.testing.assert_allclose(log_likelihood(theta, data), split)


def test_probabilities_of_all_answer_tuples_sum_to_one():
    """Summing exp(log-likelihood) over every answer tuple of one query gives 1."""
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3), mode_bias=True)
    rng = np.random.default_rng(9)
    q = rng.normal(size=(7, 2))
    theta = rng.normal(size=(4, spec.n_params))
    all_answers = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    data = AnswerData(spec).append(np.repeat(q[None], 4, axis=0), all_answers)
    total = np.exp(log_likelihood_per_query(theta, data)).sum(axis=0)
    np.testing.assert_allclose(total, 1.0, rtol=1e-12)


def test_a_user_whose_reward_agrees_with_the_answers_is_likelier():
    """One mode that prefers feature 0: answers choosing the larger feature 0 are likelier
    under w = (+1, 0) than under w = (−1, 0)."""
    spec = ModelSpec.create(1, 2, 2)
    q = np.zeros((7, 2))
    q[1, 0], q[2, 0] = 1.0, -1.0
    q[3, 0], q[4, 0] = 2.0, 0.0
    data = AnswerData(spec).append(q, np.array([0, 0]))
    ll = log_likelihood(np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 5.0]]), data)
    assert ll[0] > ll[2] > ll[1]
    expected = np.log(1 / (1 + np.exp(-2.0))) + np.log(1 / (1 + np.exp(-2.0)))
    assert ll[0] == pytest.approx(expected)
    assert ll[2] == pytest.approx(2 * np.log(0.5))
