"""The lapse rate ε and the weak answer ("about the same") against brute-force enumeration.

The references enumerate every mode sequence (m_0, m_1, ..., m_s) and every answer code of a
query by hand, with each mode transition (eq. 3) and each answer probability written out from
its definition: P(A | j) = σ(w_j·Δ − δ), P(B | j) = σ(−w_j·Δ − δ), P(same | j) = 1 − both (½
for each continuation), then (1 − ε)·p + ε/n with n the answers offered.
"""

import itertools
import math

import numpy as np
import pytest

from app.core.kernel import FusedKernel, exact_scores
from app.core.likelihood import AnswerData, log_likelihood_per_query
from app.core.model import (
    ModelSpec,
    answer_probabilities,
    answer_probabilities_factorised,
    transition_prior,
)
from app.core.priors import BoundedUniformPrior
from app.core.users import SimulatedUser, draw_ground_truth

RTOL, ATOL = 2e-4, 2e-6  # the fused kernel's tolerance against the exact path (test_kernel.py)


def logistic(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def make_spec(k, s, G, lapse, delta, seed, bias=False):
    rng = np.random.default_rng(seed)
    matrix = rng.dirichlet(np.ones(k), size=k) if G == "random" else transition_prior(G, k)
    return ModelSpec.create(k, 3, s, matrix, mode_bias=bias, lapse=lapse, weak_threshold=delta)


def brute_force(query, theta, spec):
    """P(code tuple) for every tuple of codes (in index order) by summing over modes."""
    k, d, s = spec.modes, spec.features, spec.subqueries
    w = theta[: k * d].reshape(k, d)
    beta = np.vstack([theta[k * d : (2 * k - 1) * d].reshape(k - 1, d), np.zeros((1, d))])
    b = np.append(theta[(2 * k - 1) * d :], 0.0) if spec.mode_bias else np.zeros(k)
    n_offered = 3 if spec.weak else 2
    delta = spec.weak_threshold or 0.0

    def answer(code, x):
        if not spec.weak:
            p = logistic(x) if code == 0 else 1.0 - logistic(x)
            return (1 - spec.lapse) * p + spec.lapse / n_offered
        pa, pb = logistic(x - delta), logistic(-x - delta)
        p = [pa, pb, 1.0 - pa - pb][min(code, 2)]
        p = (1 - spec.lapse) * p + spec.lapse / n_offered
        return p / 2 if code >= 2 else p

    def move(j0, j1, phi):
        u = [spec.G[j0, j] * math.exp(beta[j] @ phi + b[j]) for j in range(k)]
        return u[j1] / sum(u)

    out = []
    for codes in itertools.product(range(spec.n_codes), repeat=s):
        total = 0.0
        for modes in itertools.product(range(k), repeat=s + 1):
            p, node = spec.initial[modes[0]], 0
            for i, code in enumerate(codes):
                p *= move(modes[i], modes[i + 1], query[node])
                x = w[modes[i + 1]] @ (query[2 * node + 1] - query[2 * node + 2])
                p *= answer(code, x)
                node = 2 * node + 1 + code % 2
            total += p
        out.append(total)
    return np.array(out)


CASES = [  # k, s, G, ε, δ (None: A/B answers only), mode bias
    (1, 2, "uniform", 0.1, None, False),
    (2, 1, "uniform", 0.05, None, False),
    (2, 2, "uniform", 0.2, None, True),
    (2, 3, "random", 0.1, None, False),
    (3, 2, "band", 0.3, None, False),
    (1, 2, "uniform", 0.0, 0.5, False),
    (2, 1, "uniform", 0.0, 1.0, False),
    (2, 2, "uniform", 0.1, 0.75, True),
    (2, 2, "identity", 0.05, 0.3, False),
    (3, 2, "random", 0.2, 1.5, False),
    (2, 3, "band", 0.0, 0.05, False),
]


@pytest.mark.parametrize("k, s, G, lapse, delta, bias", CASES)
def test_answer_probabilities_match_brute_force(k, s, G, lapse, delta, bias):
    spec = make_spec(k, s, G, lapse, delta, seed=k + 10 * s, bias=bias)
    rng = np.random.default_rng(3 * k + s)
    feats = rng.uniform(-1.5, 1.5, size=(4, spec.n_nodes, spec.features))
    theta = rng.normal(0, 1.5, size=(3, spec.n_params))
    P = answer_probabilities(feats, theta, spec)
    assert P.shape == (4, 3, spec.n_codes**s)
    for n in range(4):
        for m in range(3):
            expected = brute_force(feats[n], theta[m], spec)
            np.testing.assert_allclose(P[n, m], expected, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(P.sum(axis=-1), 1.0, rtol=1e-12)
    if spec.rows_equal:
        factorised = answer_probabilities_factorised(feats, theta, spec)
        np.testing.assert_allclose(factorised, P, rtol=1e-10)


def codes_of(index, spec):
    """The code tuple (s,) of answer-tuple index ``index``: most significant code first."""
    c, s = spec.n_codes, spec.subqueries
    return np.array([(index // c ** (s - 1 - i)) % c for i in range(s)])


@pytest.mark.parametrize("k, s, G, lapse, delta, bias", CASES)
def test_log_likelihood_is_the_log_probability_of_the_answers(k, s, G, lapse, delta, bias):
    spec = make_spec(k, s, G, lapse, delta, seed=7 + k, bias=bias)
    rng = np.random.default_rng(11 * k + s)
    feats = rng.uniform(-1.5, 1.5, size=(12, spec.n_nodes, spec.features))
    theta = rng.normal(0, 1.5, size=(5, spec.n_params))
    index = rng.integers(spec.n_answers, size=12)
    answers = np.array([codes_of(t, spec) for t in index])
    data = AnswerData(spec).append(feats, answers)
    np.testing.assert_array_equal(data.codes, answers)
    P = answer_probabilities(feats, theta, spec)[np.arange(12), :, index]
    np.testing.assert_allclose(log_likelihood_per_query(theta, data), np.log(P), rtol=1e-10)
    half = data.subset(slice(0, 6))
    np.testing.assert_allclose(log_likelihood_per_query(theta, half), np.log(P[:6]), rtol=1e-10)


@pytest.mark.parametrize(
    "k, s, G, lapse, delta",
    [
        (2, 2, "uniform", 0.1, None),  # the pair path
        (2, 3, "band", 0.2, None),  # the pair path (band = uniform for k = 2)
        (2, 2, "random", 0.05, None),  # the forward path
        (3, 2, "band", 0.1, None),
        (4, 2, "uniform", 0.3, None),
        (2, 2, "uniform", 0.0, 0.75),  # the weak answer's factorised path
        (2, 3, "uniform", 0.1, 0.5),
        (3, 2, "uniform", 0.05, 1.0),
        (2, 2, "random", 0.1, 0.75),  # the weak answer with any G: the exact path
    ],
)
def test_fused_kernel_agrees_with_the_exact_path(k, s, G, lapse, delta):
    spec = make_spec(k, s, G, lapse, delta, seed=5 * k + s)
    rng = np.random.default_rng(k + s)
    feats = rng.uniform(-1, 1, size=(50, spec.n_nodes, spec.features))
    theta = BoundedUniformPrior(spec).sample(rng, 60)
    weights = rng.dirichlet(np.ones(60))
    kernel = FusedKernel(feats, spec)
    rows = rng.permutation(50)[:17]
    for method in ("volume", "information"):
        exact = exact_scores(feats, theta, weights, spec, method)
        for chunk in (None, 7):
            fast = kernel.scores(theta, weights, method, chunk=chunk)
            np.testing.assert_allclose(fast, exact, rtol=RTOL, atol=ATOL)
        fast = kernel.scores(theta, weights, method, rows=rows)
        np.testing.assert_allclose(fast, exact[rows], rtol=RTOL, atol=ATOL)


def test_a_lapse_makes_answers_less_informative():
    rng = np.random.default_rng(0)
    base = make_spec(2, 2, "uniform", 0.0, None, seed=0)
    feats = rng.uniform(-1, 1, size=(40, base.n_nodes, base.features))
    theta = BoundedUniformPrior(base).sample(rng, 80)
    weights = np.full(80, 1 / 80)
    gains = [
        exact_scores(feats, theta, weights, base.with_answer_model(eps), "information")
        for eps in (0.0, 0.1, 0.3)
    ]
    assert np.all(gains[0] > gains[1]) and np.all(gains[1] > gains[2]) and np.all(gains[2] > 0)


def test_identical_options_carry_no_information_with_the_weak_answer():
    rng = np.random.default_rng(1)
    spec = make_spec(2, 2, "uniform", 0.1, 0.75, seed=1)
    feats = rng.uniform(-1, 1, size=(20, spec.n_nodes, spec.features))
    feats[:, 2::2] = feats[:, 1::2]  # every option B equal to its option A
    theta = BoundedUniformPrior(spec).sample(rng, 50)
    gain = FusedKernel(feats, spec).scores(theta, np.full(50, 0.02), "information")
    np.testing.assert_allclose(gain, 0.0, atol=1e-6)
    exact = exact_scores(feats, theta, np.full(50, 0.02), spec, "information")
    np.testing.assert_allclose(exact, 0.0, atol=1e-12)


@pytest.mark.parametrize(
    "kind, lapse, delta", [("noisy", 0.0, 0.75), ("noisy", 0.3, None), ("noisy", 0.2, 1.0)]
)
def test_noisy_users_answer_by_the_likelihood(kind, lapse, delta):
    """The frequencies of a noisy user's answer tuples are the model's probabilities (with the
    user's lapse as the model's ε) within Monte Carlo error."""
    spec = make_spec(2, 2, "uniform", lapse, delta, seed=2)
    rng = np.random.default_rng(4)
    truth = draw_ground_truth(spec, rng)
    query = rng.uniform(-1, 1, size=(spec.n_nodes, spec.features))
    learner = spec.with_answer_model(0.0, delta)  # the user's lapse is its own, not the model's
    user = SimulatedUser(truth, learner, kind, np.random.default_rng(5), lapse=lapse)
    n = 6000
    index = np.array([codes_of_inverse(user.answer(query), spec) for _ in range(n)])
    counts = np.bincount(index, minlength=spec.n_answers)
    p = answer_probabilities(query[None], truth[None], spec)[0, 0]
    se = np.sqrt(p * (1 - p) / n)
    assert np.all(np.abs(counts / n - p) <= 4.5 * se + 1e-3)


def codes_of_inverse(codes, spec):
    return int(sum(c * spec.n_codes ** (spec.subqueries - 1 - i) for i, c in enumerate(codes)))


def test_a_lapsing_oracle_answers_at_random_at_the_lapse_rate():
    spec = make_spec(2, 1, "uniform", 0.0, None, seed=3)
    truth = np.zeros(spec.n_params)
    truth[: spec.features] = [4.0, 0.0, 0.0]  # mode 1 prefers A strongly,
    truth[spec.features : 2 * spec.features] = [3.0, 0.0, 0.0]  # and so does mode 2
    query = np.zeros((spec.n_nodes, spec.features))
    query[1, 0] = 1.0  # option A's first feature is higher
    for lapse in (0.0, 0.2):
        user = SimulatedUser(truth, spec, "oracle", np.random.default_rng(6), lapse=lapse)
        answers = np.array([user.answer(query)[0] for _ in range(4000)])
        assert abs(answers.mean() - lapse / 2) <= 4 * math.sqrt(lapse / 2 / 4000 + 1e-9) + 1e-9


def test_an_oracle_answers_same_when_the_options_are_close():
    spec = make_spec(1, 1, "uniform", 0.0, 1.0, seed=0)
    truth = np.array([1.0, 0.0, 0.0])
    query = np.zeros((spec.n_nodes, spec.features))
    query[1, 0] = 0.2  # w·Δ = 0.2 < δ: P(same) is the largest of the three
    user = SimulatedUser(truth, spec, "oracle", np.random.default_rng(0))
    codes = np.array([user.answer(query)[0] for _ in range(400)])
    assert set(codes) == {2, 3} and 0.4 < np.mean(codes == 2) < 0.6  # the 50/50 continuation
    query[1, 0] = 3.0  # w·Δ = 3 > δ: A
    assert user.answer(query)[0] == 0


@pytest.mark.parametrize(
    "lapse, delta, message",
    [
        (-0.1, None, "lapse"),
        (1.0, None, "lapse"),
        (np.nan, None, "lapse"),
        (0.0, -1.0, "thresh"),
        (0.1, 0.0, "thresh"),
    ],
)
def test_bad_answer_models_are_refused(lapse, delta, message):
    with pytest.raises(ValueError, match=message):
        ModelSpec.create(2, 3, 2, lapse=lapse, weak_threshold=delta)


def test_answer_data_refuses_codes_the_model_does_not_offer():
    binary, weak = ModelSpec.create(2, 3, 2), ModelSpec.create(2, 3, 2, weak_threshold=0.5)
    feats = np.zeros((1, binary.n_nodes, 3))
    with pytest.raises(ValueError, match="0 \\(option A\\) or 1"):
        AnswerData(binary).append(feats, np.array([[0, 2]]))
    data = AnswerData(weak)
    with pytest.raises(ValueError, match="same, then B"):
        data.append(feats, np.array([[4, 0]]))
    assert len(data) == 0
    data.append(feats, np.array([[3, 0]]))
    np.testing.assert_array_equal(data.answers, [[1, 0]])
    np.testing.assert_array_equal(data.weak, [[True, False]])


def test_worker_processes_and_the_selector_score_the_answer_models_alike():
    from app.core.acquisition import QuerySelector
    from app.core.parallel import ParallelKernel

    rng = np.random.default_rng(8)
    for spec in (make_spec(2, 2, "uniform", 0.1, 0.75, 0), make_spec(3, 2, "band", 0.2, None, 0)):
        feats = rng.uniform(-1, 1, size=(40, spec.n_nodes, spec.features))
        theta = BoundedUniformPrior(spec).sample(rng, 30)
        weights = np.full(30, 1 / 30)
        one = FusedKernel(feats, spec).scores(theta, weights, "information")
        with ParallelKernel(feats, spec, workers=2) as kernel:
            np.testing.assert_allclose(kernel.scores(theta, weights, "information"), one, 1e-6)
        selector = QuerySelector(feats, spec, "information", threads=1)
        choice = selector.select(theta, weights, exclude=[int(np.argmax(one))], rng=rng)
        exact = exact_scores(feats, theta, weights, spec, "information")
        exact[int(np.argmax(one))] = -np.inf
        assert exact[choice.index] >= exact.max() - 1e-5
