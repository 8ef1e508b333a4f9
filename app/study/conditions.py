"""Between-subject conditions: balanced random assignment of new participants.

A condition (``StudyConfig.conditions``) may override the acquisition, the number of queries
and the sample count. A new participant goes to one of the conditions with the fewest
*counted* participants, chosen at random among ties: those who completed the study and those
still active (seen in the last 30 minutes). Arrivals who abandoned or declined do not count,
so a condition that loses people early is refilled.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import timedelta

import numpy as np
from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from app.study.models import Participant, Study, utcnow

ACTIVE_WINDOW = timedelta(minutes=30)
ENDED_PHASES = ("done", "declined")


def counted_per_condition(
    *, session: Session, study: Study, simulated: bool = False
) -> dict[str, int]:
    """Completed plus recently active participants of each condition (real or simulated)."""
    names = [c["name"] for c in study.config.get("conditions") or []]
    since = utcnow() - ACTIVE_WINDOW
    stmt = (
        select(Participant.condition, func.count())
        .where(
            Participant.study_id == study.id,
            Participant.simulated == simulated,
            Participant.condition.in_(names),
            or_(
                Participant.phase == "done",
                (Participant.phase.not_in(ENDED_PHASES)) & (Participant.last_seen_at >= since),
            ),
        )
        .group_by(Participant.condition)
    )
    counts = dict.fromkeys(names, 0)
    counts.update({name: int(n) for name, n in session.execute(stmt)})
    return counts


def least_filled(counts: dict[str, int], rng: np.random.Generator) -> str:
    """A condition with the smallest count, uniformly at random among ties."""
    low = min(counts.values())
    tied: Sequence[str] = [name for name, n in counts.items() if n == low]
    return tied[int(rng.integers(len(tied)))]


def assign(
    *, session: Session, study: Study, rng: np.random.Generator, simulated: bool = False
) -> str | None:
    """The condition of a new participant of ``study`` (None when it has no conditions)."""
    if not study.config.get("conditions"):
        return None
    counts = counted_per_condition(session=session, study=study, simulated=simulated)
    return least_filled(counts, rng)
