"""The study's data-quality summary for the researcher (the dashboard's quality page and
its JSON twin): flagged sessions and the check pass rates."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.study.cohort import kind_of  # the study layer's one rule of who is what
from app.study.models import CheckAnswer, Participant


def study_summary(*, session: Session, study: object) -> dict:
    """Flagged sessions with their flags (every kind but preview, each with its kind) and the
    check pass rates of the study's real participants (pilot and simulated ones would blur
    them; excluded ones are included, since a failed check excludes).

    ``checks.attention``: per check index, answered and passed; ``checks.comprehension``:
    participants who answered, passed at the first attempt, passed at all.
    """
    stmt = select(Participant).where(
        Participant.study_id == study.id, Participant.preview.is_(False)
    )
    people = {p.id: p for p in session.scalars(stmt.order_by(Participant.created_at))}
    flagged = [
        {
            "participant_id": p.id,
            "external_id": p.external_id,
            "kind": kind_of(p),
            "phase": p.phase,
            "flags": [f for f in p.flags or [] if isinstance(f, dict)],
        }
        for p in people.values()
        if p.flags
    ]
    rows = session.scalars(
        select(CheckAnswer).where(
            CheckAnswer.participant_id.in_([i for i, p in people.items() if kind_of(p) == "real"]),
            CheckAnswer.answer.is_not(None),
        )
    )
    attention: dict[int, dict] = {}
    comprehension: dict[str, dict] = {}
    for row in rows:
        if row.kind == "attention":
            entry = attention.setdefault(row.check_index, {"answered": 0, "passed": 0})
            entry["answered"] += 1
            entry["passed"] += int(bool(row.passed))
        else:
            entry = comprehension.setdefault(row.participant_id, {})
            entry.setdefault(row.shown.get("attempt", 0), []).append(bool(row.passed))
    first = sum(1 for a in comprehension.values() if all(a.get(0, [False])))
    ever = sum(1 for a in comprehension.values() if any(all(v) for v in a.values()))
    return {
        "flagged": flagged,
        "checks": {
            "attention": [
                {"check_index": i, **v, "pass_rate": v["passed"] / v["answered"]}
                for i, v in sorted(attention.items())
            ],
            "comprehension": {
                "answered": len(comprehension),
                "passed_first_attempt": first,
                "passed": ever,
                "pass_rate": ever / len(comprehension) if comprehension else None,
            },
        },
    }
