"""Per-participant model evidence: does a person's answers show switching between modes?

The evidence of a model is the marginal likelihood of the answers, p(D | model) =
∫ p(D | θ) p(θ | model) dθ, with the prior the bounded uniform prior of the model
(:class:`~app.core.priors.BoundedUniformPrior`, the same bound for every model). Three models
are compared on the same answers:

* the **study model**: k modes, transitions by eq. 3 with the study's G;
* **one_mode**: k = 1 (same d and s): one reward function answers every sub-query;
* **no_switch**: k modes with G = identity: the mode drawn from the study's initial law at q0
  stays for the whole query tree (a static mixture of k reward functions, one per query); α
  (and the mode bias) then does not enter the likelihood, so it integrates out.

A log Bayes factor is the study model's log evidence minus an alternative's: > 0 favours the
study model. :attr:`ModelEvidence.log_bf_switching` is the smaller of the two, so a participant
"favours switching" at a threshold t (1 or 2.3 nats: odds e ≈ 2.7 or 10) when both are above
t. For a k = 1 study model both alternatives are the study model itself (every Bayes factor 0).

Every evidence here is the SMC estimate of :attr:`SequentialMonteCarlo.log_evidence` (the
product of the tempering stages' mean incremental weights), with samplers seeded from one
seed, so the figures replay exactly from the stored answers and that seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.likelihood import AnswerData
from app.core.model import ModelSpec
from app.core.priors import BoundedUniformPrior
from app.core.samplers import SequentialMonteCarlo

ALTERNATIVES = ("one_mode", "no_switch")
THRESHOLDS = (1.0, 2.3)  # log BF thresholds reported (odds ≈ 2.7 and 10)


@dataclass(frozen=True)
class ModelEvidence:
    """Log evidence (nats) of the study model and of the two alternative models."""

    log_evidence: float
    log_evidence_one_mode: float
    log_evidence_no_switch: float

    @property
    def log_bf_one_mode(self) -> float:
        """log p(D | study model) − log p(D | one mode): > 0 favours several modes."""
        return self.log_evidence - self.log_evidence_one_mode

    @property
    def log_bf_no_switch(self) -> float:
        """log p(D | study model) − log p(D | no switching): > 0 favours switching in a query."""
        return self.log_evidence - self.log_evidence_no_switch

    @property
    def log_bf_switching(self) -> float:
        """min(log_bf_one_mode, log_bf_no_switch): the participant favours switching at
        threshold t when this is above t."""
        return min(self.log_bf_one_mode, self.log_bf_no_switch)

    def as_dict(self) -> dict[str, float]:
        """The three log evidences and the Bayes factors (flat, for rows and JSON)."""
        return {
            "log_evidence": self.log_evidence,
            "log_evidence_one_mode": self.log_evidence_one_mode,
            "log_evidence_no_switch": self.log_evidence_no_switch,
            "log_bf_one_mode": self.log_bf_one_mode,
            "log_bf_no_switch": self.log_bf_no_switch,
        }


def evidence_models(spec: ModelSpec) -> dict[str, ModelSpec]:
    """The alternative models of ``spec``: "one_mode" (k = 1) and "no_switch" (G = identity).

    Both keep the study model's answer model (its lapse rate and "about the same" threshold),
    so they read the same answers. For k = 1 both are ``spec`` itself.
    """
    if spec.modes == 1:
        return {"one_mode": spec, "no_switch": spec}
    k, d, s = spec.modes, spec.features, spec.subqueries
    no_switch = ModelSpec.create(
        k, d, s, G=np.eye(k), initial=spec.initial, mode_bias=spec.mode_bias
    )
    return {
        name: alt.with_answer_model(spec.lapse, spec.weak_threshold)
        for name, alt in (("one_mode", ModelSpec.create(1, d, s)), ("no_switch", no_switch))
    }


def with_spec(data: AnswerData, spec: ModelSpec) -> AnswerData:
    """The same answers seen by another model of the same d and s."""
    if (spec.features, spec.subqueries) != (data.spec.features, data.spec.subqueries):
        raise ValueError("the models must share the number of features and sub-queries")
    if (spec.lapse, spec.weak_threshold) != (data.spec.lapse, data.spec.weak_threshold):
        raise ValueError("the models must share the answer model (lapse, weak threshold)")
    out = AnswerData(spec)
    out.parent, out.delta, out.answers = data.parent, data.delta, data.answers
    out.weak = data.weak
    return out


class EvidenceTracker:
    """SMC samplers of the alternative models, advanced on the same answers as the study's.

    ``seed`` (an int or a SeedSequence) spawns one stream per alternative model, so the
    alternatives never draw from the study sampler's generator. For k = 1 nothing is run.
    """

    def __init__(
        self,
        spec: ModelSpec,
        *,
        prior_bound: float,
        samples: int,
        seed: int | np.random.SeedSequence,
        mode_jumps: bool = True,
    ) -> None:
        self.spec = spec
        seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        children = seq.spawn(len(ALTERNATIVES))
        self.samplers: dict[str, SequentialMonteCarlo] = {}
        if spec.modes > 1:
            for (name, alt), child in zip(evidence_models(spec).items(), children, strict=True):
                self.samplers[name] = SequentialMonteCarlo(
                    BoundedUniformPrior(alt, bound=prior_bound),
                    n_particles=samples,
                    mode_jumps=mode_jumps,
                    rng=np.random.default_rng(child),
                )

    def update(self, data: AnswerData, log_evidence: float) -> ModelEvidence:
        """Absorb the answers not yet seen; the evidence against the study model's
        ``log_evidence`` on the same ``data``."""
        if self.spec.modes == 1:
            return ModelEvidence(log_evidence, log_evidence, log_evidence)
        alt = {}
        for name, smc in self.samplers.items():
            smc.update(with_spec(data, smc.prior.spec))
            alt[name] = smc.log_evidence
        return ModelEvidence(log_evidence, alt["one_mode"], alt["no_switch"])


def model_evidence(
    spec: ModelSpec,
    data: AnswerData,
    *,
    prior_bound: float,
    samples: int,
    seed: int,
    mode_jumps: bool = True,
    log_evidence: float | None = None,
) -> ModelEvidence:
    """The evidence of the study model ``spec`` and of its alternatives on ``data``.

    Runs an SMC of ``samples`` particles per alternative model (streams spawned from
    ``seed``: the same call gives the same figures), and one for the study model too unless
    its ``log_evidence`` is given (e.g. the live sampler's
    :attr:`~app.core.samplers.SequentialMonteCarlo.log_evidence`).
    """
    if len(data) == 0:
        raise ValueError("model evidence needs at least one answered query")
    study_seq, alt_seq = np.random.SeedSequence(seed).spawn(2)
    if log_evidence is None:
        smc = SequentialMonteCarlo(
            BoundedUniformPrior(spec, bound=prior_bound),
            n_particles=samples,
            mode_jumps=mode_jumps,
            rng=np.random.default_rng(study_seq),
        )
        smc.update(with_spec(data, spec))
        log_evidence = smc.log_evidence
    tracker = EvidenceTracker(
        spec, prior_bound=prior_bound, samples=samples, seed=alt_seq, mode_jumps=mode_jumps
    )
    return tracker.update(data, float(log_evidence))
