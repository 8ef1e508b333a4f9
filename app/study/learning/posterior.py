"""A participant's posterior: the study prior, the SMC and its recomputation (its random
draws from ``app.study.seeds``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.core import proposals, support
from app.core.likelihood import AnswerData
from app.core.model import ModelSpec, unpack
from app.core.priors import PAPER_BOUND, BoundedUniformPrior, GaussianPrior, Prior
from app.core.samplers import Posterior, SequentialMonteCarlo
from app.study.learning import snapshots
from app.study.seeds import CHOICES, PURPOSE_PRIOR, PURPOSE_SAMPLER, SAME, participant_rng
from app.worlds.base import QueryDb


@dataclass
class AnsweredQuery:
    """A fully answered hierarchical query: its database index, the choices "A"/"B" (or "S",
    about the same) and the options the query continued with ("A"/"B"; None: the choices)."""

    db_query: int
    choices: list[str]
    continued: list[str] | None = None


def answer_data(spec: ModelSpec, db: QueryDb, answered: Sequence[AnsweredQuery]) -> AnswerData:
    """The AnswerData of answered queries on the database's scaled features: A = 0, B = 1,
    and "about the same" 2 / 3 when the query continued with A / B (``AnswerData``'s codes)."""
    data = AnswerData(spec)
    if answered:
        features = db.features[[a.db_query for a in answered]]
        answers = np.array([_codes(a) for a in answered])
        data.append(features, answers)
    return data


def _codes(answered: AnsweredQuery) -> list[int]:
    continued = answered.continued or answered.choices
    return [
        CHOICES.index(o) + 2 * (c == SAME) for c, o in zip(answered.choices, continued, strict=True)
    ]


def study_prior(spec: ModelSpec, gaussian: dict | None, bound: float = PAPER_BOUND) -> Prior:
    """The paper's bounded uniform prior, or the Gaussian fitted to earlier participants'
    posteriors (``{"mean": (P,), "cov": (P, P)}``, the user study's jump-start prior), both on
    norms ≤ ``bound`` (the study's ``prior_bound``)."""
    if not gaussian:
        return BoundedUniformPrior(spec, bound=bound)
    mean, cov = np.asarray(gaussian["mean"]), np.asarray(gaussian["cov"])
    return GaussianPrior(spec, mean, cov, bound=bound)


def new_sampler(
    spec: ModelSpec,
    seed: int,
    samples: int,
    prior: Prior | None = None,
    *,
    mode_jumps: bool = False,
) -> SequentialMonteCarlo:
    """A fresh SMC over ``prior`` (default: the paper's): the initial particles are the shared
    prior sample (``shared_prior_rng``), every later draw (resampling, moves) comes from the
    participant's seed. So every participant of a study starts from the same prior posterior and
    its scores are computed once (``LearningRuntime`` caches them); sessions still replay exactly.
    ``mode_jumps``: the study's ``mode_jumps`` setting (the SMC's mode-jump moves)."""
    prior = prior if prior is not None else BoundedUniformPrior(spec)
    smc = SequentialMonteCarlo(
        prior, n_particles=samples, rng=shared_prior_rng(samples), mode_jumps=mode_jumps
    )
    smc.rng = participant_rng(seed, PURPOSE_SAMPLER)
    return smc


def shared_prior_rng(samples: int) -> np.random.Generator:
    """The Generator of the prior sample of ``samples`` particles (the same for everyone)."""
    return np.random.default_rng(np.random.SeedSequence([0, PURPOSE_PRIOR, samples]))


def recompute(
    spec: ModelSpec,
    db: QueryDb,
    seed: int,
    samples: int,
    answered: Sequence[AnsweredQuery],
    prior: Prior | None = None,
    *,
    mode_jumps: bool = False,
) -> tuple[SequentialMonteCarlo, Posterior]:
    """Rebuild the posterior after ``answered`` from the prior and the seed alone.

    The SMC absorbs one query per step whether it is fed incrementally or all at once, so the
    particles equal those of the live session; the last update is done on its own so the
    diagnostics are those of the last query too.
    """
    smc = new_sampler(spec, seed, samples, prior, mode_jumps=mode_jumps)
    data = answer_data(spec, db, answered)
    if len(data) > 1:
        smc.update(data.subset(slice(0, len(data) - 1)))
    return smc, smc.update(data)


def advance(
    spec: ModelSpec,
    db: QueryDb,
    state: dict,
    answered: Sequence[AnsweredQuery],
    prior: Prior | None = None,
    *,
    mode_jumps: bool = False,
) -> tuple[SequentialMonteCarlo, Posterior]:
    """Continue a stored sampler (``snapshots.decode_state``) with the answered queries not
    yet seen (``mode_jumps`` as when it was made)."""
    prior = prior if prior is not None else BoundedUniformPrior(spec)
    smc = SequentialMonteCarlo.from_state(prior, state, mode_jumps=mode_jumps)
    return smc, smc.update(answer_data(spec, db, answered))


def mean_reward_weights(spec: ModelSpec, row: snapshots.SnapshotRow) -> np.ndarray:
    """Posterior means ŵ_j of every mode's reward weights, (k, d), in the one naming the
    product reports (``snapshots.named``): ŵ_1 … ŵ_k are the learned modes, not blends of
    them when the posterior holds several namings."""
    w, _ = unpack(snapshots.named(row, spec).mean()[None], spec.modes, spec.features)
    return w[0]


def warm_up() -> None:
    """Load (or compile) the SMC update's compiled kernels (``app.core.proposals``,
    ``app.core.support``), so that no participant's first update pays numba's compile."""
    proposals.warm_up()
    support.warm_up()
