"""Tests of the metric r (eq. 12), the priors, the sampler diagnostics, the simulated users and
the small simulation experiment loop of app.core."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.convergence import Diagnostics, effective_sample_size, rhat, split_rhat, weight_ess
from app.core.experiment import (
    ExperimentConfig,
    ground_truths,
    make_sampler,
    random_feature_database,
    run_experiment,
    run_truth,
)
from app.core.metrics import alignment, parameter_labels
from app.core.model import ModelSpec, answer_probabilities, pack, transition_prior
from app.core.priors import (
    BIAS_BOUND,
    BoundedUniformPrior,
    GaussianPrior,
    in_support,
    uniform_ball,
)
from app.core.samplers import MetropolisHastings, SequentialMonteCarlo
from app.core.users import SimulatedUser, mode_one_likelihood, truth_with_mode_likelihood

# --- The metric r -------------------------------------------------------------------------


def test_parameter_labels():
    assert parameter_labels(ModelSpec.create(1, 2, 1)) == ["w1"]
    assert parameter_labels(ModelSpec.create(3, 2, 1)) == ["w1", "w2", "w3", "alpha1", "alpha2"]
    assert parameter_labels(ModelSpec.create(3, 2, 1, mode_bias=True))[-2:] == [
        "alpha1_b",
        "alpha2_b",
    ]


@settings(max_examples=40, deadline=None)
@given(
    k=st.integers(1, 3),
    seed=st.integers(0, 10_000),
    scale=st.floats(0.01, 100.0),
)
def test_r_is_invariant_to_positive_scaling_and_bounded(k, seed, scale):
    rng = np.random.default_rng(seed)
    spec = ModelSpec.create(k, 3, 2)
    truth = rng.normal(size=spec.n_params)
    samples = rng.normal(size=(20, spec.n_params))
    r = alignment(samples, truth, spec)
    assert list(r) == parameter_labels(spec)
    assert all(-1.0 - 1e-12 <= v <= 1.0 + 1e-12 for v in r.values())
    scaled = alignment(scale * samples, truth / scale, spec)
    assert scaled == pytest.approx(r)
    flipped = alignment(-samples, truth, spec)
    assert flipped == pytest.approx({key: -v for key, v in r.items()})


def test_r_known_value_by_hand_and_zero_vectors():
    spec = ModelSpec.create(1, 2, 1)
    truth = np.array([1.0, 0.0])
    samples = np.array([[1.0, 1.0], [0.0, 0.0], [-2.0, 0.0]])
    # Cosines: 1/√2, 0 (a zero vector counts as 0), −1.
    r = alignment(samples, truth, spec)
    assert r["w1"] == pytest.approx((1 / np.sqrt(2) + 0 - 1) / 3)
    r = alignment(samples, truth, spec, weights=np.array([2.0, 0.0, 0.0]))
    assert r["w1"] == pytest.approx(1 / np.sqrt(2))
    # Unnormalised weights are normalised.
    assert alignment(samples, truth, spec, np.array([5.0, 5.0, 10.0]))["w1"] == pytest.approx(
        0.25 / np.sqrt(2) - 0.5
    )


def test_r_with_the_mode_bias_compares_alpha_and_b_together():
    spec = ModelSpec.create(2, 2, 1, mode_bias=True)
    truth = pack(np.array([[[1.0, 0.0], [0.0, 1.0]]]), np.array([[[1.0, 0.0]]]), np.array([[1.0]]))
    # Same α, b = 0: cos((1, 0, 0), (1, 0, 1)) = 1/√2 for alpha1_b, alpha1 itself exact.
    sample = truth.copy()
    sample[0, -1] = 0.0
    r = alignment(sample, truth[0], spec)
    assert r["alpha1"] == pytest.approx(1.0)
    assert r["alpha1_b"] == pytest.approx(1 / np.sqrt(2))
    assert r["w1"] == pytest.approx(1.0) and r["w2"] == pytest.approx(1.0)


# --- Priors -------------------------------------------------------------------------------


def test_in_support_boundaries():
    spec = ModelSpec.create(3, 2, 1)

    def theta(w, a):
        return pack(np.asarray(w, float)[None], np.asarray(a, float)[None])

    ok_w = [[0.6, 0.8], [0.0, 0.0], [-1.0, 0.0]]  # norms 1, 0, 1: on the boundary is inside
    assert in_support(theta(ok_w, [[0.9, 0.0], [0.5, 0.0]]), spec)[0]
    assert not in_support(theta([[0.61, 0.8], [0, 0], [0, 0]], [[0.9, 0.0], [0.5, 0.0]]), spec)[0]
    # α norm beyond the bound.
    assert not in_support(theta(ok_w, [[0.9, 0.5], [0.5, 0.0]]), spec)[0]
    # Order α_1[0] > α_2[0] > 0 is strict.
    assert not in_support(theta(ok_w, [[0.5, 0.0], [0.5, 0.0]]), spec)[0]
    assert not in_support(theta(ok_w, [[0.5, 0.0], [0.9, 0.0]]), spec)[0]
    assert not in_support(theta(ok_w, [[0.5, 0.0], [0.0, 0.1]]), spec)[0]
    # A larger bound lets the first one in.
    assert in_support(theta([[2, 0], [0, 0], [0, 0]], [[0.9, 0.0], [0.5, 0.0]]), spec, bound=2)[0]


def test_one_mode_support_has_no_order_constraint():
    spec = ModelSpec.create(1, 3, 1)
    thetas = np.array([[0.1, -0.2, 0.3], [1.0, 1.0, 0.0]])
    assert in_support(thetas, spec).tolist() == [True, False]


def test_bias_bound_is_inclusive_and_configurable():
    spec = ModelSpec.create(2, 1, 1, mode_bias=True)
    base = np.array([[0.5, -0.5, 0.5, 0.0]])
    for b, inside in [(BIAS_BOUND, True), (-BIAS_BOUND, True), (BIAS_BOUND + 1e-9, False)]:
        base[0, -1] = b
        assert in_support(base, spec)[0] == inside
    base[0, -1] = 4.0
    assert in_support(base, spec, bias_bound=5.0)[0]
    assert BoundedUniformPrior(spec, bias_bound=5.0).log_prob(base)[0] == 0.0
    assert BoundedUniformPrior(spec).log_prob(base)[0] == -np.inf


@pytest.mark.parametrize("d", [1, 2, 5])
def test_uniform_ball_draws_fill_the_ball_uniformly(d):
    rng = np.random.default_rng(d)
    x = uniform_ball(rng, (20_000,), d, 2.0)
    assert x.shape == (20_000, d)
    r = np.linalg.norm(x, axis=-1)
    assert r.max() <= 2.0 + 1e-12
    # P(‖x‖ ≤ ρ) = (ρ/R)^d for the uniform law on the d-ball.
    for frac in (0.5, 0.8):
        expected = frac**d
        sd = np.sqrt(expected * (1 - expected) / r.size)
        assert abs(np.mean(r <= 2.0 * frac) - expected) < 5 * sd + 1e-9
    np.testing.assert_allclose(x.mean(axis=0), 0.0, atol=0.05)


def test_bounded_uniform_prior_log_prob_and_draws():
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3))
    prior = BoundedUniformPrior(spec)
    draws = prior.sample(np.random.default_rng(0), 500)
    assert draws.shape == (500, spec.n_params)
    np.testing.assert_array_equal(prior.log_prob(draws), np.zeros(500))
    outside = draws.copy()
    outside[:, 0] = 5.0
    assert np.all(prior.log_prob(outside) == -np.inf)
    # A 1-mode prior has no α to sort.
    one = BoundedUniformPrior(ModelSpec.create(1, 2, 1)).sample(np.random.default_rng(1), 50)
    assert one.shape == (50, 2) and np.all(np.linalg.norm(one, axis=1) <= 1.0)


def test_gaussian_prior_refuses_wrong_shapes():
    spec = ModelSpec.create(2, 2, 1)
    with pytest.raises(ValueError, match=r"mean must have shape \(6,\) and cov \(6, 6\)"):
        GaussianPrior(spec, np.zeros(5), np.eye(6))
    with pytest.raises(ValueError, match="mean must have shape"):
        GaussianPrior(spec, np.zeros(6), np.eye(5))


def test_gaussian_prior_log_prob_is_the_gaussian_inside_and_minus_inf_outside():
    spec = ModelSpec.create(2, 2, 1)
    mean = np.array([0.1, 0.0, 0.0, 0.2, 0.3, 0.0])
    cov = np.diag([0.04, 0.09, 0.01, 0.04, 0.16, 0.25])
    prior = GaussianPrior(spec, mean, cov)
    theta = np.array([[0.3, 0.3, 0.1, 0.0, 0.5, 0.1], [0.3, 0.3, 0.1, 0.0, -0.5, 0.1]])
    expected = -0.5 * np.sum((theta[0] - mean) ** 2 / np.diag(cov))
    lp = prior.log_prob(theta)
    assert lp[0] == pytest.approx(expected)
    assert lp[1] == -np.inf  # α_1[0] < 0 breaks the label order
    draws = prior.sample(np.random.default_rng(2), 300)
    assert draws.shape == (300, 6) and np.all(in_support(draws, spec))
    assert np.all(np.isfinite(prior.log_prob(draws)))


def test_gaussian_prior_far_from_the_support_fails_loudly():
    spec = ModelSpec.create(1, 2, 1)
    prior = GaussianPrior(spec, np.array([50.0, 50.0]), 1e-4 * np.eye(2))
    with pytest.raises(RuntimeError, match="almost no mass on the support"):
        prior.sample(np.random.default_rng(0), 10)


def test_gaussian_prior_from_samples_recovers_mean_and_inflated_covariance():
    spec = ModelSpec.create(1, 2, 1)
    rng = np.random.default_rng(3)
    cov = np.array([[0.02, 0.01], [0.01, 0.03]])
    samples = rng.multivariate_normal([0.2, -0.1], cov, size=20_000)
    prior = GaussianPrior.from_samples(spec, samples, inflate=2.0, jitter=0.0)
    np.testing.assert_allclose(prior.mean, [0.2, -0.1], atol=0.005)
    np.testing.assert_allclose(prior.cov, 2.0 * cov, atol=0.004)


# --- Diagnostics --------------------------------------------------------------------------


def test_weight_ess_known_values():
    assert weight_ess(np.zeros(10)) == pytest.approx(10.0)
    assert weight_ess(np.array([0.0, -np.inf, -np.inf])) == pytest.approx(1.0)
    # Weights (1, 1, 2): (4)^2 / 6.
    assert weight_ess(np.log([1.0, 1.0, 2.0])) == pytest.approx(16 / 6)
    # Invariant to a constant shift, even a huge one.
    assert weight_ess(np.log([1.0, 1.0, 2.0]) + 1e4) == pytest.approx(16 / 6)


def test_rhat_edge_cases():
    assert np.all(np.isnan(rhat(np.zeros((1, 10, 2)))))
    assert np.all(np.isnan(rhat(np.zeros((3, 1, 2)))))
    # Constant, equal chains: 1; constant chains at different values: inf.
    np.testing.assert_array_equal(rhat(np.ones((3, 10, 1))), [1.0])
    chains = np.stack([np.zeros((10, 1)), np.ones((10, 1))])
    np.testing.assert_array_equal(rhat(chains), [np.inf])


def test_rhat_known_value_by_hand():
    chains = np.array([[0.0, 2.0], [4.0, 6.0]])[:, :, None]  # m = 2, n = 2
    # Means 1, 5: B = 2 · var([1, 5], ddof=1) = 16; W = mean(2, 2) = 2;
    # var+ = (1/2)·2 + 16/2 = 9; R̂ = √(9/2).
    np.testing.assert_allclose(rhat(chains), [np.sqrt(4.5)])


def test_split_rhat_sees_a_trend_that_plain_rhat_does_not():
    n = 400
    trend = np.linspace(-3.0, 3.0, n)
    noise = np.random.default_rng(0).normal(scale=0.1, size=(4, n))
    chains = (trend + noise)[:, :, None]
    assert rhat(chains)[0] < 1.01  # all chains alike
    assert split_rhat(chains)[0] > 2.0  # first and second halves differ


def test_ess_of_independent_and_autocorrelated_draws():
    rng = np.random.default_rng(1)
    iid = rng.normal(size=(4, 2000, 1))
    assert effective_sample_size(iid)[0] == pytest.approx(8000, rel=0.15)
    # AR(1) with φ = 0.9: ESS ≈ N (1 − φ) / (1 + φ).
    phi, x = 0.9, np.zeros((4, 4000))
    e = rng.normal(size=(4, 4000))
    for t in range(1, 4000):
        x[:, t] = phi * x[:, t - 1] + e[:, t]
    expected = 16000 * (1 - phi) / (1 + phi)
    assert effective_sample_size(x[:, :, None])[0] == pytest.approx(expected, rel=0.3)
    # Very short chains report m·n.
    np.testing.assert_array_equal(effective_sample_size(np.zeros((2, 3, 4))), np.full(4, 6.0))


def test_diagnostics_as_dict_prefixes_the_extras_with_the_sampler():
    diag = Diagnostics("smc", 0.4, 120.0, 1.01, 7, 0.5, {"resamples": 3, "temperature": 1.0})
    out = diag.as_dict()
    assert out == {
        "sampler": "smc",
        "acceptance": 0.4,
        "ess": 120.0,
        "rhat": 1.01,
        "steps": 7,
        "seconds": 0.5,
        "smc_resamples": 3,
        "smc_temperature": 1.0,
    }


# --- Users --------------------------------------------------------------------------------


def test_simulated_user_refuses_an_unknown_kind():
    spec = ModelSpec.create(2, 2, 2)
    with pytest.raises(ValueError, match="'oracle' or 'noisy'"):
        SimulatedUser(np.zeros(spec.n_params), spec, "random", np.random.default_rng(0))


def test_oracle_user_is_deterministic_when_the_model_is_decisive():
    spec = ModelSpec.create(1, 1, 3)
    user = SimulatedUser(np.array([1.0]), spec, "oracle", np.random.default_rng(0))
    q = np.zeros((15, 1))
    # Option B has the larger feature at every node on the B path.
    q[1], q[2] = 0.0, 1.0
    q[5], q[6] = 1.0, 0.0
    q[13], q[14] = 0.0, 1.0
    assert user.answer(q).tolist() == [1, 0, 1]
    assert user.modes_visited == [[0, 0, 0]]


def test_mode_one_likelihood_by_hand():
    spec = ModelSpec.create(2, 1, 1)
    theta = np.array([0.0, 0.0, 1.0])  # α = 1: P(mode 1 | φ) = σ(φ)
    trajectories = np.array([[0.0], [np.log(3.0)]])
    assert mode_one_likelihood(theta, spec, trajectories) == pytest.approx((0.5 + 0.75) / 2)


def test_mode_likelihood_truths_need_two_modes():
    spec = ModelSpec.create(3, 2, 1)
    with pytest.raises(ValueError, match="k=2"):
        truth_with_mode_likelihood(spec, np.zeros((5, 2)), 0.5, np.random.default_rng(0))


def test_mode_likelihood_by_bias_refuses_an_unreachable_target():
    spec = ModelSpec.create(2, 2, 1, mode_bias=True)
    trajectories = np.random.default_rng(0).uniform(-1, 1, size=(200, 2))
    with pytest.raises(ValueError, match="no ground truth reaches"):
        truth_with_mode_likelihood(
            spec, trajectories, 0.999, np.random.default_rng(1), tries=5, bias_bound=0.5
        )


# --- Experiments --------------------------------------------------------------------------


def test_random_feature_database_shape_and_range():
    spec = ModelSpec.create(2, 3, 2)
    db = random_feature_database(50, spec, np.random.default_rng(0), low=-0.5, high=2.0)
    assert db.shape == (50, 7, 3)
    assert db.min() >= -0.5 and db.max() < 2.0


def test_make_sampler_builds_the_named_sampler_and_refuses_others():
    spec = ModelSpec.create(2, 2, 1)
    prior = BoundedUniformPrior(spec)
    rng = np.random.default_rng(0)
    assert isinstance(make_sampler("smc", prior, 48, rng), SequentialMonteCarlo)
    assert isinstance(make_sampler("mh", prior, 50, rng), MetropolisHastings)
    with pytest.raises(ValueError, match=r"sampler must be one of \('smc', 'mh'\), got 'hmc'"):
        make_sampler("hmc", prior, 50, rng)


@pytest.fixture(scope="module")
def tiny_world():
    spec = ModelSpec.create(2, 3, 2)
    feats = random_feature_database(60, spec, np.random.default_rng(5))
    config = ExperimentConfig(queries=3, truths=2, samples=60, seed=9, threads=1)
    return spec, feats, config


def test_run_truth_rows_callbacks_and_asked_queries(tiny_world):
    spec, feats, config = tiny_world
    truth = ground_truths(spec, 1, np.random.default_rng(0))[0]
    progress, finished = [], []
    rows = run_truth(
        feats,
        truth,
        spec,
        config,
        np.random.default_rng(1),
        truth_index=4,
        progress=lambda t, it, row: progress.append((t, it, row["query"])),
        finished=lambda t, post, asked: finished.append((t, post.samples.shape, list(asked))),
    )
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3]
    assert all(r["truth"] == 4 for r in rows)
    assert rows[0]["query"] == -1 and np.isnan(rows[0]["score"])
    asked = [r["query"] for r in rows[1:]]
    assert len(set(asked)) == 3 and all(0 <= q < 60 for q in asked)
    assert progress == [(4, i + 1, q) for i, q in enumerate(asked)]
    assert finished == [(4, (60, spec.n_params), asked)]
    elapsed = [r["elapsed_seconds"] for r in rows]
    assert elapsed == sorted(elapsed)
    for r in rows:
        assert {"r_w1", "r_w2", "r_alpha1", "ess", "rhat", "acceptance"} <= set(r)
        assert -1.0 <= r["r_w1"] <= 1.0


def test_run_experiment_is_reproducible_and_uses_given_truths(tiny_world):
    spec, feats, config = tiny_world
    a = run_experiment(feats, spec, config)
    b = run_experiment(feats, spec, config)
    key = ["truth", "iteration", "query", "r_w1", "r_alpha1"]
    assert [[r[k] for k in key] for r in a] == [[r[k] for k in key] for r in b]
    assert sorted({r["truth"] for r in a}) == [0, 1] and len(a) == 2 * 4
    truths = ground_truths(spec, 1, np.random.default_rng(3))
    c = run_experiment(feats, spec, config, truths=truths)
    assert len(c) == 4 and c[0]["truth"] == 0


def test_run_truth_with_the_mode_bias_reports_b(tiny_world):
    _, _, config = tiny_world
    spec = ModelSpec.create(2, 3, 2, mode_bias=True)
    feats = random_feature_database(40, spec, np.random.default_rng(6))
    truth = ground_truths(spec, 1, np.random.default_rng(7))[0]
    rows = run_truth(feats, truth, spec, config, np.random.default_rng(8))
    assert all(r["b1_true"] == pytest.approx(truth[-1]) for r in rows)
    assert all(abs(r["b1_mean"]) <= BIAS_BOUND for r in rows)


def test_noisy_user_answer_frequencies_match_the_model_for_a_general_G():
    rng = np.random.default_rng(11)
    spec = ModelSpec.create(2, 2, 1, np.array([[0.9, 0.1], [0.3, 0.7]]))
    truth = np.array([2.0, 0.0, -2.0, 0.0, 1.0, 0.0])
    q = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    user = SimulatedUser(truth, spec, "noisy", rng)
    n = 2000
    share_a = np.mean([user.answer(q)[0] == 0 for _ in range(n)])
    expected = answer_probabilities(q[None], truth[None], spec)[0, 0, 0]
    assert share_a == pytest.approx(expected, abs=5 * np.sqrt(expected * (1 - expected) / n))


def test_mode_likelihood_truth_by_rescaling_alpha_keeps_its_direction():
    """A tight tolerance forces the bisection over α's length: the result hits the target and
    its α is a rescaled draw (its first component stays positive, the label order)."""
    rng = np.random.default_rng(13)
    spec = ModelSpec.create(2, 3, 2)
    trajectories = 3.0 * (rng.exponential(size=(2000, 3)) - 1.0)
    for target in (0.45, 0.55):
        truth = truth_with_mode_likelihood(spec, trajectories, target, rng, tolerance=1e-4)
        assert mode_one_likelihood(truth, spec, trajectories) == pytest.approx(target, abs=1e-4)
        assert truth[6] > 0.0 and np.linalg.norm(truth[6:]) > 0.0


def test_oracle_user_breaks_exact_ties_at_random():
    """Identical options are a tie for the oracle: it picks each about half of the time."""
    spec = ModelSpec.create(1, 2, 1)
    user = SimulatedUser(np.array([1.0, -1.0]), spec, "oracle", np.random.default_rng(15))
    q = np.array([[0.0, 0.0], [0.3, 0.1], [0.3, 0.1]])
    answers = [int(user.answer(q)[0]) for _ in range(400)]
    assert 140 < sum(answers) < 260
    # A clear preference is never broken.
    q[2] = [0.0, 0.5]
    assert {int(user.answer(q)[0]) for _ in range(50)} == {0}
