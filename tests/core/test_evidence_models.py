"""The evidence's state round trip, model_evidence's replay and the Bayes factors' direction."""

import numpy as np
import pytest

from app.core.evidence import (
    EvidenceTracker,
    ModelEvidence,
    evidence_models,
    model_evidence,
    with_spec,
)
from app.core.likelihood import AnswerData
from app.core.model import ModelSpec, pack
from app.core.priors import BoundedUniformPrior
from app.core.samplers import SequentialMonteCarlo
from app.core.users import SimulatedUser

SPEC = ModelSpec.create(2, 2, 2)
SWITCHER = pack(np.array([[[3.0, 0.5], [-3.0, 0.5]]]), np.array([[[4.0, 0.0]]]))[0]
ONE_MODE = pack(np.array([[[2.5, 1.5], [2.5, 1.5]]]), np.array([[[4.0, 0.0]]]))[0]


def answers(truth, n, seed, spec=SPEC):
    rng = np.random.default_rng(seed)
    features = rng.uniform(-1.5, 1.5, size=(n, spec.n_nodes, spec.features))
    user = SimulatedUser(truth, spec, "noisy", rng)
    return AnswerData(spec).append(features, np.array([user.answer(q) for q in features]))


@pytest.fixture(scope="module")
def data():
    return answers(SWITCHER, 12, seed=1)


def make(seed, **options):
    prior = BoundedUniformPrior(SPEC, bound=5.0)
    return SequentialMonteCarlo(prior, n_particles=400, rng=np.random.default_rng(seed), **options)


def test_the_state_keeps_the_evidence_and_continues_identically(data):
    straight = make(3, mode_jumps=True)
    straight.update(data.subset(slice(0, 6)))
    saved = straight.get_state()
    np.testing.assert_array_equal(saved["log_z"], straight.population_log_evidence)
    straight.update(data)
    resumed = SequentialMonteCarlo.from_state(straight.prior, saved, mode_jumps=True)
    resumed.update(data)
    assert resumed.log_evidence == straight.log_evidence
    np.testing.assert_array_equal(resumed.particles, straight.particles)


def test_a_state_stored_without_the_evidence_loads_with_it_unknown(data):
    straight = make(4)
    straight.update(data.subset(slice(0, 6)))
    saved = straight.get_state()
    del saved["log_z"]  # as stored by a version before issue 29
    straight.update(data)
    resumed = SequentialMonteCarlo.from_state(straight.prior, saved)
    assert resumed.log_evidence is None and resumed.population_log_evidence is None
    post = resumed.update(data)
    assert resumed.log_evidence is None  # still unknown, never a wrong number
    assert post.diagnostics.extra["log_evidence"] is None
    np.testing.assert_array_equal(resumed.particles, straight.particles)  # the draws unchanged
    assert resumed.get_state()["log_z"] is None


def test_a_stored_evidence_of_the_wrong_shape_is_refused(data):
    saved = make(5).get_state()
    saved["log_z"] = np.zeros(3)
    with pytest.raises(ValueError, match="log_z"):
        SequentialMonteCarlo.from_state(BoundedUniformPrior(SPEC, bound=5.0), saved)


def test_the_alternative_models():
    models = evidence_models(SPEC)
    assert models["one_mode"].modes == 1 and models["one_mode"].features == 2
    assert np.array_equal(models["no_switch"].G, np.eye(2))
    np.testing.assert_array_equal(models["no_switch"].initial, SPEC.initial)
    single = ModelSpec.create(1, 3, 2)
    assert evidence_models(single) == {"one_mode": single, "no_switch": single}


def test_model_evidence_replays_and_matches_the_tracker_run_beside_the_study(data):
    options = {"prior_bound": 5.0, "samples": 400, "seed": 17}
    first = model_evidence(SPEC, data, **options)
    assert model_evidence(SPEC, data, **options) == first
    given = model_evidence(SPEC, data, **options, log_evidence=-3.0)
    assert given.log_evidence == -3.0
    assert given.log_evidence_one_mode == first.log_evidence_one_mode
    assert given.log_bf_no_switch == -3.0 - first.log_evidence_no_switch
    # One query at a time beside a live sampler gives the same alternatives' figures.
    _, alt_seq = np.random.SeedSequence(17).spawn(2)
    tracker = EvidenceTracker(SPEC, prior_bound=5.0, samples=400, seed=alt_seq)
    for q in range(1, len(data) + 1):
        live = tracker.update(data.subset(slice(0, q)), -3.0)
    assert live == given


def test_one_mode_study_models_have_bayes_factors_of_zero():
    spec = ModelSpec.create(1, 2, 2)
    data = with_spec(answers(ONE_MODE, 5, seed=2), spec)
    ev = model_evidence(spec, data, prior_bound=5.0, samples=200, seed=1)
    assert ev.log_bf_one_mode == 0.0 and ev.log_bf_no_switch == 0.0
    assert np.isfinite(ev.log_evidence) and ev.log_evidence < 0


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="at least one"):
        model_evidence(SPEC, AnswerData(SPEC), prior_bound=5.0, samples=200, seed=1)
    with pytest.raises(ValueError, match="features"):
        with_spec(AnswerData(SPEC), ModelSpec.create(1, 3, 2))


def test_the_bayes_factors_keep_their_definitions():
    ev = ModelEvidence(-10.0, -12.5, -9.0)
    assert ev.log_bf_one_mode == 2.5 and ev.log_bf_no_switch == -1.0
    assert ev.log_bf_switching == -1.0
    assert ev.as_dict()["log_bf_one_mode"] == 2.5


@pytest.mark.parametrize("seed", [11, 12])
def test_the_bayes_factors_go_the_right_way(seed):
    """A switcher's answers favour the study model over both alternatives more than the
    answers of a user with one mode, or of one whose mode never changes within a query."""
    static = evidence_models(SPEC)["no_switch"]
    n, options = 60, {"prior_bound": 5.0, "samples": 600, "seed": seed}
    switcher = model_evidence(SPEC, answers(SWITCHER, n, seed), **options)
    one_mode = model_evidence(SPEC, answers(ONE_MODE, n, seed), **options)
    no_switch = model_evidence(SPEC, with_spec(answers(SWITCHER, n, seed, static), SPEC), **options)
    assert switcher.log_bf_one_mode > 1.0 and switcher.log_bf_no_switch > 1.0
    assert one_mode.log_bf_one_mode < 0.0 < switcher.log_bf_one_mode
    assert no_switch.log_bf_no_switch < 0.0 < switcher.log_bf_no_switch


def test_the_alternatives_read_answers_of_a_lapse_and_about_the_same_model():
    """A study with the weak answer and a lapse rate: the alternatives keep its answer model
    (they read the "same" answers), and an answer model they do not share is refused."""
    spec = ModelSpec.create(2, 2, 2).with_answer_model(0.05, 0.75)
    weak = answers(SWITCHER, 10, seed=4, spec=spec)
    assert weak.weak.any()  # the noisy user did answer "about the same"
    for alt in evidence_models(spec).values():
        assert (alt.lapse, alt.weak_threshold) == (0.05, 0.75)
    ev = model_evidence(spec, weak, prior_bound=5.0, samples=200, seed=3)
    assert all(np.isfinite(v) for v in ev.as_dict().values())
    with pytest.raises(ValueError, match="answer model"):
        with_spec(weak, ModelSpec.create(1, 2, 2))
