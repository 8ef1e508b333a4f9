"""Samplers against an importance-sampling reference (10^6 prior draws) on a small problem."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays
from scipy.special import logsumexp as scipy_logsumexp

from app.core import logsumexp as logsumexp_module
from app.core.convergence import effective_sample_size, rhat, split_rhat, weight_ess
from app.core.likelihood import AnswerData, log_likelihood
from app.core.model import ModelSpec, pack, unpack
from app.core.priors import BoundedUniformPrior, GaussianPrior, in_support
from app.core.proposals import random_walk
from app.core.samplers import MetropolisHastings, SequentialMonteCarlo, _min_ess, unique_rows
from app.core.users import SimulatedUser

QUANTILES = (0.1, 0.5, 0.9)


def weighted_quantiles(x, w, qs):
    order = np.argsort(x)
    cdf = np.cumsum(w[order])
    cdf /= cdf[-1]
    return np.array([x[order][np.searchsorted(cdf, q)] for q in qs])


@pytest.fixture(scope="module")
def problem():
    """d=2, k=2, s=2, 20 answers of a noisy user with a truth inside the support."""
    rng = np.random.default_rng(2024)
    spec = ModelSpec.create(2, 2, 2)
    truth = pack(np.array([[[0.8, 0.3], [-0.5, 0.6]]]), np.array([[[0.7, -0.4]]]))[0]
    features = rng.uniform(-2, 2, size=(20, 7, 2))
    user = SimulatedUser(truth, spec, "noisy", rng)
    answers = np.array([user.answer(q) for q in features])
    data = AnswerData(spec).append(features, answers)
    prior = BoundedUniformPrior(spec)
    draws = prior.sample(np.random.default_rng(7), 1_000_000)
    logw = np.concatenate([log_likelihood(c, data) for c in np.array_split(draws, 10)])
    w = np.exp(logw - logw.max())
    w /= w.sum()
    ref_mean = w @ draws
    ref_sd = np.sqrt(w @ (draws - ref_mean) ** 2)
    ref_q = np.array([weighted_quantiles(draws[:, p], w, QUANTILES) for p in range(draws.shape[1])])
    return {
        "spec": spec,
        "data": data,
        "prior": prior,
        "mean": ref_mean,
        "sd": ref_sd,
        "quantiles": ref_q,
        "is_ess": 1.0 / np.sum(w * w),
    }


def make(name, prior, seed):
    rng = np.random.default_rng(seed)
    if name in ("smc", "smc-jumps"):
        jumps = name == "smc-jumps"
        return SequentialMonteCarlo(
            prior, n_particles=4000, populations=4, mode_jumps=jumps, rng=rng
        )
    return MetropolisHastings(
        prior, n_samples=4000, chains=100, burn_in=1000, thin=25, step=0.3, rng=rng
    )


@pytest.mark.parametrize("name", ["smc", "smc-jumps", "mh"])
def test_sampler_matches_importance_sampling_reference(problem, name):
    # The reference itself is precise: its ESS is in the tens of thousands.
    assert problem["is_ess"] > 20_000
    sampler = make(name, problem["prior"], seed=1)
    if name != "mh":  # the SMC sampler sees the answers one by one, as in a study
        for q in range(1, len(problem["data"]) + 1):
            post = sampler.update(problem["data"].subset(slice(0, q)))
    else:
        post = sampler.update(problem["data"])
    samples = post.resampled(np.random.default_rng(0))
    assert np.all(in_support(post.samples, problem["spec"]))
    # Monte-Carlo tolerance: 5 standard errors with an effective size of 1000 (a quarter of
    # the 4000 samples, an allowance for the correlation between samples).
    tol = 5 * problem["sd"] / np.sqrt(1000)
    np.testing.assert_array_less(np.abs(samples.mean(axis=0) - problem["mean"]), tol)
    q = np.quantile(samples, QUANTILES, axis=0).T
    np.testing.assert_array_less(np.abs(q - problem["quantiles"]), np.outer(2.5 * tol, [1, 1, 1]))
    d = post.diagnostics
    # SMC populations agree closely; the paper's MH still shows its slow mixing after 2000 steps.
    assert d.rhat < {"smc": 1.05, "smc-jumps": 1.05, "mh": 1.2}[name]
    assert d.ess > 200
    if name == "mh":
        assert 0.15 < d.acceptance < 0.5  # the adapted step lands near the 0.3 target


def test_samplers_are_reproducible_with_a_seed(problem):
    for name in ("smc", "mh"):
        a = make(name, problem["prior"], 5).update(problem["data"]).samples
        b = make(name, problem["prior"], 5).update(problem["data"]).samples
        np.testing.assert_array_equal(a, b)


def test_smc_data_may_only_grow(problem):
    smc = make("smc", problem["prior"], 3)
    smc.update(problem["data"])
    with pytest.raises(ValueError, match="only grow"):
        smc.update(problem["data"].subset(slice(0, 5)))


def test_mh_does_not_mix_on_a_multimodal_target_and_says_so():
    """Two well-separated modes: chains started in different modes give a large split-R̂."""
    spec = ModelSpec.create(1, 1, 1)

    class TwoBumps:
        def __init__(self):
            self.spec = spec

        def log_prob(self, theta):
            x = theta[:, 0]
            inside = np.abs(x) <= 1
            lp = np.logaddexp(-0.5 * ((x - 0.7) / 0.03) ** 2, -0.5 * ((x + 0.7) / 0.03) ** 2)
            return np.where(inside, lp, -np.inf)

        def sample(self, rng, size):
            return rng.choice([-0.7, 0.7], size=(size, 1)) + 0.01 * rng.normal(size=(size, 1))

    mh = MetropolisHastings(
        TwoBumps(),
        n_samples=200,
        chains=20,
        burn_in=100,
        thin=2,
        step=0.01,
        rng=np.random.default_rng(0),
    )
    post = mh.update(AnswerData(spec))
    assert post.diagnostics.rhat > 2.0


def test_gaussian_prior_from_samples_keeps_the_support():
    spec = ModelSpec.create(2, 3, 2)
    rng = np.random.default_rng(0)
    base = BoundedUniformPrior(spec).sample(rng, 5000)
    near = base[np.linalg.norm(base[:, :3] - 0.3, axis=1) < 0.6]
    prior = GaussianPrior.from_samples(spec, near)
    draws = prior.sample(rng, 2000)
    assert draws.shape == (2000, spec.n_params)
    assert np.all(in_support(draws, spec))
    np.testing.assert_allclose(draws.mean(axis=0)[:3], near.mean(axis=0)[:3], atol=0.05)
    outside = draws[:3].copy()
    outside[:, 0] = 5.0
    assert np.all(prior.log_prob(outside) == -np.inf)
    assert np.all(np.isfinite(prior.log_prob(draws[:10])))


def test_uniform_prior_draws_are_uniform_on_the_support():
    from scipy import stats

    spec = ModelSpec.create(3, 4, 2)
    draws = BoundedUniformPrior(spec).sample(np.random.default_rng(1), 20000)
    assert np.all(in_support(draws, spec))
    # ||w||^d is uniform on [0, 1] for a uniform draw from the d-ball.
    radius = np.linalg.norm(draws[:, :4], axis=1)
    assert stats.kstest(radius**4, "uniform").pvalue > 1e-3
    # Ordered first components of alpha: the largest of two positive halves.
    a1, a2 = draws[:, 12], draws[:, 16]
    assert np.all(a1 > a2) and np.all(a2 > 0)


def test_rhat_and_ess_on_known_chains():
    rng = np.random.default_rng(0)
    iid = rng.normal(size=(4, 2000, 2))
    assert np.all(np.abs(split_rhat(iid) - 1) < 0.01)
    np.testing.assert_allclose(effective_sample_size(iid), 8000, rtol=0.25)
    shifted = iid + np.array([0, 0, 3, 3])[:, None, None]
    assert np.all(rhat(shifted) > 1.5)
    # AR(1) with rho: ESS ≈ n (1 − rho) / (1 + rho).
    rho, n = 0.8, 20000
    x = np.zeros((2, n, 1))
    e = rng.normal(size=(2, n))
    for t in range(1, n):
        x[:, t, 0] = rho * x[:, t - 1, 0] + e[:, t]
    np.testing.assert_allclose(effective_sample_size(x)[0], 2 * n * (1 - rho) / (1 + rho), rtol=0.2)
    assert weight_ess(np.zeros(10)) == pytest.approx(10)
    assert weight_ess(np.array([0.0, -np.inf, -np.inf])) == pytest.approx(1)


def test_smc_state_round_trip_continues_identically(problem):
    data = problem["data"]
    straight = make("smc", problem["prior"], 11)
    straight.update(data.subset(slice(0, 10)))
    saved = straight.get_state()
    end = straight.update(data)
    resumed = SequentialMonteCarlo.from_state(problem["prior"], saved, populations=4)
    again = resumed.update(data)
    np.testing.assert_array_equal(again.samples, end.samples)
    np.testing.assert_array_equal(again.weights, end.weights)


def test_smc_rejuvenation_keeps_the_posterior(problem):
    smc = make("smc", problem["prior"], 12)
    smc.update(problem["data"])
    post = smc.rejuvenate(problem["data"])
    assert post.diagnostics.steps >= 2 and 0.05 < post.diagnostics.acceptance < 0.9
    np.testing.assert_allclose(post.weights, 1 / 4000)
    tol = 5 * problem["sd"] / np.sqrt(1000)
    np.testing.assert_array_less(np.abs(post.mean() - problem["mean"]), tol)
    with pytest.raises(ValueError, match="absorbed"):
        smc.rejuvenate(problem["data"].subset(slice(0, 3)))


def test_smc_with_mode_bias_matches_importance_sampling_reference():
    """The samplers need nothing for the bias (a flat vector, the prior's support): SMC's
    posterior of θ = [w1, w2, α, b] matches an importance-sampling reference, b included."""
    rng = np.random.default_rng(31)
    spec = ModelSpec.create(2, 2, 2, mode_bias=True)
    truth = pack(np.array([[[0.8, 0.3], [-0.5, 0.6]]]), np.array([[[0.6, -0.3]]]), [[1.5]])[0]
    features = rng.uniform(-2, 2, size=(15, 7, 2))
    user = SimulatedUser(truth, spec, "noisy", rng)
    data = AnswerData(spec).append(features, np.array([user.answer(q) for q in features]))
    prior = BoundedUniformPrior(spec)
    draws = prior.sample(np.random.default_rng(8), 300_000)
    assert np.all(in_support(draws, spec)) and np.abs(draws[:, -1]).max() > 2.9
    logw = np.concatenate([log_likelihood(c, data) for c in np.array_split(draws, 6)])
    w = np.exp(logw - logw.max())
    w /= w.sum()
    ref_mean = w @ draws
    ref_sd = np.sqrt(w @ (draws - ref_mean) ** 2)
    smc = SequentialMonteCarlo(prior, n_particles=2000, populations=4, rng=np.random.default_rng(2))
    for q in range(1, len(data) + 1):
        post = smc.update(data.subset(slice(0, q)))
    assert np.all(in_support(post.samples, spec))
    tol = 5 * ref_sd / np.sqrt(500)
    np.testing.assert_array_less(np.abs(post.mean() - ref_mean), tol)
    assert ref_sd[-1] < 0.9 * np.sqrt(3.0)  # the answers moved b from its prior (sd √3)


@pytest.mark.parametrize("bound", [0.5, 5.0])
def test_uniform_prior_with_a_bound_is_uniform_on_its_ball(bound):
    """The norm bound B (issue 15): draws fill the B-ball uniformly and keep the label order."""
    from scipy import stats

    spec = ModelSpec.create(2, 3, 2)
    prior = BoundedUniformPrior(spec, bound=bound)
    draws = prior.sample(np.random.default_rng(3), 20000)
    assert np.all(in_support(draws, spec, bound=bound))
    assert np.all(np.isfinite(prior.log_prob(draws)))
    radius = np.linalg.norm(draws[:, 3:6], axis=1) / bound
    assert stats.kstest(radius**3, "uniform").pvalue > 1e-3
    # A point just outside the ball is outside the support; inside a larger bound it is in.
    out = draws[:1].copy()
    out[0, :3] = [bound * 1.01, 0.0, 0.0]
    assert prior.log_prob(out)[0] == -np.inf
    assert np.isfinite(BoundedUniformPrior(spec, bound=bound * 1.02).log_prob(out)[0])
    assert np.all(draws[:, 6] > 0)  # the label order α_1[0] > 0


@pytest.mark.parametrize("bound", [0.0, -1.0, float("nan"), float("inf")])
def test_priors_refuse_a_bound_that_is_not_positive(bound):
    spec = ModelSpec.create(2, 2, 2)
    with pytest.raises(ValueError, match="norm bound"):
        BoundedUniformPrior(spec, bound=bound)
    with pytest.raises(ValueError, match="norm bound"):
        GaussianPrior(spec, np.zeros(spec.n_params), np.eye(spec.n_params), bound=bound)


def test_smc_with_a_wide_bound_matches_importance_sampling_reference():
    """With B = 4 and a consistent (oracle) user of ‖w‖ ≈ 3, the posterior reaches norms the
    unit bound cannot (the reason for the wider default) and SMC still matches an
    importance-sampling reference (300 000 prior draws)."""
    rng = np.random.default_rng(41)
    spec = ModelSpec.create(2, 2, 2)
    truth = pack(np.array([[[2.4, 1.2], [-1.5, 2.5]]]), np.array([[[2.0, -1.5]]]))[0]
    features = rng.uniform(-1, 1, size=(12, 7, 2))
    user = SimulatedUser(truth, spec, "oracle", rng)
    data = AnswerData(spec).append(features, np.array([user.answer(q) for q in features]))
    prior = BoundedUniformPrior(spec, bound=4.0)
    draws = prior.sample(np.random.default_rng(9), 300_000)
    logw = np.concatenate([log_likelihood(c, data) for c in np.array_split(draws, 6)])
    w = np.exp(logw - logw.max())
    w /= w.sum()
    assert 1.0 / np.sum(w * w) > 1000  # the reference is precise enough (ESS ≈ 1 900)
    ref_mean = w @ draws
    ref_sd = np.sqrt(w @ (draws - ref_mean) ** 2)
    smc = SequentialMonteCarlo(prior, n_particles=2000, populations=4, rng=np.random.default_rng(3))
    for q in range(1, len(data) + 1):
        post = smc.update(data.subset(slice(0, q)))
    assert np.all(in_support(post.samples, spec, bound=4.0))
    tol = 5 * ref_sd / np.sqrt(500)
    np.testing.assert_array_less(np.abs(post.mean() - ref_mean), tol)
    norms = np.linalg.norm(post.resampled(np.random.default_rng(0))[:, :2], axis=1)
    assert np.median(norms) > 1.5  # far outside what B = 1 allows


@pytest.mark.parametrize("P", range(1, 41))
def test_random_walk_proposals_equal_the_einsum_bit_for_bit(P):
    """The compiled proposals are the numpy form's numbers exactly, for every parameter count
    (so stored sessions replay identically): the einsum's own summation order."""
    rng = np.random.default_rng(P)
    for pops, size in ((4, 250), (1, 7), (3, 1)):
        chol = rng.standard_normal((pops, P, P))
        z = rng.standard_normal((pops, size, P))
        particles, scale = rng.standard_normal((pops * size, P)), float(rng.random())
        expected = particles + scale * np.einsum("pij,psj->psi", chol, z).reshape(-1, P)
        assert np.array_equal(random_walk(particles, chol, z, scale), expected)


def test_random_walk_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match="random_walk needs"):
        random_walk(np.zeros((5, 3)), np.zeros((2, 3, 3)), np.zeros((2, 2, 3)), 1.0)


def test_population_ess_and_unique_rows_equal_their_reference_forms():
    """The bisection's one-pass ESS is weight_ess row by row; unique_rows is np.unique's count
    (−0.0 and 0.0 the same row)."""
    rng = np.random.default_rng(3)
    for pops, size in ((4, 250), (1, 1000), (5, 3)):
        lw = rng.standard_normal((pops, size)) * rng.uniform(0.1, 30.0)
        assert _min_ess(lw) == min(weight_ess(row) for row in lw)
    x = rng.standard_normal((50, 4))[rng.integers(50, size=300)]
    x[:3, 0], x[3:5] = 0.0, x[5:7]
    x[1, 0] = -0.0
    assert unique_rows(x) == np.unique(x, axis=0).shape[0]
    assert unique_rows(np.zeros((0, 4))) == 0


def test_smc_from_state_takes_no_prior_draw_and_keeps_its_options(problem):
    """from_state rebuilds the sampler without drawing from the prior (a prior whose sampler
    fails still loads) with the given options, and refuses unknown ones."""
    data, prior = problem["data"], problem["prior"]
    smc = SequentialMonteCarlo(prior, n_particles=200, populations=2, rng=np.random.default_rng(1))
    smc.update(data.subset(slice(0, 3)))

    class NoDraws(BoundedUniformPrior):
        def sample(self, rng, size):
            raise AssertionError("from_state drew from the prior")

    again = SequentialMonteCarlo.from_state(
        NoDraws(prior.spec), smc.get_state(), populations=2, max_moves=5
    )
    assert (again.pops, again.max_moves, again.min_moves) == (2, 5, 2)
    assert np.array_equal(again.particles, smc.particles)
    with pytest.raises(TypeError):
        SequentialMonteCarlo.from_state(prior, smc.get_state(), steps=3)


@settings(max_examples=200, deadline=None)
@given(
    arrays(
        np.float64,
        array_shapes(min_dims=1, max_dims=2, min_side=1, max_side=40),
        elements=st.one_of(
            st.floats(-800, 800), st.sampled_from([-np.inf, np.inf, np.nan, 0.0, -0.0, 1.5])
        ),
    ),
    st.sampled_from([None, 0, -1]),
)
def test_logsumexp_is_scipys_bit_for_bit(a, axis):
    """The evidence's logsumexp gives scipy's numbers on any real array (ties, ±inf, NaN)."""
    assert logsumexp_module.EXACT
    with np.errstate(all="ignore"):
        mine = np.asarray(logsumexp_module._replica(a, axis=axis))
        theirs = np.asarray(scipy_logsumexp(a, axis=axis))
    assert mine.shape == theirs.shape and mine.tobytes() == theirs.tobytes()


@pytest.mark.parametrize("d", [1, 2, 5, 7, 8, 11])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_in_support_is_the_norm_and_order_definition(k, d):
    """in_support's column sums give np.linalg.norm's decisions exactly, on the sphere too."""
    rng = np.random.default_rng(10 * k + d)
    spec = ModelSpec.create(k, d, 2)
    theta = 0.45 * rng.standard_normal((20_000, spec.n_params))
    theta[:500] = np.round(theta[:500], 1)
    theta[500:600] /= np.linalg.norm(theta[500:600, :d], axis=1, keepdims=True)
    theta[600, 0], theta[601, -1], theta[602] = np.inf, np.nan, -0.0
    w, alpha = unpack(theta, k, d)
    for bound in (1.0, 0.7):
        expected = np.all(np.linalg.norm(w, axis=-1) <= bound, axis=-1)
        if k > 1:
            expected &= np.all(np.linalg.norm(alpha, axis=-1) <= bound, axis=-1)
            first = np.concatenate([alpha[:, :, 0], np.zeros((len(theta), 1))], axis=1)
            expected &= np.all(np.diff(first, axis=1) < 0, axis=1)
        assert np.array_equal(in_support(theta, spec, bound), expected)


WARM_CHECK = """
import json
import numpy as np
from app.core import proposals, support
from app.core.likelihood import AnswerData
from app.core.model import ModelSpec
from app.core.priors import BoundedUniformPrior
from app.core.samplers import SequentialMonteCarlo
from app.study.learning import posterior
kernels = {"random_walk": proposals._random_walk, "in_support": support._in_support}
posterior.warm_up()
warm = {name: len(k.signatures) for name, k in kernels.items()}
spec = ModelSpec.create(2, 5, 2)
rng = np.random.default_rng(0)
data = AnswerData(spec).append(rng.standard_normal((3, 7, 5)), rng.integers(2, size=(3, 2)))
SequentialMonteCarlo(BoundedUniformPrior(spec), n_particles=200, rng=rng).update(data)
print(json.dumps({"warm": warm, "after": {n: len(k.signatures) for n, k in kernels.items()}}))
"""


def test_the_warm_up_compiles_what_an_update_calls():
    """In a fresh process, posterior.warm_up loads both compiled kernels on the argument types
    an update passes them: the update compiles nothing more."""
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", WARM_CHECK], cwd=root, capture_output=True,
                         text=True, check=True, timeout=600)  # fmt: skip
    found = json.loads(out.stdout.strip().splitlines()[-1])
    assert found["warm"] == found["after"] == {"random_walk": 1, "in_support": 1}
