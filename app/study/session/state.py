"""The participant's state as the pages see it: phase, progress and the pending step."""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.study.config import INSTRUCTIONS_TEXT, StudyConfig
from app.study.errors import NotFoundError
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant
from app.study.session import checks, recruitment
from app.study.session.flow import (
    answered_query_count,
    comprehension_attempts,
    current_subquery,
    practice_left,
    rating_items,
)
from app.worlds.registry import world_block

RATING_PROMPT = "I like this continuation."
"""The rating prompt of a world whose text has no ``rating_prompt`` (driving's is "I would like
to ride this car.")."""
PREPARING_CLAUSE = "the continuations are chosen for you"
"""The clause of a world whose text has no ``preparing``."""

PREPARING_QUERY = "Choosing your next question from your answers so far."
PREPARING_RATING = (
    "Computing the clips of rating {number} from your answers: {preparing}. This takes a few "
    "seconds, and can take a minute when many participants finish at the same time."
)


def get_state(
    *, session: Session, resources: LearningRuntime, participant: Participant, config: StudyConfig
) -> dict:
    """Return ``{"phase", "progress", "step"}`` for the participant (see participant-api.md),
    whose configuration is ``config``."""
    phase = participant.phase
    total = config.n_queries
    done = answered_query_count(session=session, participant_id=participant.id, s=config.subqueries)
    step: dict
    if phase == "consent":
        timed = "{minutes}" in config.consent_text  # the estimate needs the clips' length
        seconds = resources.clip_seconds(config) if timed else None
        text = recruitment.consent_text(
            session=session, participant=participant, config=config, clip_seconds=seconds
        )
        step = {"kind": "consent", "title": config.consent_title, "text": text}
    elif phase == "declined":
        instruction = recruitment.declined_instruction(recruitment.recruiter_of(participant))
        step = {"kind": "declined", "text": config.declined_text, "instruction": instruction}
    elif phase == "instructions":
        example = resources.clip(config, config.example_query, 0)
        step = {
            "kind": "instructions",
            "text": _instructions(resources, config),
            "example": example,
        }
        if config.comprehension_check == "on":
            step["comprehension"] = _comprehension(session, config, participant)
    elif phase == "practice":
        step = _practice_step(resources, config, participant)
    elif phase == "learning":
        step = _attention_step(session, resources, config, participant, done)
        step = step or _subquery_step(session, resources, config, participant)
    elif phase == "screened_out":
        step = screened_out_step(config, participant)
    elif phase == "rating":
        step, done, total = _rating_step(session, participant, _world_text(resources, config))
        total = config.n_ratings
    else:
        url = redirect_url(config, participant.completion_code)
        recruiter = recruitment.recruiter_of(participant)
        step = {
            "kind": "done",
            "completion_code": participant.completion_code,
            "redirect_url": url,
            "instruction": recruitment.done_instruction(recruiter, redirect=url is not None),
        }
    progress = {"done": done, "total": total}
    if phase == "learning" and config.stopping() is not None:
        progress["at_most"] = True  # the stopping rule may end learning before total
    state = {"phase": phase, "progress": progress, "step": step}
    world = world_state(resources, config)
    if world is not None:
        state["world"] = world
    return state


def _instructions(resources: LearningRuntime, config: StudyConfig) -> str:
    """The study's instructions; the default text (driving's) is the world's own instructions
    on another world's database (issue 30)."""
    if config.instructions_text != INSTRUCTIONS_TEXT:
        return config.instructions_text
    text = world_block(resources.query_db(config))["text"]
    return text.get("instructions") or config.instructions_text


def world_state(resources: LearningRuntime, config: StudyConfig) -> dict | None:
    """``{"name", "title", "renderer", "text"}`` of the world of the study's query database
    (issue 30: the page's words and player; an imported database's own title and words), or
    None if the database cannot be read now."""
    try:
        return world_block(resources.query_db(config))
    except (NotFoundError, ValueError, OSError):
        return None


def _world_text(resources: LearningRuntime, config: StudyConfig) -> dict:
    """The world's words (``world_state``'s text), {} if the database cannot be read now."""
    world = world_state(resources, config)
    return world["text"] if world is not None else {}


def redirect_url(config: StudyConfig, code: str | None) -> str | None:
    """The recruiter's completion URL with ``{code}`` filled in, or None."""
    if not config.redirect_url:
        return None
    return config.redirect_url.replace("{code}", code or "")


def _options(resources: LearningRuntime, config: StudyConfig, q: int, context: int) -> dict:
    return {
        "context": resources.clip(config, q, context),
        "options": {
            "A": resources.clip(config, q, 2 * context + 1),
            "B": resources.clip(config, q, 2 * context + 2),
        },
    }


def _practice_step(
    resources: LearningRuntime, config: StudyConfig, participant: Participant
) -> dict:
    clips = _options(resources, config, config.practice_query, 0)
    return {"kind": "practice", **clips, "left": practice_left(participant)}


def _subquery_step(
    session: Session, resources: LearningRuntime, config: StudyConfig, participant: Participant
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
        **({"weak_answer": True} if config.weak_answers == "on" else {}),  # "About the same"
    }


def _rating_step(session: Session, participant: Participant, text: dict) -> tuple[dict, int, int]:
    """The pending rating item, or "preparing" in the world's words (``text``)."""
    items = rating_items(session=session, participant_id=participant.id)
    rated = sum(1 for item in items if item.answered_at is not None)
    pending = [item for item in items if item.answered_at is None]
    if not pending:
        clause = text.get("preparing") or PREPARING_CLAUSE
        message = PREPARING_RATING.format(number=rated + 1, preparing=clause)
        step = {"kind": "preparing", "what": "rating", "item_index": rated, "message": message}
        return step, rated, len(items)
    item = pending[0]
    step = {
        "kind": "rating",
        "item_index": item.item_index,
        "demo": item.demo_clip,
        "clips": item.clips,
        "prompt": text.get("rating_prompt") or RATING_PROMPT,
        "scale": {"min": 1, "max": 7},
    }
    return step, rated, len(items)


def screened_out_step(config: StudyConfig, participant: Participant) -> dict:
    """The page of a participant screened out by a check: thanks, the screen-out code, the
    recruiter's link (``screen_out_url`` with ``{code}`` filled in) and one instruction for
    the participant's recruiter (submit the code, or return the study without one), never a
    rejection."""
    code = config.screen_out_code
    url = config.screen_out_url.replace("{code}", code or "") if config.screen_out_url else None
    recruiter = recruitment.recruiter_of(participant)
    instruction = recruitment.screened_out_instruction(recruiter, code=code, url=url)
    return {
        "kind": "screened_out",
        "text": config.screened_out_text,
        "code": code,
        "url": url,
        "recruiter": recruiter,
        "instruction": instruction,
    }


def _attention_step(
    session: Session,
    resources: LearningRuntime,
    config: StudyConfig,
    participant: Participant,
    done: int,
) -> dict | None:
    """The due attention check (its row is stored when first shown), or None."""
    index = checks.due_attention_index(
        session=session, participant=participant, config=config, done=done
    )
    if index is None:
        return None
    db = resources.query_db(config)
    row = checks.shown_attention_check(
        session=session, db=db, participant=participant, config=config, index=index
    )
    shown = row.shown
    options = {o: resources.clip(config, row.db_query, n) for o, n in shown["nodes"].items()}
    options[row.expected] = checks.check_drift_clip(
        db, row.db_query, shown["context"], row.expected
    )
    return {
        "kind": "check",
        "check_index": index,
        "question": shown["question"],
        "note": checks.ROAD_NOTE,
        "context": resources.clip(config, row.db_query, shown["context"]),
        "options": options,
        "left": shown["left"],
    }


def _comprehension(session: Session, config: StudyConfig, participant: Participant) -> dict:
    """The comprehension questions of the next attempt, and the hints of the last one's
    wrong answers."""
    attempt = comprehension_attempts(session=session, participant_id=participant.id)
    rows = checks.answered_checks(
        session=session, participant_id=participant.id, kind="comprehension"
    )
    wrong = {
        r.shown["question"] for r in rows if r.shown.get("attempt") == attempt - 1 and not r.passed
    }
    hints = [q.hint for q in checks.COMPREHENSION if q.id in wrong]
    return {
        "attempt": attempt,
        "attempts": config.comprehension_attempts,
        "questions": checks.comprehension_questions(participant.seed, attempt),
        "hints": hints,
    }
