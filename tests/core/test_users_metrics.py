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
