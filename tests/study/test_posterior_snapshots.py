"""The posterior of a participant without a database: its snapshot layout and its replay.

``learning.snapshots`` is the one module that knows how a ``PosteriorSnapshot`` is stored;
``learning.posterior`` rebuilds or continues a participant's sampler from it. These tests hold
the round trips exact (a stored sampler continues bit for bit, through the JSON a database
column holds) and the stored values usable by every reader (finite JSON, normalised weights).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.core.convergence import Diagnostics
from app.core.model import unpack
from app.core.naming import relabel_samples
from app.core.priors import BoundedUniformPrior, GaussianPrior
from app.core.samplers import Posterior
from app.core.users import draw_ground_truth
from app.driving.querydb import QueryDatabase
from app.study import seeds
from app.study.config import StudyConfig
from app.study.learning import SNAPSHOT_COLUMNS, SnapshotRow, snapshots
from app.study.learning import posterior as post
from app.study.models import PosteriorSnapshot

M = 40  # posterior samples: a multiple of the SMC's four populations


@pytest.fixture(scope="module")
def world(query_db_path):  # noqa: ANN001, ANN201
    """The model spec and query database of a default study (k = 2, s = 2, d = 5)."""
    config = StudyConfig(query_db=str(query_db_path), samples=M)
    return config.model_spec(), QueryDatabase.load(query_db_path)


def answered(*pairs: tuple[int, str]) -> list[post.AnsweredQuery]:
    """Answered queries from (database index, "AB"-string of choices)."""
    return [post.AnsweredQuery(q, list(choices)) for q, choices in pairs]


ANSWERS = answered((5, "AB"), (17, "BB"), (42, "AA"))
# eight answers: the fifth makes the SMC resample and move (its RNG is used)
LONG = ANSWERS + answered((60, "BB"), (61, "BA"), (70, "BA"), (80, "AB"), (90, "AB"))
_SPEC = StudyConfig().model_spec()


# --- snapshots: encode and decode ------------------------------------------------------------


def test_an_encoded_snapshot_gives_back_its_samples_and_weights(world) -> None:  # noqa: ANN001
    spec, db = world
    smc, posterior = post.recompute(spec, db, 7, M, ANSWERS[:2])
    row = snapshots.encode(smc, posterior, 2)
    assert (row.iteration, row.n_samples, row.n_params) == (2, M, spec.n_params)
    samples, weights = snapshots.samples_of(row)
    assert samples.dtype == np.float32 and samples.shape == (M, spec.n_params)
    np.testing.assert_array_equal(samples, posterior.samples.astype(np.float32))
    np.testing.assert_array_equal(weights, posterior.weights)
    assert math.isclose(float(weights.sum()), 1.0, rel_tol=1e-12)
    assert row.state["seen"] == 2 and row.seconds >= 0


def test_samples_of_reads_a_row_a_stored_snapshot_and_a_mapping_alike(world) -> None:  # noqa: ANN001
    spec, db = world
    row = snapshots.encode(*post.recompute(spec, db, 3, M, ANSWERS[:1]), 1)
    stored = PosteriorSnapshot(participant_id="p", **row.columns())
    mapping = row.columns()
    expected = snapshots.samples_of(row)
    for each in (stored, mapping):
        samples, weights = snapshots.samples_of(each)
        np.testing.assert_array_equal(samples, expected[0])
        np.testing.assert_array_equal(weights, expected[1])
    np.testing.assert_array_equal(
        snapshots.named(stored, world[0]).samples, snapshots.named(row, world[0]).samples
    )


def test_row_of_copies_every_column_and_none_stays_none(world) -> None:  # noqa: ANN001
    spec, db = world
    row = snapshots.encode(*post.recompute(spec, db, 1, M, []), 0)
    stored = PosteriorSnapshot(participant_id="p", **row.columns())
    copy = snapshots.row_of(stored)
    assert isinstance(copy, SnapshotRow) and copy == row
    assert set(row.columns()) == set(SNAPSHOT_COLUMNS)
    assert snapshots.row_of(None) is None


def test_the_prior_snapshot_has_json_safe_diagnostics(world) -> None:  # noqa: ANN001
    spec, db = world
    row = snapshots.encode(*post.recompute(spec, db, 1, M, []), 0)
    assert row.diagnostics["acceptance"] is None  # no move was proposed: NaN is stored as null
    json.dumps(row.diagnostics, allow_nan=False)  # a JSON column takes it on every backend
    json.dumps(row.state, allow_nan=False)


def test_non_finite_diagnostics_are_stored_as_null_at_any_depth(world) -> None:  # noqa: ANN001
    spec, db = world
    smc, posterior = post.recompute(spec, db, 1, M, ANSWERS[:1])
    diagnostics = Diagnostics(
        sampler="smc",
        acceptance=0.4,
        ess=float("inf"),
        rhat=float("nan"),
        steps=3,
        seconds=0.25,
        extra={"scale": float("-inf"), "unique": 12},
    )
    odd = Posterior(posterior.samples, posterior.weights, diagnostics)
    row = snapshots.encode(smc, odd, 1)
    assert row.diagnostics["ess"] is None and row.diagnostics["rhat"] is None
    assert row.diagnostics["acceptance"] == 0.4 and row.diagnostics["steps"] == 3
    assert row.diagnostics["smc_scale"] is None and row.diagnostics["smc_unique"] == 12
    assert row.seconds == 0.25
    json.dumps(row.diagnostics, allow_nan=False)


def test_decode_state_gives_back_the_samplers_state(world) -> None:  # noqa: ANN001
    spec, db = world
    smc, posterior = post.recompute(spec, db, 11, M, ANSWERS[:2])
    state = snapshots.decode_state(snapshots.encode(smc, posterior, 2))
    original = smc.get_state()
    for name in ("particles", "log_w", "loglik"):
        np.testing.assert_array_equal(state[name], original[name])
        assert state[name].dtype == np.float64
    assert state["scale"] == original["scale"] and state["seen"] == 2
    assert state["rng"] == original["rng"]


def test_a_sampler_stored_as_json_continues_bit_for_bit(world) -> None:  # noqa: ANN001
    """The database keeps ``state`` as JSON (the RNG state has 128-bit integers): a sampler
    restored from it after a round trip through JSON continues exactly as one never stored."""
    spec, db = world
    smc, posterior = post.recompute(spec, db, 21, M, LONG[:4])
    row = snapshots.encode(smc, posterior, 4)
    row.state = json.loads(json.dumps(row.state))
    stored = PosteriorSnapshot(participant_id="p", **row.columns())
    _, continued = post.advance(spec, db, snapshots.decode_state(stored), LONG)
    _, straight = post.recompute(spec, db, 21, M, LONG)
    assert continued.diagnostics.steps > 0  # moves drew from the restored RNG
    np.testing.assert_array_equal(continued.samples, straight.samples)
    np.testing.assert_array_equal(continued.weights, straight.weights)


@settings(max_examples=30, deadline=None)
@given(
    samples=hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 12), st.integers(1, 9)),
        elements=st.floats(-1e3, 1e3, allow_nan=False, width=32),
    ),
    data=st.data(),
)
def test_encoding_keeps_any_samples_and_weights_exactly(samples, data) -> None:  # noqa: ANN001
    """Whatever the posterior, its stored bytes decode to float32 samples and float64 weights
    of its shape."""
    m = samples.shape[0]
    raw = data.draw(hnp.arrays(np.float64, m, elements=st.floats(0.01, 10.0)))
    weights = raw / raw.sum()
    diag = Diagnostics("smc", 0.5, 1.0, 1.0, 1, 0.0, {})
    smc = post.new_sampler(_SPEC, 0, 4)
    row = snapshots.encode(smc, Posterior(samples, weights, diag), 4)
    got_samples, got_weights = snapshots.samples_of(row)
    assert got_samples.shape == samples.shape and (row.n_samples, row.n_params) == samples.shape
    np.testing.assert_array_equal(got_samples, samples.astype("<f4"))
    np.testing.assert_array_equal(got_weights, weights)


# --- posterior: seeds, priors, recomputation -------------------------------------------------


def test_each_seed_purpose_and_index_has_its_own_reproducible_stream() -> None:
    def draw(*key: int) -> list[float]:
        return seeds.participant_rng(*key).random(4).tolist()

    assert draw(5, seeds.PURPOSE_SELECT, 3) == draw(5, seeds.PURPOSE_SELECT, 3)
    streams = [
        draw(5, seeds.PURPOSE_SELECT, 3),
        draw(6, seeds.PURPOSE_SELECT, 3),
        draw(5, seeds.PURPOSE_SIDE, 3),
        draw(5, seeds.PURPOSE_SELECT, 4),
        draw(5, seeds.PURPOSE_SAMPLER),
    ]
    assert len({tuple(s) for s in streams}) == len(streams)
    purposes = [
        seeds.PURPOSE_SAMPLER,
        seeds.PURPOSE_SELECT,
        seeds.PURPOSE_SIDE,
        seeds.PURPOSE_RATING,
        seeds.PURPOSE_PRACTICE,
        seeds.PURPOSE_CONDITION,
        seeds.PURPOSE_PRIOR,
    ]
    assert len({tuple(draw(5, p)) for p in purposes}) == 7  # no two purposes share a stream


def test_answer_data_codes_a_as_0_and_b_as_1_on_the_databases_features(world) -> None:  # noqa: ANN001
    spec, db = world
    data = post.answer_data(spec, db, ANSWERS)
    assert len(data) == 3
    np.testing.assert_array_equal(data.answers, [[0, 1], [1, 1], [0, 0]])
    # the first sub-query's parent is the query's root segment q0 (node 0)
    np.testing.assert_array_equal(data.parent[:, 0], db.features[[5, 17, 42], 0])
    assert len(post.answer_data(spec, db, [])) == 0


def test_answer_data_refuses_a_choice_that_is_not_a_or_b(world) -> None:  # noqa: ANN001
    spec, db = world
    with pytest.raises(ValueError):
        post.answer_data(spec, db, answered((5, "AC")))
    with pytest.raises(ValueError, match="expected features"):
        post.answer_data(spec, db, answered((5, "ABA")))  # three choices for s = 2


def test_the_study_prior_is_the_papers_unless_a_gaussian_is_given() -> None:
    spec = _SPEC
    assert isinstance(post.study_prior(spec, None), BoundedUniformPrior)
    assert isinstance(post.study_prior(spec, {}), BoundedUniformPrior)
    P = spec.n_params
    gaussian = {"mean": [0.1] * P, "cov": (np.eye(P) * 0.05).tolist()}
    prior = post.study_prior(spec, gaussian)
    assert isinstance(prior, GaussianPrior)
    np.testing.assert_array_equal(prior.mean, np.full(P, 0.1))
    with pytest.raises(ValueError, match="mean must have shape"):
        post.study_prior(spec, {"mean": [0.0] * (P - 1), "cov": np.eye(P).tolist()})


def test_the_study_prior_takes_the_studys_norm_bound() -> None:
    """``prior_bound`` reaches both priors: draws fill the B-ball, and B = 1 is the default."""
    spec, P = _SPEC, _SPEC.n_params
    assert post.study_prior(spec, None).bound == 1.0
    wide = post.study_prior(spec, None, 5)
    draws = wide.sample(np.random.default_rng(0), 2000)
    norms = np.linalg.norm(draws[:, : spec.features], axis=1)
    assert norms.max() <= 5.0 and norms.max() > 4.5
    gaussian = {"mean": [0.0] * P, "cov": (np.eye(P) * 4.0).tolist()}
    g = post.study_prior(spec, gaussian, 5)
    assert isinstance(g, GaussianPrior) and g.bound == 5
    assert np.linalg.norm(g.sample(np.random.default_rng(1), 500)[:, :2], axis=1).max() > 1.0


def test_every_participant_starts_from_the_same_prior_sample_with_their_own_rng() -> None:
    a, b = post.new_sampler(_SPEC, 1, M), post.new_sampler(_SPEC, 2, M)
    np.testing.assert_array_equal(a.particles, b.particles)  # the shared prior sample
    assert a.rng.bit_generator.state != b.rng.bit_generator.state
    again = post.new_sampler(_SPEC, 1, M)
    assert again.rng.bit_generator.state == a.rng.bit_generator.state
    other_size = post.new_sampler(_SPEC, 1, 2 * M)
    assert other_size.particles.shape == (2 * M, _SPEC.n_params)


def test_recompute_without_answers_is_the_prior_sample_equally_weighted(world) -> None:  # noqa: ANN001
    spec, db = world
    smc, posterior = post.recompute(spec, db, 9, M, [])
    prior = post.new_sampler(spec, 9, M)
    np.testing.assert_array_equal(posterior.samples, prior.particles)
    np.testing.assert_allclose(posterior.weights, np.full(M, 1 / M))
    assert smc.seen == 0


def test_recompute_equals_the_live_session_fed_one_query_at_a_time(world) -> None:  # noqa: ANN001
    spec, db = world
    live = post.new_sampler(spec, 13, M)
    for n in range(1, len(LONG) + 1):
        posterior = live.update(post.answer_data(spec, db, LONG[:n]))
    _, rebuilt = post.recompute(spec, db, 13, M, LONG)
    np.testing.assert_array_equal(rebuilt.samples, posterior.samples)
    np.testing.assert_array_equal(rebuilt.weights, posterior.weights)
    _, other_seed = post.recompute(spec, db, 14, M, LONG)  # the moves follow the seed
    assert not np.array_equal(other_seed.samples, posterior.samples)


def test_answers_move_the_posterior_away_from_the_prior(world) -> None:  # noqa: ANN001
    spec, db = world
    _, prior = post.recompute(spec, db, 4, M, [])
    _, after = post.recompute(spec, db, 4, M, ANSWERS)
    assert not np.allclose(prior.mean(), after.mean())
    assert np.all(np.abs(after.samples) <= 1.0 + 1e-9)  # the paper's bounded support


def test_advance_refuses_data_shorter_than_what_the_sampler_saw(world) -> None:  # noqa: ANN001
    spec, db = world
    smc, posterior = post.recompute(spec, db, 2, M, ANSWERS)
    state = snapshots.decode_state(snapshots.encode(smc, posterior, 3))
    with pytest.raises(ValueError, match="only grow"):
        post.advance(spec, db, state, ANSWERS[:1])


def test_mean_reward_weights_are_the_posterior_mean_of_each_modes_w(world) -> None:  # noqa: ANN001
    """ŵ_j is the posterior mean of w_j of the samples in the reported naming: for a
    posterior in one naming the plain weighted mean, as before issue 29."""
    spec, _ = world
    rng = np.random.default_rng(8)
    truth = draw_ground_truth(spec, rng)
    samples = truth + 0.02 * rng.standard_normal((M, spec.n_params))
    raw = rng.uniform(0.5, 1.5, M)
    row = _stored(samples, raw / raw.sum())
    w_hat = post.mean_reward_weights(spec, row)
    assert w_hat.shape == (spec.modes, spec.features)
    stored, weights = snapshots.samples_of(row)
    w, _ = unpack(stored.astype(float), spec.modes, spec.features)
    np.testing.assert_allclose(w_hat, np.einsum("m,mkd->kd", weights, w), rtol=1e-12)
    assert snapshots.named(row, spec).certainty == 1.0


def _stored(samples: np.ndarray, weights: np.ndarray) -> SnapshotRow:
    """The snapshot row of a posterior of these samples and weights."""
    diag = Diagnostics("smc", 0.5, 1.0, 1.0, 1, 0.0, {})
    return snapshots.encode(post.new_sampler(_SPEC, 0, 4), Posterior(samples, weights, diag), 3)


def test_mean_reward_weights_of_two_namings_are_the_modes_not_a_blend(world) -> None:  # noqa: ANN001
    """A posterior holding the same modes under both namings (60 % / 40 %): ŵ_j is the truth's
    w_j up to the noise, the plain mean a blend of w_1 and w_2."""
    spec, _ = world
    rng = np.random.default_rng(9)
    truth = draw_ground_truth(spec, rng)
    samples = truth + 0.02 * rng.standard_normal((M, spec.n_params))
    samples[24:] = relabel_samples(samples[24:], spec, (1, 0))
    row = _stored(samples, np.full(M, 1 / M))
    w_true, _ = unpack(truth[None], spec.modes, spec.features)
    w_plain, _ = unpack(samples.mean(axis=0)[None], spec.modes, spec.features)
    w_hat = post.mean_reward_weights(spec, row)
    np.testing.assert_allclose(w_hat, w_true[0], atol=0.02)
    assert np.linalg.norm(w_plain[0, 0] - w_true[0, 0]) > 0.1
    assert snapshots.named(row, spec).certainty == pytest.approx(0.6)
