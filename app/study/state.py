"""The participant's state as the pages see it: phase, progress and the pending step."""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.study.flow import answered_query_count, current_subquery, practice_left, rating_items
from app.study.learning.runtime import Resources
from app.study.models import Participant
from app.study.studies import StudyConfig, participant_config

RATING_PROMPT = "I would like to ride this car."


PREPARING_QUERY = "Choosing your next question from your answers so far."
PREPARING_RATING = (
    "Computing the clips of rating {number} from your answers: each car's driving is planned "
    "for you. This takes a few seconds, and can take a minute when many participants finish "
    "at the same time."
)


def get_state(*, session: Session, resources: Resources, participant: Participant) -> dict:
    """Return ``{"phase", "progress", "step"}`` for the participant (see participant-api.md)."""
    config = participant_config(participant)
    phase = participant.phase
    total = config.n_queries
    done = answered_query_count(session=session, participant_id=participant.id, s=config.subqueries)
    step: dict
    if phase == "consent":
        step = {"kind": "consent", "title": config.consent_title, "text": config.consent_text}
    elif phase == "declined":
        step = {"kind": "declined", "text": config.declined_text}
    elif phase == "instructions":
        example = resources.clip(config, config.example_query, 0)
        step = {"kind": "instructions", "text": config.instructions_text, "example": example}
    elif phase == "practice":
        step = _practice_step(resources, config, participant)
    elif phase == "learning":
        step = _subquery_step(session, resources, config, participant)
    elif phase == "rating":
        step, done, total = _rating_step(session, participant)
        total = config.n_ratings
    else:
        step = {
            "kind": "done",
            "completion_code": participant.completion_code,
            "redirect_url": redirect_url(config, participant.completion_code),
        }
    return {"phase": phase, "progress": {"done": done, "total": total}, "step": step}


def redirect_url(config: StudyConfig, code: str | None) -> str | None:
    """The recruiter's completion URL with ``{code}`` filled in, or None."""
    if not config.redirect_url:
        return None
    return config.redirect_url.replace("{code}", code or "")


def _options(resources: Resources, config: StudyConfig, q: int, context: int) -> dict:
    return {
        "context": resources.clip(config, q, context),
        "options": {
            "A": resources.clip(config, q, 2 * context + 1),
            "B": resources.clip(config, q, 2 * context + 2),
        },
    }


def _practice_step(resources: Resources, config: StudyConfig, participant: Participant) -> dict:
    clips = _options(resources, config, config.practice_query, 0)
    return {"kind": "practice", **clips, "left": practice_left(participant)}


def _subquery_step(
    session: Session, resources: Resources, config: StudyConfig, participant: Participant
) -> dict:
    row = current_subquery(session=session, participant_id=participant.id)
    if row is None:  # the next query is still being selected (only after a failure)
        return {"kind": "preparing", "what": "query", "message": PREPARING_QUERY}
    return {
        "kind": "subquery",
        "query_index": row.query_index,
        "subquery": row.subquery,
        **_options(resources, config, row.db_query, row.context_node),
        "left": row.left,
    }


def _rating_step(session: Session, participant: Participant) -> tuple[dict, int, int]:
    items = rating_items(session=session, participant_id=participant.id)
    rated = sum(1 for item in items if item.answered_at is not None)
    pending = [item for item in items if item.answered_at is None]
    if not pending:
        message = PREPARING_RATING.format(number=rated + 1)
        step = {"kind": "preparing", "what": "rating", "item_index": rated, "message": message}
        return step, rated, len(items)
    item = pending[0]
    step = {
        "kind": "rating",
        "item_index": item.item_index,
        "demo": item.demo_clip,
        "clips": item.clips,
        "prompt": RATING_PROMPT,
        "scale": {"min": 1, "max": 7},
    }
    return step, rated, len(items)
