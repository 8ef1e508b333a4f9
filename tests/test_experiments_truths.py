"""The learning-failure diagnosis (app/experiments/truths.py) on constructed posteriors."""

import numpy as np
import pytest

from app.core.model import ModelSpec, pack
from app.core.naming import align_naming, relabel, relabel_samples
from app.core.priors import BoundedUniformPrior
from app.experiments.truths import DiagnosisThresholds, diagnose_truth

SPEC = ModelSpec.create(2, 3, 2)
W = np.array([[3.0, 0.0, 0.5], [0.0, 3.0, -0.5]])
ALPHA = np.array([[1.0, 0.8, 0.0]])
TRUTH = pack(W[None], ALPHA[None])[0]


@pytest.fixture(scope="module")
def database():
    return np.random.default_rng(0).uniform(-1, 1, size=(2000, 7, 3))


def around(theta, n=400, sd=0.03, seed=1):
    """Posterior samples near theta scaled into the unit balls."""
    rng = np.random.default_rng(seed)
    scaled = theta / np.abs(theta).max() * 0.5
    return scaled + sd * rng.standard_normal((n, theta.size))


def diagnose(samples, truth=TRUTH, spec=SPEC, features=None, **kw):
    return diagnose_truth(samples, np.ones(len(samples)), truth, spec, features, **kw)


def test_a_well_learned_truth_has_no_finding(database):
    diag = diagnose(around(TRUTH), features=database)
    assert diag.findings == [] and diag.verdict == "none"
    assert diag.r["w1"] > 0.95 and diag.relabelling == (0, 1)
    assert diag.truth_disagreement > 0.2 and min(diag.truth_mode_share) > 0.2


def test_label_switching_is_found(database):
    swapped = relabel(TRUTH, SPEC, (1, 0))
    diag = diagnose(around(swapped), features=database)
    assert diag.verdict == "label switching"
    assert diag.relabelling == (1, 0) and diag.r_relabelled["w1"] > 0.95 > 0.2 > diag.r["w1"]
    # A posterior that mixes both labellings: means alike, samples not.
    mixed = np.vstack([around(TRUTH), around(swapped)])
    assert "label switching" in diagnose(mixed, features=database).findings


def test_mode_collapse_is_found(database):
    collapsed = TRUTH.copy()
    collapsed[3:6] = collapsed[0:3]  # both modes learned as w1*
    diag = diagnose(around(collapsed), features=database)
    assert diag.verdict == "mode collapse" and diag.posterior_cos_w > 0.95


def test_alpha_stuck_at_the_prior_is_found(database):
    samples = around(TRUTH, n=2000)
    samples[:, 6:] = BoundedUniformPrior(SPEC).sample(np.random.default_rng(5), 2000)[:, 6:]
    diag = diagnose(samples, features=database)
    assert diag.findings == ["alpha at prior"] and diag.alpha_spread > 0.9


def test_unidentifiable_truths_are_reported_as_such(database):
    alike = TRUTH.copy()
    alike[3:6] = alike[0:3] * 1.05 + 0.01  # two modes with the same preferences
    diag = diagnose(around(alike), truth=alike, features=database)
    assert diag.verdict == "unidentifiable" and diag.truth_cos_w > 0.99
    # A mode that is never in use: the mode bias keeps the user in mode 1.
    spec = ModelSpec.create(2, 3, 2, mode_bias=True)
    one_mode = pack(W[None], ALPHA[None], [[8.0]])[0]
    diag = diagnose(around(one_mode), truth=one_mode, spec=spec, features=database)
    assert diag.verdict == "unidentifiable" and diag.truth_mode_share[1] < 0.01
    noisy = diagnose(around(one_mode), truth=one_mode, spec=spec, features=database, user="noisy")
    assert noisy.truth_mode_share[1] < 0.05 and noisy.verdict == "unidentifiable"


@pytest.mark.parametrize("user", ["oracle", "noisy"])
def test_a_weak_label_order_is_found(database, user):
    # α_1[0] (all that names the modes) tiny next to the rest of α_1: flipping its sign hardly
    # changes which mode follows a trajectory, so the answers hardly say which mode is mode 1.
    weak = pack(W[None], np.array([[[0.02, 0.8, 0.0]]]))[0]
    swapped = relabel(weak, SPEC, (1, 0))
    diag = diagnose(around(swapped), truth=weak, features=database, user=user)
    assert diag.truth_label_gap < 0.05
    assert diag.findings[:2] == ["label switching", "weak label order"]
    strong = diagnose(around(swapped), features=database, user=user)  # TRUTH: α_1[0] = 1
    assert strong.truth_label_gap > 0.2 and "weak label order" not in strong.findings
    # The gap is the share of transitions whose more probable mode the sign flip changes.
    phi = database[:, :3].reshape(-1, 3)
    u = phi @ np.array([0.02, 0.8, 0.0])
    flipped = phi @ np.array([-0.02, 0.8, 0.0])
    if user == "oracle":
        assert diag.truth_label_gap == pytest.approx(np.mean((u > 0) != (flipped > 0)))


def test_the_label_gap_is_for_two_modes_only(database):
    rng = np.random.default_rng(4)
    spec = ModelSpec.create(3, 3, 2)
    truth = pack(rng.normal(size=(1, 3, 3)), np.array([[[0.01, 1, 0], [0.005, -1, 0]]]))[0]
    diag = diagnose(around(truth), truth=truth, spec=spec, features=database)
    assert diag.truth_label_gap == float("inf") and "weak label order" not in diag.findings


def test_a_posterior_holding_both_namings_is_learned_up_to_naming(database):
    # A weak label order: the posterior holds the truth and its mirror image with the modes
    # renamed about half and half, so r (eq. 12) is ~0.5 for w and ~0 for α, but every sample
    # is one of the two namings of the right modes.
    weak = pack(W[None], np.array([[[0.02, 0.8, 0.0]]]))[0]
    swapped = relabel(weak, SPEC, (1, 0))
    mixed = np.vstack([around(weak, n=220, seed=2), around(swapped, n=180, seed=3)])
    diag = diagnose(mixed, truth=weak, features=database)
    assert 0.3 < diag.r["w1"] < 0.7 and abs(diag.r["alpha1"]) < 0.4
    assert min(diag.r_up_to_naming.values()) > 0.95
    assert "learned up to naming" in diag.findings and "label switching" in diag.findings
    # Aligned, every sample has one naming: that of the sample it starts from (the heaviest).
    centre = {
        "weak": weak / np.abs(weak).max() * 0.5,
        "swapped": swapped / np.abs(swapped).max() * 0.5,
    }
    for first, naming, renamed in ((0, "weak", 180), (300, "swapped", 220)):
        wts = np.ones(len(mixed))
        wts[first] = 5.0
        aligned = align_naming(mixed, wts, SPEC)
        other = "swapped" if naming == "weak" else "weak"
        dist = {n: np.linalg.norm(aligned - c, axis=1) for n, c in centre.items()}
        assert np.all(dist[naming] < dist[other])
        changed = np.linalg.norm(aligned - mixed, axis=1) > 1e-12
        assert changed.sum() == renamed
        np.testing.assert_allclose(relabel_samples(aligned[changed], SPEC, (1, 0)), mixed[changed])


def test_naming_does_not_rescue_a_posterior_that_missed_the_modes(database):
    # Modes learned wrong (here: both near the prior's centre with random directions):
    # aligning the naming cannot make them right.
    rng = np.random.default_rng(7)
    wrong = rng.normal(size=(400, SPEC.n_params)) * 0.3
    diag = diagnose(wrong, features=database)
    assert max(diag.r_up_to_naming[c] for c in ("w1", "w2")) < 0.5
    assert "learned up to naming" not in diag.findings
    # A well-learned truth keeps its r: one naming already.
    good = diagnose(around(TRUTH), features=database)
    assert good.r_up_to_naming == pytest.approx(good.r, abs=1e-12)


def test_three_modes_in_several_namings_are_aligned_to_one(database):
    # k = 3 with the mode bias: a posterior holding three namings of the same modes (thirds).
    spec = ModelSpec.create(3, 3, 2, mode_bias=True)
    rng = np.random.default_rng(9)
    truth = pack(rng.normal(size=(1, 3, 3)), rng.normal(size=(1, 2, 3)), [[0.5, -0.3]])[0]
    parts = [
        around(relabel(truth, spec, order), n=150, sd=0.02, seed=i)
        for i, order in enumerate([(0, 1, 2), (2, 0, 1), (1, 2, 0)])
    ]
    mixed = np.vstack(parts)
    aligned = align_naming(mixed, np.ones(len(mixed)), spec)
    # one naming: every aligned sample is near the first aligned one (samples sd 0.02)
    assert np.max(np.linalg.norm(aligned - aligned[0], axis=1)) < 0.5
    # the renaming is a relabelling of each sample (the model's probabilities unchanged)
    for x, y in zip(aligned[::37], mixed[::37], strict=True):
        assert any(
            np.allclose(relabel(y, spec, order), x)
            for order in [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
        )
    diag = diagnose(mixed, truth=truth, spec=spec, features=database)
    assert min(diag.r_up_to_naming.values()) > 0.9  # noise sd 0.02 on a short w3: 0.94
    assert max(diag.r[c] for c in ("w1", "w2", "w3")) < 0.75  # as learned: the namings mixed


def test_diagnosis_of_a_one_mode_truth_has_no_findings():
    rng = np.random.default_rng(14)
    spec = ModelSpec.create(1, 3, 2)
    truth = np.array([0.6, -0.3, 0.2])
    samples = truth + 0.01 * rng.normal(size=(200, 3))
    feats = rng.uniform(-1, 1, size=(300, 7, 3))
    diag = diagnose_truth(samples, np.ones(200), truth, spec, feats)
    assert diag.findings == [] and diag.verdict == "none"
    assert diag.alpha_spread == 0.0  # no α to spread
    assert diag.r["w1"] == pytest.approx(1.0, abs=1e-3)
    assert diag.relabelling == (0,)
    assert diag.truth_mode_share == [1.0]


def test_diagnosis_measures_of_the_truth_by_brute_force_and_custom_thresholds():
    rng = np.random.default_rng(16)
    spec = ModelSpec.create(2, 2, 2)
    w = np.array([[1.0, 0.2], [0.3, 1.0]])
    truth = pack(w[None], np.array([[[0.8, 0.1]]]))[0]
    feats = rng.uniform(-1, 1, size=(100, 7, 2))
    samples = truth * 0.5 + 0.02 * rng.normal(size=(300, 6))
    diag = diagnose_truth(samples, np.ones(300), truth, spec, feats, max_queries=10)
    used = feats[::10]  # every 10th query of 100 when at most 10 are used
    disagree = np.mean(
        [
            (w[0] @ (q[2 * n + 1] - q[2 * n + 2]) > 0) != (w[1] @ (q[2 * n + 1] - q[2 * n + 2]) > 0)
            for q in used
            for n in range(3)
        ]
    )
    assert diag.truth_disagreement == pytest.approx(disagree)
    cos = w[0] @ w[1] / (np.linalg.norm(w[0]) * np.linalg.norm(w[1]))
    assert diag.truth_cos_w == pytest.approx(cos)
    assert sum(diag.truth_mode_share) == pytest.approx(1.0)
    assert "unidentifiable" not in diag.findings
    # Stricter thresholds call the same modes alike.
    strict = DiagnosisThresholds(same_modes_cos=cos - 0.01)
    again = diagnose_truth(
        samples, np.ones(300), truth, spec, feats, max_queries=10, thresholds=strict
    )
    assert again.verdict == "unidentifiable"
