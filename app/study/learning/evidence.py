"""A participant's model evidence (issue 29 item 2): do their answers show switching?

Computed once, when the learning phase ends: the update of the final query
(``steps.compute_update``, in the learning worker) computes it (``compute_evidence``) and
``steps.apply`` stores it (``store``); for a participant whose learning ended before this
existed, ``app.study.research.evidence`` computes it on first view or export and stores it
then. The study model's log evidence is the live SMC's
(:attr:`~app.core.samplers.SequentialMonteCarlo.log_evidence`, kept in the final snapshot's
sampler state) when the snapshot holds it and the study's prior is the bounded uniform one the
alternatives use; otherwise an SMC replays the answers from that prior. The two alternatives
(one mode; k modes without switching) are always replayed
(:func:`app.core.evidence.model_evidence`, seeded by the participant's seed), so
``model_evidence(spec, data, prior_bound=, samples=, seed=seed, mode_jumps=,
log_evidence=<the sampler's figure or None>)`` gives the stored figures again.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from scipy.special import logsumexp
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.evidence import model_evidence
from app.study.config import StudyConfig
from app.study.learning import posterior as post
from app.study.learning import snapshots
from app.study.learning.snapshots import SnapshotRow
from app.study.models import ParticipantEvidence
from app.worlds.base import QueryDb

SAMPLER, REPLAY = "sampler", "replay"  # where the study model's log evidence came from


@dataclass
class EvidenceRow:
    """The stored columns of a ParticipantEvidence (held equal to the table by a test)."""

    iteration: int
    log_evidence: float
    log_evidence_one_mode: float
    log_evidence_no_switch: float
    source: str
    samples: int
    seconds: float

    def columns(self) -> dict:
        """The column values, for ``ParticipantEvidence(**row.columns())``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def sampler_log_evidence(config: StudyConfig, final: SnapshotRow | None) -> float | None:
    """The live SMC's log evidence of the answers, kept in the final snapshot's state (its
    populations' ``log_z``), or None: no snapshot, one stored before the evidence was kept,
    or a study prior other than the bounded uniform one (the jump-start Gaussian), which the
    alternatives do not share."""
    if final is None or config.prior:
        return None
    log_z = snapshots.decode_state(final).get("log_z")
    if log_z is None:
        return None
    log_z = np.asarray(log_z, dtype=float)
    value = float(logsumexp(log_z) - np.log(log_z.size))
    return value if np.isfinite(value) else None


def compute_evidence(
    config: StudyConfig,
    seed: int,
    answered: Sequence[post.AnsweredQuery],
    final: SnapshotRow | None,
    db: QueryDb,
) -> EvidenceRow:
    """The evidence of the study's model and of its two alternatives on the ``answered``
    queries (with at least one), the study model's from the final snapshot's sampler when it
    holds it (``sampler_log_evidence``), else replayed; no database access."""
    t0 = time.perf_counter()
    spec = config.model_spec()
    live = sampler_log_evidence(config, final)
    evidence = model_evidence(
        spec,
        post.answer_data(spec, db, answered),
        prior_bound=config.prior_bound,
        samples=config.samples,
        seed=seed,
        mode_jumps=config.mode_jumps == "yes",
        log_evidence=live,
    )
    return EvidenceRow(
        iteration=len(answered),
        log_evidence=evidence.log_evidence,
        log_evidence_one_mode=evidence.log_evidence_one_mode,
        log_evidence_no_switch=evidence.log_evidence_no_switch,
        source=REPLAY if live is None else SAMPLER,
        samples=config.samples,
        seconds=time.perf_counter() - t0,
    )


def stored(*, session: Session, participant_id: str) -> ParticipantEvidence | None:
    """The participant's stored evidence, or None."""
    stmt = select(ParticipantEvidence).where(ParticipantEvidence.participant_id == participant_id)
    return session.scalars(stmt).one_or_none()


def store(*, session: Session, participant_id: str, row: EvidenceRow) -> None:
    """Store the participant's evidence unless it is stored already (idempotent)."""
    if stored(session=session, participant_id=participant_id) is None:
        session.add(ParticipantEvidence(participant_id=participant_id, **row.columns()))
