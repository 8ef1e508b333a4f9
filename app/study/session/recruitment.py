"""Recruitment: the pilot key, admission (target size and quotas), the time limit, the time
estimate of the consent page and the recruitment panel's links.

Only real participants count toward the target size and the quotas (``app.study.cohort``:
excluded ones do not count, so excluding a participant frees a place); pilot, preview and
simulated participants never do. A place is *held* by every real participant active in the
last 30 minutes who has not finished yet: a newcomer is admitted while completions plus active
participants are below the target (and below the quota of some condition), so the study
overshoots by no more than the participants who were active together when the last place went.
"""

from __future__ import annotations

import hmac
import math
import secrets
import statistics
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from urllib.parse import quote

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.study.cohort import REAL, cohort_filter
from app.study.config import StudyConfig, config_of
from app.study.errors import StudyError
from app.study.models import Exclusion, Participant, Study, utcnow
from app.study.session import conditions

CLIP_SECONDS = 5.0
"""One clip's length at normal speed when its database is not at hand (a driving segment's 50
steps of 0.1 s); callers with the study's runtime pass the clips' own ``steps · dt``."""
DECISION_SECONDS = 5.0  # choosing between two watched options
RATING_SECONDS = 4.0  # one 1-7 rating
READING_SECONDS = 90.0  # consent and instructions
SELECTION_SECONDS = 1.0  # waiting for the next query
MIN_MEASURED = 3  # real completions before the measured median replaces the estimate
PILOT_KEY_BYTES = 18
PROLIFIC_PARAMS = (
    "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
)
MTURK_PARAMS = ("assignmentId", "hitId", "workerId", "turkSubmitTo")


class StudyFullError(StudyError):
    """A newcomer arrived once the target size (or every condition's quota) was reached."""

    status = 403


class SessionTimedOutError(StudyError):
    """The participant's session passed the study's time limit (``max_minutes``)."""

    status = 410


class PilotKeyError(StudyError):
    """The pilot link's key is not the study's."""

    status = 403

    def __init__(self) -> None:
        super().__init__(
            "This pilot link is not valid (its key is wrong or outdated). Ask the researchers "
            "for the current pilot link."
        )


def new_pilot_key() -> str:
    """A random secret for a study's pilot link."""
    return secrets.token_urlsafe(PILOT_KEY_BYTES)


def pilot_key_matches(study: Study, key: str | None) -> bool:
    """Whether ``key`` is the study's pilot key (constant-time; a study without one: never)."""
    expected = config_of(study).pilot_key
    return bool(expected and key) and hmac.compare_digest(str(key).encode(), expected.encode())


# --- admission -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Admission:
    """How full a study is: real completions and active participants, overall and per
    condition, against the target size and the quotas."""

    target_size: int
    completed: int
    active: int
    per_condition: list[dict]

    @property
    def target_reached(self) -> bool:
        """Whether completions plus places held reached the target size (0: never)."""
        return bool(self.target_size) and self.completed + self.active >= self.target_size

    @property
    def quotas_reached(self) -> bool:
        """Whether every condition has a quota and reached it (no conditions: never)."""
        rows = self.per_condition
        return bool(rows) and all(r["quota"] and r["completed"] + r["active"] >= r["quota"]
                                  for r in rows)  # fmt: skip

    @property
    def full(self) -> bool:
        """Whether a newcomer is refused."""
        return self.target_reached or self.quotas_reached

    def as_dict(self) -> dict:
        """The JSON view (the recruitment panel's progress)."""
        return {
            "target_size": self.target_size,
            "completed": self.completed,
            "active": self.active,
            "full": self.full,
            "conditions": self.per_condition,
        }


def admission(*, session: Session, study: Study, now: datetime | None = None) -> Admission:
    """The study's real completions and held places against its target and quotas."""
    found = conditions.occupancy(session=session, study=study, kind="real", now=now)
    limits = conditions.quotas(study)
    per_condition = [
        {"condition": name, "quota": quota, **found.get(name, {"completed": 0, "active": 0})}
        for name, quota in limits.items()
    ]
    return Admission(
        target_size=config_of(study).target_size,
        completed=sum(v["completed"] for v in found.values()),
        active=sum(v["active"] for v in found.values()),
        per_condition=per_condition,
    )


def check_admission(*, session: Session, study: Study) -> None:
    """Raise StudyFullError (with the study's ``full_text``) unless a real newcomer may join."""
    if admission(session=session, study=study).full:
        raise StudyFullError(config_of(study).full_text)


# --- the time limit --------------------------------------------------------------------------


def mark_timed_out(
    *,
    session: Session,
    study: Study,
    now: datetime | None = None,
    config: StudyConfig | None = None,
) -> int:
    """Mark every unfinished session of ``study`` older than ``max_minutes`` timed out (phase
    ``timed_out``, an Exclusion with rule ``timed_out``; kept); return how many.

    Called lazily: on a participant's request, on join and by the dashboard. Preview
    participants are left alone (they are deleted after a day). ``config``: the study's
    configuration when the caller has parsed it (None: parsed here).
    """
    limit = (config or config_of(study)).max_minutes
    if not limit:
        return 0
    now = now or utcnow()
    stmt = select(Participant).where(
        Participant.study_id == study.id,
        Participant.preview.is_(False),
        Participant.phase.not_in(conditions.ENDED_PHASES),
        Participant.created_at < now - timedelta(minutes=limit),
    )
    marked = 0
    for participant in session.scalars(stmt):
        participant.phase = "timed_out"
        if session.scalar(select(Exclusion.id).where(Exclusion.participant_id == participant.id)):
            marked += 1
            continue  # already excluded (e.g. by hand): that reason stays
        session.add(
            Exclusion(
                study_id=study.id,
                participant_id=participant.id,
                rule="timed_out",
                reason=f"not finished within the time limit of {limit} minutes",
                created_by="rule",
            )
        )
        marked += 1
    if marked:
        session.flush()
    return marked


STUDY_SWEEP_S = 10.0
"""A participant's request sweeps their study's late sessions at most this often per process
(the limit is in minutes; the requester is checked on every request)."""
_last_sweep: dict[str, float] = {}


def mark_timed_out_lazily(
    *, session: Session, participant: Participant, config: StudyConfig
) -> int:
    """:func:`mark_timed_out` on a participant's request: the whole study when this process
    has not swept it for ``STUDY_SWEEP_S``, otherwise only when the requester is late (so a
    late participant is never served, and the study's query runs a few times a minute).
    ``config``: the participant's configuration (its time limit is the study's)."""
    study = participant.study
    now = time.monotonic()
    if now - _last_sweep.get(study.id, -math.inf) >= STUDY_SWEEP_S:
        _last_sweep[study.id] = now
        return mark_timed_out(session=session, study=study, config=config)
    limit = config.max_minutes
    if not limit or participant.phase in conditions.ENDED_PHASES or participant.preview:
        return 0
    if participant.created_at >= utcnow() - timedelta(minutes=limit):
        return 0
    return mark_timed_out(session=session, study=study, config=config)


# --- the time estimate -----------------------------------------------------------------------


def estimated_seconds(config: StudyConfig, clip_seconds: float | None = None) -> float:
    """Seconds the configuration takes: reading, the example and practice, N × s sub-queries
    (a context and two options, then a decision), and the rating items (a demo and 2 r + 1
    clips, each rated); each clip ``clip_seconds`` long (None: ``CLIP_SECONDS``)."""
    clip = _clip_seconds(clip_seconds)
    subquery = 3 * clip + DECISION_SECONDS
    learning = config.n_queries * (config.subqueries * subquery + SELECTION_SECONDS)
    modes = config.rating_modes or config.modes
    clips = 2 * modes + 1
    rating = clip + clips * (clip + RATING_SECONDS)
    return READING_SECONDS + clip + subquery + learning + config.n_ratings * rating


def _clip_seconds(given: float | None) -> float:
    return CLIP_SECONDS if given is None else float(given)


def time_estimate_minutes(
    config: StudyConfig, measured: float | None = None, clip_seconds: float | None = None
) -> int:
    """Whole minutes (at least 1, rounded up) the study takes: the measured median total
    seconds of completions when given, else the configuration's estimate (clips
    ``clip_seconds`` long)."""
    seconds = measured if measured is not None else estimated_seconds(config, clip_seconds)
    return max(1, math.ceil(seconds / 60))


def measured_median_seconds(
    *, session: Session, study: Study, condition: str | None = None
) -> float | None:
    """The median total time (joining to finishing) of the real completions of ``study`` (of
    ``condition`` when given), or None below three completions."""
    stmt = select(Participant.created_at, Participant.finished_at).where(
        Participant.study_id == study.id,
        cohort_filter(REAL),
        Participant.phase == "done",
        Participant.finished_at.is_not(None),
    )
    if condition is not None:
        stmt = stmt.where(Participant.condition == condition)
    totals = [(end - start).total_seconds() for start, end in session.execute(stmt)]
    return statistics.median(totals) if len(totals) >= MIN_MEASURED else None


def time_estimate(
    *,
    session: Session,
    study: Study,
    condition: str | None = None,
    clip_seconds: float | None = None,
) -> dict:
    """``{"minutes", "source"}``: measured (median of real completions) or configured (clips
    ``clip_seconds`` long, None: ``CLIP_SECONDS``)."""
    config = config_of(study).for_condition(condition)
    measured = measured_median_seconds(session=session, study=study, condition=condition)
    return {
        "minutes": time_estimate_minutes(config, measured, clip_seconds),
        "source": "configuration" if measured is None else "measured median",
    }


def consent_text(
    *,
    session: Session,
    participant: Participant,
    config: StudyConfig,
    clip_seconds: float | None = None,
) -> str:
    """The consent text with ``{minutes}`` filled in from the time estimate."""
    if "{minutes}" not in config.consent_text:
        return config.consent_text
    study = participant.study
    estimate = time_estimate(
        session=session, study=study, condition=participant.condition, clip_seconds=clip_seconds
    )
    return config.consent_text.replace("{minutes}", str(estimate["minutes"]))


# --- the recruitment panel -------------------------------------------------------------------


def participant_url(base_url: str, study: Study) -> str:
    """The study link without recruiter parameters."""
    return f"{base_url.rstrip('/')}/s/{quote(study.slug)}"


def recruitment_info(
    session: Session, study: Study, base_url: str, clip_seconds: float | None = None
) -> dict:
    """Everything the recruitment panel shows: the links to paste into Prolific and MTurk,
    the completion and screen-out codes to paste back, the pilot and preview links, the
    target and quota progress, the time limit and the time estimate."""
    config = config_of(study)
    link = participant_url(base_url, study)
    slug = quote(study.slug)
    return {
        "slug": study.slug,
        "status": study.status,
        "public_title": config.public_title,
        "participant_url": link,
        "prolific_url": f"{link}?{PROLIFIC_PARAMS}",
        "mturk": {
            "external_question_url": link,
            "appended": list(MTURK_PARAMS),
            "example_url": f"{link}?workerId=WORKER_ID&assignmentId=ASSIGNMENT_ID&hitId=HIT_ID",
        },
        "completion_code": config.completion_code,
        "redirect_url": config.redirect_url,
        "screen_out_code": getattr(config, "screen_out_code", None),
        "pilot_url": f"{link}?pilot={quote(config.pilot_key)}" if config.pilot_key else None,
        "preview_url": f"/admin/studies/{slug}/preview",
        "clone_url": f"/admin/studies/{slug}/clone",
        "conditions": [c["name"] for c in config.conditions],
        "admission": admission(session=session, study=study).as_dict(),
        "max_minutes": config.max_minutes,
        "time_estimate": time_estimate(session=session, study=study, clip_seconds=clip_seconds),
    }


# --- what to do on the recruiter's site (the end pages, issue 27) ----------------------------


def recruiter_of(participant: Participant) -> str | None:
    """Where the participant came from, by the link's parameters: ``"prolific"``
    (``PROLIFIC_PID``), ``"mturk"`` (``workerId``) or None (a plain link)."""
    params = participant.params if isinstance(participant.params, dict) else {}
    if params.get("PROLIFIC_PID"):
        return "prolific"
    if params.get("workerId"):
        return "mturk"
    return None


SCREENED_OUT_INSTRUCTIONS = {
    ("prolific", True): (
        "Submit the study on Prolific with this screen-out code: enter it where Prolific asks "
        "for a completion code{button}. It tells Prolific you were screened out, not that you "
        "failed: you will not be rejected."
    ),
    ("prolific", False): (
        "Return the study on Prolific (the 'Return' button, or 'Stop without completing'): "
        "you will not be rejected."
    ),
    ("mturk", True): "Paste this code into the HIT on Mechanical Turk and submit the HIT.",
    ("mturk", False): "Return the HIT on Mechanical Turk: you will not be rejected.",
    (None, True): "Keep this code: the researchers may ask you for it. You may close this page.",
    (None, False): "You may close this page.",
}
DONE_INSTRUCTIONS = {
    ("prolific", True): (
        "Prolific opens in a few seconds with this code filled in, which submits the study. "
        "If it does not, enter the code on Prolific where it asks for a completion code."
    ),
    ("prolific", False): (
        "Submit the study on Prolific with this completion code: enter it where Prolific asks "
        "for a completion code."
    ),
    ("mturk", True): "You are taken back to Mechanical Turk in a few seconds to submit the HIT.",
    ("mturk", False): "Paste this code into the HIT on Mechanical Turk and submit the HIT.",
    (None, True): "You are taken back to the site you came from in a few seconds.",
    (None, False): "Keep this code: the researchers may ask you for it. You may close this page.",
}
DECLINED_INSTRUCTIONS = {
    "prolific": (
        "Please return the study on Prolific (the 'Return' button, or 'Stop without "
        "completing') so that your place goes to someone else; you will not be rejected."
    ),
    "mturk": "Please return the HIT on Mechanical Turk so that it goes to someone else.",
    None: "You can close this page now.",
}


def screened_out_instruction(recruiter: str | None, *, code: str | None, url: str | None) -> str:
    """The one thing a screened-out participant does next on their recruiter's site: submit
    the screen-out code where there is one (Prolific's screened-out completion code), else
    return the study."""
    text = SCREENED_OUT_INSTRUCTIONS[(recruiter, bool(code))]
    return text.replace(
        "{button}", ", or use the button below, which does it for you" if url else ""
    )


def done_instruction(recruiter: str | None, *, redirect: bool) -> str:
    """What a participant who finished does next with their completion code."""
    return DONE_INSTRUCTIONS[(recruiter, redirect)]


def declined_instruction(recruiter: str | None) -> str:
    """What a participant who declined consent does next."""
    return DECLINED_INSTRUCTIONS[recruiter]
