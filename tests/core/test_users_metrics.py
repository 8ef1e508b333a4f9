"""Simulated users follow the model; r (eq. 12) measures alignment."""

import numpy as np
import pytest

from app.core.metrics import alignment
from app.core.model import ModelSpec, answer_probabilities, pack, transition_prior
from app.core.priors import in_support
from app.core.users import SimulatedUser, canonical_truth, draw_ground_truth


def test_noisy_user_answers_with_the_model_probabilities():
    rng = np.random.default_rng(0)
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3))
    truth = rng.normal(size=spec.n_params)
    query = rng.normal(size=(7, 2))
    user = SimulatedUser(truth, spec, "noisy", rng)
    n = 20000
    counts = np.zeros(4)
    for _ in range(n):
        a = user.answer(query)
        counts[2 * a[0] + a[1]] += 1
    expected = answer_probabilities(query[None], truth[None], spec)[0, 0]
    sd = np.sqrt(expected * (1 - expected) / n)
    np.testing.assert_array_less(np.abs(counts / n - expected), 5 * sd + 1e-9)


def test_oracle_user_takes_the_most_probable_mode_and_answer():
    spec = ModelSpec.create(2, 2, 2)
    # Mode 1 likes feature 0, mode 2 dislikes it; alpha makes mode 1 likelier after trajectories
    # with a positive feature 1.
    truth = pack(np.array([[[2.0, 0.0], [-2.0, 0.0]]]), np.array([[[0.0, 3.0]]]))[0]
    q = np.zeros((7, 2))
    q[0, 1] = 1.0  # after q0, mode 1 is likelier -> prefers the option with larger feature 0
    q[1, 0], q[2, 0] = 1.0, -1.0
    q[3, 0], q[4, 0] = 1.0, -1.0  # after 1A (feature 1 = 0): tie between modes
    q[1, 1] = -1.0  # ...but 1A has feature 1 = -1, so mode 2 is likelier -> prefers smaller
    user = SimulatedUser(truth, spec, "oracle", np.random.default_rng(0))
    assert list(user.answer(q)) == [0, 1]
    assert user.modes_visited[-1] == [0, 1]


def test_ground_truths_follow_the_label_order_and_canonicalisation_keeps_the_model():
    rng = np.random.default_rng(1)
    for k in (1, 2, 3):
        spec = ModelSpec.create(k, 4, 2)
        for _ in range(20):
            t = draw_ground_truth(spec, rng)
            assert in_support(t[None] / (10 * np.abs(t).max()), spec)[0]
    spec = ModelSpec.create(2, 3, 2)
    w = rng.normal(size=(2, 3))
    alpha = np.array([[-0.5, 0.2, 0.1]])  # violates alpha1[0] > 0: modes get swapped
    canon = canonical_truth(w, alpha)
    np.testing.assert_allclose(canon[:3], w[1])
    np.testing.assert_allclose(canon[6:], -alpha[0])
    q = rng.normal(size=(5, 7, 3))
    raw = pack(w[None], alpha[None])
    np.testing.assert_allclose(
        answer_probabilities(q, raw, spec), answer_probabilities(q, canon[None], spec)
    )


def test_alignment_metric():
    spec = ModelSpec.create(2, 3, 2)
    truth = np.arange(1.0, 10.0)
    same = np.tile(truth * 0.1, (5, 1))
    r = alignment(same, truth, spec)
    assert r == pytest.approx({"w1": 1.0, "w2": 1.0, "alpha1": 1.0})
    r = alignment(-same, truth, spec)
    assert r["w1"] == pytest.approx(-1.0)
    mixed = np.vstack([same, -same])
    weights = np.array([3.0] * 5 + [1.0] * 5)
    assert alignment(mixed, truth, spec, weights)["alpha1"] == pytest.approx(0.5)
    ortho = np.zeros((1, 9))
    ortho[0, :3] = [2.0, -1.0, 0.0]  # ⟂ w1* = (1, 2, 3)
    assert alignment(ortho, truth, spec)["w1"] == pytest.approx(0.0)


def test_truths_with_a_given_mode_likelihood():
    from app.core.users import mode_one_likelihood, truth_with_mode_likelihood

    rng = np.random.default_rng(3)
    spec = ModelSpec.create(2, 3, 2)
    # Skewed features, as in the driving world, make mode likelihoods away from 0.5 reachable.
    trajectories = 3.0 * (rng.exponential(size=(3000, 3)) - 1.0)
    for target in (0.42, 0.5, 0.58):
        truth = truth_with_mode_likelihood(spec, trajectories, target, rng)
        assert mode_one_likelihood(truth, spec, trajectories) == pytest.approx(target, abs=0.01)
        assert np.linalg.norm(truth[6:]) > 0.1  # the dynamics are not switched off
    with pytest.raises(ValueError, match="no ground truth"):
        truth_with_mode_likelihood(spec, trajectories, 0.999, rng, tries=20)


def test_mode_bias_in_truths_users_prior_and_metric():
    from app.core.priors import BoundedUniformPrior
    from app.core.users import mode_one_likelihood, truth_with_mode_likelihood

    rng = np.random.default_rng(4)
    spec = ModelSpec.create(2, 3, 2, mode_bias=True)
    truth = draw_ground_truth(spec, rng)
    assert truth.shape == (spec.n_params,) and truth[-1] != 0.0
    # Relabelling moves the bias with its mode: b -> -b when the modes swap.
    w, alpha, b = rng.normal(size=(2, 3)), np.array([[-0.5, 0.2, 0.1]]), np.array([0.8])
    canon = canonical_truth(w, alpha, b)
    assert canon[-1] == pytest.approx(-0.8)
    q = rng.normal(size=(5, 7, 3))
    raw = pack(w[None], alpha[None], b[None])
    np.testing.assert_allclose(
        answer_probabilities(q, raw, spec), answer_probabilities(q, canon[None], spec)
    )
    # The H3 user: mode 1 in 80 % of the transitions with α as drawn (|b| within the prior).
    trajectories = rng.uniform(-1, 1, size=(3000, 3))
    h3 = truth_with_mode_likelihood(spec, trajectories, 0.8, rng)
    assert mode_one_likelihood(h3, spec, trajectories) == pytest.approx(0.8, abs=0.01)
    assert 0.5 < h3[-1] <= 3.0
    # A noisy H3 user is in mode 1 about 80 % of the time on these trajectories.
    user = SimulatedUser(h3, spec, "noisy", rng)
    for _ in range(1500):
        user.answer(rng.uniform(-1, 1, size=(7, 3)))
    share = np.mean([m == 0 for modes in user.modes_visited for m in modes])
    assert share == pytest.approx(0.8, abs=0.03)
    # The prior: |b| <= 3, uniform; the label order stays on alpha's first component.
    prior = BoundedUniformPrior(spec)
    draws = prior.sample(np.random.default_rng(0), 20000)
    assert np.all(in_support(draws, spec)) and np.all(draws[:, 6] > 0)
    assert np.abs(draws[:, -1]).max() == pytest.approx(3.0, abs=0.01)
    assert np.var(draws[:, -1]) == pytest.approx(3.0, rel=0.05)  # uniform on [-3, 3]
    outside = draws[:3].copy()
    outside[:, -1] = 3.5
    assert not np.any(in_support(outside, spec))
    # Without the bias the prior draws are the bias-free model's, bit for bit.
    plain = ModelSpec.create(2, 3, 2)
    np.testing.assert_array_equal(
        BoundedUniformPrior(plain).sample(np.random.default_rng(0), 50),
        prior.sample(np.random.default_rng(0), 50)[:, :-1],
    )
    # r: alpha1 alone as before, and alpha1_b over the (d + 1)-vector (alpha1, b1).
    r = alignment(np.tile(h3, (4, 1)), h3, spec)
    assert set(r) == {"w1", "w2", "alpha1", "alpha1_b"}
    assert r["alpha1_b"] == pytest.approx(1.0)
    flipped = np.tile(h3, (4, 1))
    flipped[:, -1] *= -1.0
    r2 = alignment(flipped, h3, spec)
    assert r2["alpha1"] == pytest.approx(1.0) and r2["alpha1_b"] < 1.0
