"""The stopping rule (app.core.stopping): its criteria, the α sd in the reported naming, and
a simulation that stops exactly where the same run without the rule first meets it."""

import math

import numpy as np
import pytest

from app.core.experiment import ExperimentConfig, random_feature_database, run_truth
from app.core.model import ModelSpec, pack
from app.core.naming import relabel_samples
from app.core.stopping import StoppingRule, alpha_sd_max
from app.core.users import draw_ground_truth

SPEC = ModelSpec.create(2, 3, 2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"information": -0.1},
        {"alpha_sd": math.nan},
        {"information": math.inf},
        {"min_queries": 0},
    ],
)
def test_bad_thresholds_are_refused(kwargs):
    with pytest.raises(ValueError, match="stopping"):
        StoppingRule(**kwargs)


def test_the_criteria_wait_for_the_minimum_and_zero_turns_them_off():
    rule = StoppingRule(information=0.2, alpha_sd=0.5, min_queries=5)
    assert rule.active and not StoppingRule().active
    assert rule.information_reason(4, 0.01) is None and rule.alpha_reason(4, 0.01) is None
    assert rule.information_reason(5, 0.19) == "information"
    assert rule.information_reason(5, 0.2) is None
    assert rule.information_reason(5, math.nan) is None  # a random selection never stops
    assert rule.alpha_reason(5, 0.49) == "alpha_sd" and rule.alpha_reason(5, 0.5) is None
    off = StoppingRule(information=0.0, alpha_sd=0.0, min_queries=1)
    assert off.information_reason(50, 0.0) is None and off.alpha_reason(50, 0.0) is None


def test_alpha_sd_is_taken_in_the_reported_naming():
    """A posterior holding one θ under both namings is sure of α up to naming: its plain α sd
    is large, the reported naming's is zero; and the sd is the weighted one, by hand."""
    rng = np.random.default_rng(3)
    w = np.array([[0.9, 0.1, -0.2], [-0.3, 0.8, 0.4]])
    theta = pack(w[None], np.array([[[1.5, -0.4, 0.2]]]))
    both = np.concatenate(
        [np.repeat(theta, 50, 0), relabel_samples(np.repeat(theta, 50, 0), SPEC, (1, 0))]
    )
    weights = rng.dirichlet(np.ones(100))
    kd = SPEC.modes * SPEC.features
    plain = np.sqrt(weights @ (both[:, kd:] - weights @ both[:, kd:]) ** 2).max()
    assert plain > 0.5 and alpha_sd_max(both, weights, SPEC) == pytest.approx(0.0, abs=1e-12)
    spread = theta + np.c_[np.zeros((100, kd)), rng.normal(0, 0.01, (100, 3))]
    alpha = spread[:, kd:]
    by_hand = np.sqrt(weights @ (alpha - weights @ alpha) ** 2).max()
    assert alpha_sd_max(spread, weights, SPEC) == pytest.approx(by_hand, rel=1e-9)
    assert alpha_sd_max(theta[:, :3], np.ones(1), ModelSpec.create(1, 3, 2)) == 0.0


@pytest.mark.parametrize("rule", [StoppingRule(information=0.45, min_queries=3),
                                  StoppingRule(alpha_sd=1.6, min_queries=2)])  # fmt: skip
def test_a_stopped_run_is_the_fixed_run_cut_where_the_rule_first_holds(rule):
    """The rule changes nothing before it stops: the rows are the fixed run's, up to the
    first iteration at or after the minimum whose α sd, or whose next query's score, is
    below the threshold; the last row says why."""
    spec = SPEC
    feats = random_feature_database(300, spec, np.random.default_rng(0))
    truth = draw_ground_truth(spec, np.random.default_rng(1))
    base = {"user": "noisy", "queries": 14, "samples": 200, "threads": 1}
    fixed = run_truth(feats, truth, spec, ExperimentConfig(**base), np.random.default_rng(2))
    cut = run_truth(
        feats, truth, spec, ExperimentConfig(**base, stopping=rule), np.random.default_rng(2)
    )
    expected = next(
        (
            it
            for it in range(rule.min_queries, 14)
            if (rule.alpha_sd and fixed[it]["alpha_sd_max"] < rule.alpha_sd)
            or (rule.information and fixed[it + 1]["score"] < rule.information)
        ),
        None,
    )
    assert expected is not None, "the test's threshold must stop this run"
    assert len(cut) == expected + 1
    assert cut[-1]["stop"] == ("alpha_sd" if rule.alpha_sd else "information")
    assert all(row["stop"] == "" for row in cut[:-1])
    for a, b in zip(cut, fixed, strict=False):
        assert a["query"] == b["query"] and a["r_w1"] == b["r_w1"]
        assert a["alpha_sd_max"] == b["alpha_sd_max"]
    assert all(row["stop"] == "" for row in fixed)
