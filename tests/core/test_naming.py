"""The naming of the modes (app/core/naming.py): relabelling keeps every probability, and how
open the naming is and what one query can say about it (naming_groups, naming_information),
against a brute-force sum."""

import math

import numpy as np
import pytest

from app.core.model import ModelSpec, answer_probabilities, pack, transition_prior
from app.core.naming import naming_groups, naming_information, relabel, relabel_samples
from app.experiments.truths import diagnose_truth

SPEC = ModelSpec.create(2, 3, 2)
W = np.array([[3.0, 0.0, 0.5], [0.0, 3.0, -0.5]])


def truth_with(a0: float) -> np.ndarray:
    """A k = 2 truth whose label order α₁[0] > 0 names the modes with strength a0."""
    return pack(W[None], np.array([[[a0, 0.8, 0.0]]]))[0]


def mirror(theta: np.ndarray) -> np.ndarray:
    """The other naming under the label order: α₁[0]'s sign flipped, the modes renamed back."""
    flipped = theta.copy()
    flipped[2 * 3] *= -1.0  # α₁[0] follows w₁ and w₂ (3 features each)
    return relabel(flipped, SPEC, (1, 0))


def around(theta, n, seed, sd=0.05):
    rng = np.random.default_rng(seed)
    return theta + sd * rng.standard_normal((n, theta.size))


@pytest.fixture(scope="module")
def database():
    return np.random.default_rng(0).uniform(-1, 1, size=(300, 7, 3))


def brute_force(samples, weights, groups, features):
    """I(answer; group) per query, summed answer by answer with math.log."""
    P = answer_probabilities(features, samples, SPEC)  # (N, M, A)
    wts = weights / weights.sum()
    out = []
    for n in range(features.shape[0]):
        info = 0.0
        for g in np.unique(groups):
            pi_g = wts[groups == g].sum()
            for a in range(P.shape[2]):
                p_ag = float(wts[groups == g] @ P[n, groups == g, a]) / pi_g
                p_a = float(wts @ P[n, :, a])
                if p_ag > 0:
                    info += pi_g * p_ag * math.log(p_ag / p_a)
        out.append(info)
    return np.array(out)


def test_two_namings_of_the_same_modes_cannot_be_told_apart(database):
    # Every sample beside its exact relabelling: the model's probabilities are the same for
    # both, so no query says anything about which naming holds, and both are equally likely.
    base = around(truth_with(1.0), 200, seed=1)
    samples = np.vstack([base, relabel_samples(base, SPEC, (1, 0))])
    for exact in (True, False):
        info = naming_information(samples, np.ones(400), SPEC, database, exact=exact)
        assert info.entropy == pytest.approx(math.log(2), abs=1e-12)
        assert info.shares == pytest.approx([0.5, 0.5])
        assert info.best == 0.0 and info.queries_at_best_rate == math.inf


def test_information_about_the_naming_matches_a_brute_force_sum(database):
    truth = truth_with(0.6)
    samples = np.vstack([around(truth, 120, seed=2), around(mirror(truth), 80, seed=3)])
    weights = np.random.default_rng(4).uniform(0.5, 1.5, 200)
    groups = naming_groups(samples, weights, SPEC)
    assert set(groups[:120]) == {int(groups[0])} and set(groups[120:]) == {1 - int(groups[0])}
    expected = brute_force(samples, weights, groups, database)
    info = naming_information(samples, weights, SPEC, database, exact=True)
    assert info.best == pytest.approx(expected.max(), rel=1e-9)
    assert info.median == pytest.approx(float(np.median(expected)), rel=1e-9)
    fused = naming_information(samples, weights, SPEC, database)  # float32, the default
    assert fused.best == pytest.approx(expected.max(), abs=1e-4)
    assert fused.median == pytest.approx(float(np.median(expected)), abs=1e-4)
    every_third = naming_information(samples, weights, SPEC, database, max_queries=100, exact=True)
    assert every_third.best == pytest.approx(expected[::3].max(), rel=1e-9)
    share = weights[:120].sum() / weights.sum()
    assert info.entropy == pytest.approx(
        -(share * math.log(share)) - (1 - share) * math.log(1 - share)
    )
    assert info.queries_at_best_rate == pytest.approx(info.entropy / info.best)


def test_a_weak_label_order_leaves_every_query_nearly_uninformative(database):
    # The smaller the truth's α₁[0], the less its two namings differ on any query.
    def best(a0):
        truth = truth_with(a0)
        samples = np.vstack(
            [around(truth, 150, seed=5, sd=0.0), around(mirror(truth), 150, 6, 0.0)]
        )
        return naming_information(samples, np.ones(300), SPEC, database, exact=True).best

    strong, weak = best(1.5), best(0.05)
    assert 0 < weak < strong / 20
    assert best(0.0) < 1e-12  # α₁[0] = 0: the mirror is the same hypothesis renamed


def test_one_naming_leaves_nothing_open(database):
    samples = around(truth_with(1.0), 300, seed=7)
    info = naming_information(samples, np.ones(300), SPEC, database)
    assert info.entropy == 0.0 and info.best == 0.0 and info.queries_at_best_rate == 0.0
    assert info.shares == [1.0, 0.0]


def test_the_diagnosis_carries_the_naming_for_two_modes_only(database):
    truth = truth_with(0.05)
    mixed = np.vstack([around(truth, 150, seed=8), around(mirror(truth), 150, seed=9)])
    diag = diagnose_truth(mixed, np.ones(300), truth, SPEC, database)
    assert diag.naming is not None and diag.naming.entropy > 0.6
    assert diag.naming.queries_at_best_rate > 10
    single = ModelSpec.create(1, 3, 2)
    one = pack(W[:1][None], np.zeros((1, 0, 3)))[0]
    assert (
        diagnose_truth(around(one, 50, seed=10), np.ones(50), one, single, database).naming is None
    )


def test_small_but_real_information_survives_the_float32_rounding_floor(database):
    # α₁[0] = 0.04: the best query tells ~2e-4 nats, 20x the float32 floor; the fused kernel
    # must report it (not round it to 0) and agree with the float64 recursion.
    truth = truth_with(0.04)
    samples = np.vstack([around(truth, 150, seed=5, sd=0.0), around(mirror(truth), 150, 6, 0.0)])
    exact = naming_information(samples, np.ones(300), SPEC, database, exact=True)
    fused = naming_information(samples, np.ones(300), SPEC, database)
    assert 1e-4 < exact.best < 1e-3
    assert fused.best == pytest.approx(exact.best, abs=3e-6)
    assert fused.median == pytest.approx(exact.median, abs=3e-6) and fused.median > 0


# --- Relabelling ---------------------------------------------------------------------------


def test_relabel_identity_and_inverse():
    rng = np.random.default_rng(4)
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3), mode_bias=True)
    theta = rng.normal(size=spec.n_params)
    np.testing.assert_allclose(relabel(theta, spec, (0, 1, 2)), theta)
    order = (2, 0, 1)
    inverse = tuple(int(i) for i in np.argsort(order))
    there = relabel(theta, spec, order)
    np.testing.assert_allclose(relabel(there, spec, inverse), theta, atol=1e-12)
    # Mode j of the result is mode order[j]: w moves with it.
    np.testing.assert_allclose(there[:2], theta[4:6])


@pytest.mark.parametrize("bias", [False, True])
def test_relabelling_keeps_every_probability(bias):
    rng = np.random.default_rng(3)
    spec = ModelSpec.create(3, 2, 2, rng.dirichlet(np.ones(3), size=3), mode_bias=bias)
    theta = rng.normal(size=spec.n_params)
    q = rng.normal(size=(4, 7, 2))
    for order in [(1, 0, 2), (2, 0, 1), (0, 1, 2)]:
        np.testing.assert_allclose(
            answer_probabilities(q, relabel(theta, spec, order)[None], _permuted(spec, order)),
            answer_probabilities(q, theta[None], spec),
            rtol=1e-10,
        )


def _permuted(spec, order):
    """The same model with its modes renamed: G and π permuted alike."""
    idx = list(order)
    return ModelSpec.create(
        spec.modes,
        spec.features,
        spec.subqueries,
        spec.G[np.ix_(idx, idx)],
        spec.initial[idx],
        spec.mode_bias,
    )


def test_relabel_samples_is_relabel_row_by_row():
    rng = np.random.default_rng(8)
    spec = ModelSpec.create(3, 2, 2, mode_bias=True)
    theta = rng.normal(size=(5, spec.n_params))
    for order in [(1, 0, 2), (2, 0, 1)]:
        rows = np.array([relabel(t, spec, order) for t in theta])
        np.testing.assert_array_equal(relabel_samples(theta, spec, order), rows)
