"""Simulation experiments of the paper's Section VI: learn a simulated user's reward dynamics
from actively (or randomly) chosen hierarchical queries and track r (eq. 12) per iteration.

Pure NumPy: the CLI in :mod:`app.experiments` adds files, plots and progress output.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from app.core.acquisition import AlphaTargeting, QuerySelector, Screening
from app.core.evidence import EvidenceTracker
from app.core.likelihood import AnswerData
from app.core.metrics import alignment
from app.core.model import Array, ModelSpec, mode_biases
from app.core.naming import r_up_to_naming, reported_naming
from app.core.optimise import QueryOptimisation, optimise_selection
from app.core.priors import DEFAULT_BOUND, BoundedUniformPrior, Prior
from app.core.samplers import MetropolisHastings, Posterior, SequentialMonteCarlo
from app.core.stopping import StoppingRule, named_alpha_sd_max
from app.core.users import SimulatedUser, draw_ground_truth

SAMPLERS = ("smc", "mh")


@dataclass
class ExperimentConfig:
    """One experiment: how queries are chosen, who answers, and how the posterior is sampled."""

    acquisition: str = "information"
    sampler: str = "smc"
    user: str = "oracle"
    queries: int = 100
    truths: int = 5
    samples: int = 1000
    seed: int = 0
    threads: int = 2
    sampler_options: dict = field(default_factory=dict)
    screen: Screening | None = None  # two-stage selection (None: score every query on all M)
    targeting: AlphaTargeting | None = None  # information gain about α only (None: about θ)
    prior_bound: float = DEFAULT_BOUND  # ||w_j||, ||α_j|| ≤ this (priors.PAPER_BOUND: 1)
    evidence: bool = False  # log evidence and Bayes factors every iteration (app.core.evidence)
    stopping: StoppingRule | None = None  # end a truth's run early (None: always ``queries``)
    optimise: QueryOptimisation | None = None  # continuous queries from the best database ones
    user_lapse: float = 0.0  # the simulated user answers at random with this probability

    def __post_init__(self) -> None:
        aimed = self.targeting is not None and self.targeting.target != "all"
        if self.optimise is not None and (self.acquisition != "information" or aimed):
            raise ValueError("query optimisation needs information gain about every parameter")


def random_feature_database(
    n: int, spec: ModelSpec, rng: np.random.Generator, low: float = -1.0, high: float = 1.0
) -> Array:
    """The paper's random-data world: every feature of every node uniform in [low, high]."""
    return rng.uniform(low, high, size=(n, spec.n_nodes, spec.features))


def make_sampler(
    name: str, prior: Prior, samples: int, rng: np.random.Generator, **options: object
) -> MetropolisHastings | SequentialMonteCarlo:
    """Build the named sampler ("smc" or "mh") with ``samples`` posterior samples."""
    if name == "smc":
        return SequentialMonteCarlo(prior, n_particles=samples, rng=rng, **options)
    if name == "mh":
        return MetropolisHastings(prior, n_samples=samples, rng=rng, **options)
    raise ValueError(f"sampler must be one of {SAMPLERS}, got {name!r}")


Progress = Callable[[int, int, dict], None]
Finished = Callable[[int, Posterior, list[int]], None]  # truth index, last posterior, asked


def run_truth(
    features: Array,
    truth: Array,
    spec: ModelSpec,
    config: ExperimentConfig,
    rng: np.random.Generator,
    *,
    truth_index: int = 0,
    prior: Prior | None = None,
    progress: Progress | None = None,
    finished: Finished | None = None,
) -> list[dict]:
    """Run one simulated user through ``config.queries`` queries; one row per iteration.

    Row 0 is the prior (no answers). Each row holds r per parameter as the tool reports it
    (the samples in one naming, :func:`~app.core.naming.reported_naming`; ``rplain_*`` of
    the samples as stored, ``rn_*`` up to naming, ``naming_certainty``), the sampler's
    diagnostics, the acquisition score of the query just asked, the seconds spent selecting
    and updating, and the wall time since this truth started (``elapsed_seconds``). With the
    mode bias, rows also hold the posterior mean of every b_j and its true value.
    ``finished`` is called with the last posterior and the asked queries. With
    ``config.evidence`` rows also hold the study model's log evidence, the alternatives' and
    the log Bayes factors (:class:`~app.core.evidence.ModelEvidence`), from samplers of the
    alternatives seeded from a stream spawned off ``rng``'s seed: the study's draws do not
    change.

    With ``config.stopping`` the run ends once the rule says enough is known (after at least
    its ``min_queries``): the last row's ``stop`` names why ("alpha_sd", "information"; ""
    on every other row and when the run went to ``queries``) and no row follows it; the
    selection that found the best query worth too little is not asked.

    With ``config.optimise`` the query asked is optimised from the selection's best database
    queries (:func:`~app.core.optimise.optimise_selection`; the world's features must be a
    box, the random-features world's); ``query`` is then the database query it started from,
    and rows add ``start_score`` (that query's score), ``optimise_evaluations`` (L-BFGS-B's,
    over all starts) and ``optimise_seconds``.
    """
    start = time.perf_counter()
    prior = prior or BoundedUniformPrior(spec, bound=config.prior_bound)
    sampler = make_sampler(config.sampler, prior, config.samples, rng, **config.sampler_options)
    selector = QuerySelector(
        features,
        spec,
        config.acquisition,
        threads=config.threads,
        screen=config.screen,
        targeting=config.targeting,
    )
    user = SimulatedUser(truth, spec, config.user, rng, lapse=config.user_lapse)
    data = AnswerData(spec)
    tracker = _evidence_tracker(config, spec, rng)
    posterior = sampler.update(data)
    rows = [_row(truth_index, 0, posterior, truth, spec, float("nan"), 0.0, 0.0, -1)]
    rows[0] |= _evidence_columns(tracker, data, posterior)
    rows[0] |= {"target": "", "mode_jumps": 0, "elapsed_seconds": time.perf_counter() - start}
    if config.optimise is not None:
        rows[0] |= {"start_score": float("nan"), "optimise_evaluations": 0}
        rows[0]["optimise_seconds"] = 0.0
    if spec.weak:
        rows[0]["same_answers"] = 0
    asked: list[int] = []
    rule = config.stopping if config.stopping is not None else StoppingRule()
    for it in range(1, config.queries + 1):
        stop = rule.alpha_reason(it - 1, rows[-1]["alpha_sd_max"])
        if stop is not None:
            rows[-1]["stop"] = stop
            break
        t0 = time.perf_counter()
        choice = selector.select(posterior.samples, posterior.weights, exclude=asked, rng=rng)
        query, score, extra = features[choice.index], choice.score, {}
        if config.optimise is not None:
            t_opt = time.perf_counter()
            best = optimise_selection(
                features,
                choice.scores,
                posterior.samples,
                posterior.weights,
                spec,
                config.optimise,
                rng,
            )
            choice.index, query, score = best.start, best.features, best.score
            extra = {"start_score": best.start_score, "optimise_evaluations": best.evaluations}
            extra["optimise_seconds"] = time.perf_counter() - t_opt
        t1 = time.perf_counter()
        stop = rule.information_reason(it - 1, score)  # the asked (optimised) query's
        if stop is not None:
            rows[-1]["stop"] = stop
            break
        asked.append(choice.index)
        answer = user.answer(query)
        data.append(query, answer)
        posterior = sampler.update(data)
        t2 = time.perf_counter()
        row = _row(truth_index, it, posterior, truth, spec, score, t1 - t0, t2 - t1, choice.index)
        row |= extra
        row["target"] = selector.last_target
        row["mode_jumps"] = int(posterior.diagnostics.extra.get("jumps", 0))
        row |= _evidence_columns(tracker, data, posterior)
        if spec.weak:  # sub-queries of this query answered "about the same"
            row["same_answers"] = int(np.sum(answer >= 2))
        row["elapsed_seconds"] = time.perf_counter() - start
        rows.append(row)
        if progress is not None:
            progress(truth_index, it, row)
    if finished is not None:
        finished(truth_index, posterior, asked)
    return rows


def _evidence_tracker(
    config: ExperimentConfig, spec: ModelSpec, rng: np.random.Generator
) -> EvidenceTracker | None:
    if not config.evidence:
        return None
    seed = rng.bit_generator.seed_seq.spawn(1)[0]  # spawning does not advance rng
    return EvidenceTracker(
        spec,
        prior_bound=config.prior_bound,
        samples=config.samples,
        seed=seed,
        mode_jumps=bool(config.sampler_options.get("mode_jumps", False)),
    )


def _evidence_columns(
    tracker: EvidenceTracker | None, data: AnswerData, posterior: Posterior
) -> dict:
    if tracker is None:
        return {}
    t0 = time.perf_counter()
    log_z = posterior.diagnostics.extra.get("log_evidence")
    evidence = tracker.update(data, float("nan") if log_z is None else log_z)
    return evidence.as_dict() | {"evidence_seconds": time.perf_counter() - t0}


def _row(
    truth_index: int,
    iteration: int,
    posterior: Posterior,
    truth: Array,
    spec: ModelSpec,
    score: float,
    select_s: float,
    update_s: float,
    query: int,
) -> dict:
    reported = reported_naming(posterior.samples, posterior.weights, spec)
    r = alignment(reported.samples, truth, spec, reported.weights)  # as the tool reports it
    plain = alignment(posterior.samples, truth, spec, posterior.weights)
    named = r_up_to_naming(posterior.samples, posterior.weights, truth, spec)
    diag = posterior.diagnostics
    bias = {}
    if spec.mode_bias:
        mean_b = posterior.weights @ mode_biases(posterior.samples, spec)[:, :-1]
        true_b = mode_biases(np.asarray(truth, dtype=float)[None], spec)[0, :-1]
        for j in range(spec.n_bias):
            bias[f"b{j + 1}_mean"], bias[f"b{j + 1}_true"] = float(mean_b[j]), float(true_b[j])
    return {
        "truth": truth_index,
        "iteration": iteration,
        **{f"r_{k}": v for k, v in r.items()},
        **bias,
        **{f"rn_{k}": v for k, v in named.items()},  # r up to naming
        **{f"rplain_{k}": v for k, v in plain.items()},  # r of the samples as stored
        "naming_certainty": reported.certainty,
        "alpha_sd_max": named_alpha_sd_max(reported, spec),  # the stopping rule's α criterion
        "stop": "",
        "query": query,
        "score": score,
        "acceptance": diag.acceptance,
        "ess": diag.ess,
        "rhat": diag.rhat,
        "sampler_steps": diag.steps,
        "select_seconds": select_s,
        "update_seconds": update_s,
    }


def ground_truths(spec: ModelSpec, count: int, rng: np.random.Generator) -> list[Array]:
    """``count`` ground truths with N(0, 1) entries (label-switching order enforced)."""
    return [draw_ground_truth(spec, rng) for _ in range(count)]


def truths_seed(seed: int) -> np.random.SeedSequence:
    """The seed the ground truths of a run with ``seed`` are drawn from:
    ``SeedSequence(seed).spawn(1)[0]``."""
    return np.random.SeedSequence(seed, spawn_key=(0,))


def truth_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Truth ``index``'s stream in a run with ``seed``: ``SeedSequence(seed)`` spawns one child
    for the ground truths, then one per truth, so truth i's is the (i + 2)-th child spawned
    (spawn key ``(i + 1,)``). It depends on the index only, not on how many truths the run
    has or where the truth runs (``rdyn simulate --workers``, ``--scheduler``)."""
    if index < 0:
        raise ValueError(f"a truth index is >= 0, got {index}")
    return np.random.SeedSequence(seed, spawn_key=(index + 1,))


def run_experiment(
    features: Array,
    spec: ModelSpec,
    config: ExperimentConfig,
    truths: list[Array] | None = None,
    progress: Progress | None = None,
    finished: Finished | None = None,
) -> list[dict]:
    """Run every ground truth (drawn from ``config.seed`` unless given); all rows together."""
    if truths is None:
        truths = ground_truths(spec, config.truths, np.random.default_rng(truths_seed(config.seed)))
    rows: list[dict] = []
    for i, truth in enumerate(truths):
        rng = np.random.default_rng(truth_seed(config.seed, i))
        rows += run_truth(
            features,
            truth,
            spec,
            config,
            rng,
            truth_index=i,
            progress=progress,
            finished=finished,
        )
    return rows
