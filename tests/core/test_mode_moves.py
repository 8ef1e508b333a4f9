"""The SMC's mode-jump move: an involution that leaves the posterior invariant and that brings
a population stuck in the wrong pairing of w and α back."""

import numpy as np
import pytest

from app.core.likelihood import AnswerData, log_likelihood
from app.core.model import ModelSpec, pack
from app.core.priors import BoundedUniformPrior
from app.core.samplers import SequentialMonteCarlo, jump_kinds, mode_jump, systematic_resample
from app.core.users import SimulatedUser


@pytest.mark.parametrize(
    ("k", "bias", "kinds"),
    [(2, False, [(0, 1, False), (0, 1, True)]), (2, True, None), (3, False, None)],
)
def test_every_jump_is_a_volume_preserving_involution(k, bias, kinds):
    spec = ModelSpec.create(k, 3, 2, mode_bias=bias)
    if kinds is not None:
        assert jump_kinds(spec) == kinds
    if k == 3:
        assert jump_kinds(spec) == [(0, 1, False), (0, 2, False), (1, 2, False)]
    theta = np.random.default_rng(0).normal(size=(5, spec.n_params))
    for n in range(len(jump_kinds(spec))):
        once = mode_jump(theta, spec, np.full(5, n))
        assert not np.allclose(once, theta)
        np.testing.assert_array_equal(mode_jump(once, spec, np.full(5, n)), theta)
        # linear: the matrix of the map has determinant ±1 (a volume-preserving proposal)
        matrix = mode_jump(np.eye(spec.n_params), spec, np.full(spec.n_params, n))
        assert abs(abs(np.linalg.det(matrix)) - 1.0) < 1e-12
        np.testing.assert_allclose(theta @ matrix, once)


def test_swap_and_reflected_swap_move_the_right_blocks():
    spec = ModelSpec.create(2, 2, 1, mode_bias=True)
    theta = pack(np.array([[[1.0, 2.0], [3.0, 4.0]]]), np.array([[[0.5, 0.6]]]), [[0.7]])
    np.testing.assert_array_equal(mode_jump(theta, spec, [0]), [[3, 4, 1, 2, 0.5, 0.6, 0.7]])
    np.testing.assert_array_equal(mode_jump(theta, spec, [1]), [[3, 4, 1, 2, 0.5, -0.6, -0.7]])


def tiny_problem(answers=6, seed=5):
    """d=2, k=2, s=1: a broad posterior with mass on both pairings of w and α."""
    rng = np.random.default_rng(seed)
    spec = ModelSpec.create(2, 2, 1)
    truth = pack(np.array([[[0.9, 0.1], [-0.2, 0.8]]]), np.array([[[0.6, -0.5]]]))[0]
    features = rng.uniform(-2, 2, size=(answers, 3, 2))
    user = SimulatedUser(truth, spec, "noisy", rng)
    data = AnswerData(spec).append(features, np.array([user.answer(q) for q in features]))
    return spec, data


def test_jumps_leave_exact_posterior_draws_distributed_as_the_posterior():
    """Draws from the posterior (importance resampling of 400 000 prior draws) stay posterior
    draws after jump steps: every moment matches the reference within Monte Carlo error, while
    many particles do jump."""
    spec, data = tiny_problem()
    prior = BoundedUniformPrior(spec)
    rng = np.random.default_rng(11)
    draws = prior.sample(rng, 400_000)
    logw = log_likelihood(draws, data)
    w = np.exp(logw - logw.max())
    w /= w.sum()
    assert 1.0 / np.sum(w * w) > 50_000  # the reference is accurate
    mean, sd = w @ draws, np.sqrt(w @ (draws - w @ draws) ** 2)
    n = 20_000
    start = draws[systematic_resample(w, rng, n)]
    smc = SequentialMonteCarlo(prior, n_particles=n, populations=4, rng=rng)
    smc.particles = start.copy()
    smc.loglik = log_likelihood(start, data)  # as after absorbing every answer
    smc.seen = len(data)
    jumped = sum(smc.jump(data) for _ in range(3))
    assert jumped > 0.2 * n  # not a vacuous test: the move changes many particles
    moved = smc.particles
    assert np.all(np.abs(moved.mean(axis=0) - mean) < 5 * sd / np.sqrt(n))
    np.testing.assert_allclose(moved.std(axis=0), sd, rtol=0.05)
    # the bookkeeping stays exact: loglik is the log-likelihood of every answer
    np.testing.assert_allclose(smc.loglik, log_likelihood(moved, data), atol=1e-9)


def test_a_population_in_the_wrong_pairing_jumps_back():
    """Particles near the truth with w1 and w2 exchanged (the pairing a random walk cannot
    leave once the data are informative) return to the truth's pairing in one jump step."""
    rng = np.random.default_rng(3)
    spec = ModelSpec.create(2, 3, 2)
    truth = pack(np.array([[[0.9, 0.1, 0.2], [-0.3, 0.8, -0.1]]]), np.array([[[0.7, 0.5, -0.3]]]))
    user = SimulatedUser(truth[0], spec, "oracle", rng)
    features = rng.uniform(-1, 1, size=(80, 7, 3))
    data = AnswerData(spec).append(features, np.array([user.answer(q) for q in features]))
    near = truth + 0.02 * rng.standard_normal((400, spec.n_params))
    wrong = mode_jump(near, spec, np.zeros(400, dtype=int))
    assert np.all(log_likelihood(wrong, data) < log_likelihood(near, data))
    smc = SequentialMonteCarlo(BoundedUniformPrior(spec), n_particles=400, rng=rng)
    smc.particles, smc.seen = wrong.copy(), len(data)
    smc.loglik = log_likelihood(wrong, data)
    for _ in range(8):  # half the proposals are the swap (the other kind is rejected here)
        smc.jump(data)
    w1 = smc.particles[:, :3]
    assert np.mean(np.linalg.norm(w1 - truth[0, :3], axis=1) < 0.1) > 0.9


def test_smc_with_mode_jumps_records_them_and_matches_the_reference_without():
    """With ``mode_jumps`` the SMC runs through every answer, reports the accepted jumps, and
    its posterior mean agrees with the plain SMC's (both estimate the same posterior)."""
    spec, data = tiny_problem(answers=8)
    prior = BoundedUniformPrior(spec)
    means, jumps = [], 0
    for on in (False, True):
        smc = SequentialMonteCarlo(
            prior, n_particles=4000, mode_jumps=on, rng=np.random.default_rng(2)
        )
        for q in range(1, len(data) + 1):
            post = smc.update(data.subset(slice(0, q)))
            jumps += post.diagnostics.extra["jumps"] if on else 0
            if not on:
                assert post.diagnostics.extra["jumps"] == 0
        means.append(post.mean())
    assert jumps > 0
    np.testing.assert_allclose(means[0], means[1], atol=0.06)


def test_jump_needs_the_absorbed_data():
    spec, data = tiny_problem()
    smc = SequentialMonteCarlo(
        BoundedUniformPrior(spec), n_particles=100, rng=np.random.default_rng(0)
    )
    with pytest.raises(ValueError, match="absorbed"):
        smc.jump(data)
    assert not SequentialMonteCarlo(
        BoundedUniformPrior(ModelSpec.create(1, 2, 1)),
        n_particles=8,
        mode_jumps=True,
        rng=np.random.default_rng(0),
    ).mode_jumps  # one mode: nothing to jump between
