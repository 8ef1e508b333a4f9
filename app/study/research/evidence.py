"""What the researcher's side shows of a participant's model evidence (issue 29 item 2).

The evidence is stored when the participant's learning phase ends
(``app.study.learning.evidence``). For a participant whose learning ended before that existed
(or whose computation failed), the first view or export computes it from the stored answers
and seed — with no transaction open while it runs — and stores it (``participant_evidence``).
"""

from __future__ import annotations

import logging

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.evidence import THRESHOLDS, ModelEvidence
from app.study.config import participant_config
from app.study.learning import answered_queries, evidence, learning_length, snapshot_row, snapshots
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant, ParticipantEvidence

log = logging.getLogger(__name__)

COLUMNS = (
    "log_evidence",
    "log_evidence_one_mode",
    "log_evidence_no_switch",
    "log_bf_one_mode",
    "log_bf_no_switch",
    "evidence_source",
)


def view(row: ParticipantEvidence | None) -> dict | None:
    """The stored evidence as plain data: the three log evidences, the two log Bayes factors
    of the study model, their minimum ``log_bf_switching`` and whether it passes each of
    ``THRESHOLDS`` (``favours_switching``), the queries it covers and its source."""
    if row is None:
        return None
    figures = ModelEvidence(row.log_evidence, row.log_evidence_one_mode, row.log_evidence_no_switch)
    switching = figures.log_bf_switching
    return {
        **figures.as_dict(),
        "log_bf_switching": switching,
        "favours_switching": {str(t): bool(switching > t) for t in THRESHOLDS},
        "iteration": row.iteration,
        "source": row.source,
        "samples": row.samples,
        "seconds": row.seconds,
    }


def columns(row: ParticipantEvidence | None) -> dict:
    """The export columns (``COLUMNS``) of a participant's evidence (None: empty)."""
    data = view(row)
    if data is None:
        return dict.fromkeys(COLUMNS)
    return {**{c: data.get(c) for c in COLUMNS[:-1]}, "evidence_source": data["source"]}


def participant_evidence(
    *, session: Session, participant: Participant, resources: LearningRuntime
) -> ParticipantEvidence | None:
    """The participant's stored evidence; if none is stored and their learning phase has
    ended (the posterior after their last query exists), it is computed now from the stored
    answers and seed and stored. Commits ``session``: the transaction is released while the
    evidence is computed (no transaction is open during numerical work) and the row is
    committed. None while the participant is still learning (or if the computation fails:
    logged, tried again on the next view)."""
    pid = participant.id
    found = evidence.stored(session=session, participant_id=pid)
    if found is not None:
        return found
    config = participant_config(participant)
    last = learning_length(participant, config)  # the stopping rule may have ended it early
    final = snapshot_row(session=session, participant_id=pid, iteration=last)
    if final is None:
        return None
    answered = answered_queries(session=session, participant_id=pid, s=config.subqueries)
    answered = answered[:last]
    row, seed = snapshots.row_of(final), participant.seed
    session.commit()  # no transaction open while computing
    try:
        computed = evidence.compute_evidence(
            config, seed, answered, row, resources.query_db(config)
        )
    except Exception:  # noqa: BLE001 - the page and the export still show everything else
        log.exception("model evidence of participant %s failed", pid)
        return None
    try:
        evidence.store(session=session, participant_id=pid, row=computed)
        session.commit()
    except IntegrityError:  # stored by a concurrent view a moment ago: the same figures
        session.rollback()
    return evidence.stored(session=session, participant_id=pid)
