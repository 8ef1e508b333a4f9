"""The one naming the product reports (reported_naming): aligned samples named by the label
order of their mean, with the posterior weight of that naming."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.model import ModelSpec, unpack
from app.core.naming import relabel_samples, reported_naming
from app.core.priors import BoundedUniformPrior
from app.core.users import draw_ground_truth

SPEC = ModelSpec.create(2, 3, 2)
SPEC3 = ModelSpec.create(3, 3, 2)


def _cloud(spec: ModelSpec, truth: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return truth + 0.05 * rng.standard_normal((n, spec.n_params))


def test_a_posterior_in_one_naming_is_returned_unchanged() -> None:
    rng = np.random.default_rng(0)
    truth = draw_ground_truth(SPEC, rng)
    samples = _cloud(SPEC, truth, 400, rng)
    named = reported_naming(samples, np.ones(400), SPEC)
    assert np.array_equal(named.samples, samples)
    assert named.certainty == 1.0
    assert np.allclose(named.mean(), samples.mean(axis=0))


def test_two_namings_become_one_with_the_weight_of_the_reported_one() -> None:
    rng = np.random.default_rng(1)
    truth = draw_ground_truth(SPEC, rng)
    swapped = relabel_samples(truth[None], SPEC, (1, 0))[0]
    samples = np.vstack([_cloud(SPEC, truth, 300, rng), _cloud(SPEC, swapped, 100, rng)])
    wts = np.ones(400)
    named = reported_naming(samples, wts, SPEC)
    # every sample now names its modes alike: the mean is the truth, not a blend
    assert np.allclose(named.mean(), truth, atol=0.03)
    assert np.all(named.sd() < 0.1)
    assert abs(named.certainty - 0.75) < 1e-9
    # the swapped group was renamed, the others kept as stored
    assert np.array_equal(named.samples[:300], samples[:300])
    assert np.all(named.orders[300:] == [1, 0])


def test_the_modes_are_named_by_the_label_order_of_the_aligned_mean() -> None:
    rng = np.random.default_rng(2)
    truth = draw_ground_truth(SPEC, rng)  # α_1[0] > 0: the label order
    swapped = relabel_samples(truth[None], SPEC, (1, 0))[0]  # α_1[0] < 0
    # most of the weight on the swapped naming: it is renamed back to the label order
    samples = np.vstack([_cloud(SPEC, swapped, 300, rng), _cloud(SPEC, truth, 100, rng)])
    named = reported_naming(samples, np.ones(400), SPEC)
    _, alpha = unpack(named.mean()[None], 2, 3)
    assert alpha[0, 0, 0] > 0
    assert np.allclose(named.mean(), truth, atol=0.03)
    assert abs(named.certainty - 0.25) < 1e-9


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), share=st.floats(0.05, 0.95))
def test_renaming_leaves_every_sample_as_probable_and_three_modes_work(
    seed: int, share: float
) -> None:
    rng = np.random.default_rng(seed)
    truth = draw_ground_truth(SPEC3, rng)
    other = relabel_samples(truth[None], SPEC3, (2, 0, 1))[0]
    n = int(round(400 * share))
    samples = np.vstack([_cloud(SPEC3, truth, n, rng), _cloud(SPEC3, other, 400 - n, rng)])
    named = reported_naming(samples, np.ones(400), SPEC3)
    spread = named.sd().max()
    assert spread < 0.15  # one naming: no blend of two namings
    assert 0.0 <= named.certainty <= 1.0
    # each named sample is a relabelling of its stored sample (the same multiset of w_j)
    w_raw = np.sort(unpack(samples, 3, 3)[0][:, :, 0], axis=1)
    w_new = np.sort(unpack(named.samples, 3, 3)[0][:, :, 0], axis=1)
    assert np.allclose(w_raw, w_new)


def test_one_mode_is_its_own_naming() -> None:
    spec = ModelSpec.create(1, 3, 2)
    samples = BoundedUniformPrior(spec).sample(np.random.default_rng(3), 50)
    named = reported_naming(samples, np.ones(50), spec)
    assert named.certainty == 1.0 and np.array_equal(named.samples, samples)
