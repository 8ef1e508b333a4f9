"""SMC and MH log evidence against brute force: quadrature over the prior (k = 1) and large
importance-sampling references with their own Monte Carlo error (k = 2)."""

import numpy as np
import pytest
from scipy import integrate
from scipy.special import logsumexp

from app.core.evidence import evidence_models, with_spec
from app.core.likelihood import AnswerData, log_likelihood
from app.core.model import ModelSpec, answer_index, answer_probabilities, pack
from app.core.priors import BoundedUniformPrior, GaussianPrior
from app.core.samplers import MetropolisHastings, SequentialMonteCarlo, log_prior_normaliser
from app.core.users import SimulatedUser

BOUND = 3.0


def answers_of(spec, truth, n, seed, scale=2.0):
    rng = np.random.default_rng(seed)
    features = rng.uniform(-scale, scale, size=(n, spec.n_nodes, spec.features))
    user = SimulatedUser(truth, spec, "noisy", rng)
    return AnswerData(spec).append(features, np.array([user.answer(q) for q in features]))


def smc_runs(spec, data, seeds, particles=2000, jumps=True):
    """log evidence of independent SMC runs, and their mean and standard error."""
    prior = BoundedUniformPrior(spec, bound=BOUND)
    out = []
    for seed in seeds:
        smc = SequentialMonteCarlo(
            prior, n_particles=particles, mode_jumps=jumps, rng=np.random.default_rng(seed)
        )
        smc.update(data)
        out.append(smc.log_evidence)
    out = np.array(out)
    return out, out.mean(), out.std(ddof=1) / np.sqrt(out.size)


def importance_reference(spec, data, draws=400_000, seed=5):
    """log p(D) from prior draws, and its standard error (delta method on the mean weight)."""
    theta = BoundedUniformPrior(spec, bound=BOUND).sample(np.random.default_rng(seed), draws)
    ll = np.concatenate([log_likelihood(c, data) for c in np.array_split(theta, 8)])
    w = np.exp(ll - ll.max())
    return float(logsumexp(ll) - np.log(draws)), float(w.std() / w.mean() / np.sqrt(draws))


def assert_close(runs, mean, se, ref, ref_se=0.0):
    assert np.all(np.abs(runs - ref) < 0.25), (runs, ref)  # every single run is near
    assert abs(mean - ref) < 0.1, (mean, ref)
    assert abs(mean - ref) < 4 * np.hypot(se, ref_se) + 0.02, (mean, se, ref, ref_se)


def test_one_mode_one_feature_matches_quadrature():
    spec = ModelSpec.create(1, 1, 2)
    data = answers_of(spec, np.array([1.5]), 25, seed=1)

    def lik(w):
        return np.exp(log_likelihood(np.array([[w]]), data)[0])

    ref = np.log(integrate.quad(lik, -BOUND, BOUND, epsabs=0, epsrel=1e-10, limit=200)[0])
    ref -= np.log(2 * BOUND)
    assert_close(*smc_runs(spec, data, range(6)), ref)


def test_one_mode_two_features_matches_polar_quadrature():
    spec = ModelSpec.create(1, 2, 2)
    data = answers_of(spec, np.array([1.2, -0.8]), 25, seed=2)
    r, wr = np.polynomial.legendre.leggauss(200)
    r, wr = BOUND * (r + 1) / 2, wr * BOUND / 2
    phi = np.linspace(0, 2 * np.pi, 400, endpoint=False)  # periodic: the trapezoid is spectral
    R, PHI = np.meshgrid(r, phi, indexing="ij")
    theta = np.stack([R * np.cos(PHI), R * np.sin(PHI)], axis=-1).reshape(-1, 2)
    ll = log_likelihood(theta, data).reshape(R.shape)
    weights = (wr * r)[:, None] * (2 * np.pi / phi.size)
    ref = logsumexp(ll, b=weights) - np.log(np.pi * BOUND**2)
    assert_close(*smc_runs(spec, data, range(6)), ref)


@pytest.mark.parametrize("model", ["study", "no_switch"])
def test_two_modes_match_a_large_importance_sampling_reference(model):
    study = ModelSpec.create(2, 2, 2)
    spec = study if model == "study" else evidence_models(study)["no_switch"]
    truth = pack(np.array([[[1.4, 0.3], [-0.9, 1.0]]]), np.array([[[1.2, -0.6]]]))[0]
    data = with_spec(answers_of(study, truth, 15, seed=3), spec)
    ref, ref_se = importance_reference(spec, data)
    assert ref_se < 0.02  # the reference itself is good to a few hundredths of a nat
    assert_close(*smc_runs(spec, data, range(6)), ref, ref_se)


def test_evidence_is_zero_before_any_answer_and_adds_up_over_updates():
    spec = ModelSpec.create(2, 2, 2)
    truth = pack(np.array([[[1.0, 0.0], [0.0, 1.0]]]), np.array([[[1.0, 0.0]]]))[0]
    data = answers_of(spec, truth, 8, seed=4)
    prior = BoundedUniformPrior(spec, bound=BOUND)
    one = SequentialMonteCarlo(prior, n_particles=400, rng=np.random.default_rng(9))
    one.update(AnswerData(spec))
    assert one.log_evidence == 0.0
    steps = SequentialMonteCarlo(prior, n_particles=400, rng=np.random.default_rng(9))
    for q in range(1, 9):
        steps.update(data.subset(slice(0, q)))
    one.update(data)
    assert one.log_evidence == steps.log_evidence
    np.testing.assert_array_equal(one.population_log_evidence, steps.population_log_evidence)
    assert one.posterior().diagnostics.extra["log_evidence"] == one.log_evidence
    z = np.exp(one.population_log_evidence)
    assert one.log_evidence == pytest.approx(np.log(z.mean()))
    assert one.log_evidence < 0  # answers of a finite user are never certain


def test_the_static_mixture_fast_path_is_the_tree_recursion():
    spec = evidence_models(ModelSpec.create(3, 2, 3))["no_switch"]
    assert np.array_equal(spec.G, np.eye(3))
    rng = np.random.default_rng(0)
    features = rng.uniform(-2, 2, size=(6, spec.n_nodes, 2))
    answers = rng.integers(0, 2, size=(6, 3))
    data = AnswerData(spec).append(features, answers)
    theta = BoundedUniformPrior(spec, bound=BOUND).sample(rng, 30)
    probs = answer_probabilities(features, theta, spec)
    ref = np.log(probs[np.arange(6)[:, None], np.arange(30), answer_index(answers)[:, None]])
    np.testing.assert_allclose(log_likelihood(theta, data), ref.sum(axis=0), rtol=1e-12)


def mh(spec, seed, **options):
    prior = BoundedUniformPrior(spec, bound=BOUND)
    return MetropolisHastings(
        prior,
        n_samples=2000,
        chains=50,
        burn_in=500,
        thin=10,
        step=0.3,
        rng=np.random.default_rng(seed),
        **options,
    )


def test_the_mh_importance_estimate_matches_the_references():
    one = ModelSpec.create(1, 1, 2)
    data = answers_of(one, np.array([1.5]), 25, seed=1)
    lik = lambda w: np.exp(log_likelihood(np.array([[w]]), data)[0])  # noqa: E731
    quad = np.log(integrate.quad(lik, -BOUND, BOUND, epsabs=0, epsrel=1e-10, limit=200)[0])
    two = ModelSpec.create(2, 2, 2)
    truth = pack(np.array([[[1.4, 0.3], [-0.9, 1.0]]]), np.array([[[1.2, -0.6]]]))[0]
    data2 = answers_of(two, truth, 15, seed=3)
    for spec, d, ref, ref_se in (
        (one, data, quad - np.log(2 * BOUND), 0.0),
        (two, data2, *importance_reference(two, data2)),
    ):
        for seed in range(2):
            extra = mh(spec, seed).update(d).diagnostics.extra
            est, se = extra["log_evidence"], extra["log_evidence_se"]
            assert 0 < se < 0.05
            assert abs(est - ref) < 0.1 and abs(est - ref) < 4 * np.hypot(se, ref_se) + 0.02


def test_the_mh_evidence_draws_do_not_touch_the_chains():
    spec = ModelSpec.create(2, 2, 2)
    data = answers_of(spec, np.zeros(6), 5, seed=6)
    with_is, without = mh(spec, 3), mh(spec, 3, evidence_draws=0)
    for _ in range(2):  # the second update continues each generator
        a, b = with_is.update(data), without.update(data)
        np.testing.assert_array_equal(a.samples, b.samples)
    assert b.diagnostics.extra["log_evidence"] is None


@pytest.mark.parametrize("bias", [False, True])
def test_the_prior_normaliser_is_the_supports_volume(bias):
    spec = ModelSpec.create(3 if not bias else 2, 2, 2, mode_bias=bias)
    prior = BoundedUniformPrior(spec, bound=1.5, bias_bound=2.0)
    rng = np.random.default_rng(1)
    half = np.r_[np.full(spec.n_params - spec.n_bias, 1.5), np.full(spec.n_bias, 2.0)]
    x = rng.uniform(-half, half, size=(2_000_000, spec.n_params))
    hit = np.isfinite(prior.log_prob(x)).mean()
    se = np.sqrt(hit * (1 - hit) / x.shape[0]) / hit
    mc = np.log(hit) + np.sum(np.log(2 * half))
    assert abs(log_prior_normaliser(prior, rng) - mc) < 4 * se


def test_the_gaussian_prior_normaliser_counts_the_mass_inside_the_support():
    spec = ModelSpec.create(1, 2, 2)
    rng = np.random.default_rng(2)
    inside = GaussianPrior(spec, np.zeros(2), 0.01 * np.eye(2), bound=1.0)
    assert log_prior_normaliser(inside, rng) == pytest.approx(np.log(2 * np.pi * 0.01), abs=1e-9)
    cut = GaussianPrior(spec, np.zeros(2), np.eye(2), bound=1.0)  # P(||w|| <= 1) = 1 - e^-1/2
    expected = np.log(2 * np.pi) + np.log(1 - np.exp(-0.5))
    assert log_prior_normaliser(cut, rng) == pytest.approx(expected, abs=0.02)


def test_the_mh_evidence_is_unknown_for_a_prior_without_a_normaliser():
    class HalfLine:  # a prior of another kind (the Prior protocol only): w > 0 on [0, BOUND]
        def __init__(self, spec):
            self.spec = spec

        def log_prob(self, theta):
            return np.where((theta[:, 0] > 0) & (theta[:, 0] < BOUND), 0.0, -np.inf)

        def sample(self, rng, size):
            return rng.uniform(0, BOUND, size=(size, 1))

    spec = ModelSpec.create(1, 1, 2)
    prior = HalfLine(spec)
    assert log_prior_normaliser(prior, np.random.default_rng(0)) is None
    data = answers_of(spec, np.array([1.0]), 5, seed=8)
    sampler = MetropolisHastings(prior, n_samples=200, chains=20, rng=np.random.default_rng(1))
    extra = sampler.update(data).diagnostics.extra
    assert extra["log_evidence"] is None and extra["log_evidence_se"] is None
