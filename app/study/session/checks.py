"""Data quality: attention checks among the queries, the comprehension check, and the
suspicious-pattern flags of a session (issue 12, item 4).

**Attention checks.** A study's ``attention_checks`` = c checks are placed among its N
queries: check i (0-based) is shown after ``⌊(i+1)·N/(c+1)⌋`` answered queries, clamped to
1..N−1 (never before the first query, never after the last), so the placement is a function of
the configuration only (several checks may share a place when c ≥ N). A check is a sub-query
of the query database whose one option is a labelled ``drift_shoulder`` while the other keeps
its lane (``LANE_KEEPING``). The database's drifts are mild (a third of the car over the line
for a moment), so a check shows its drifting option re-planned as a deep drift
(``app.driving.checkdrift``): over half of the car on the grey shoulder, past the solid white
line, for a second or more, inside the red dashed road edge. The participant is asked
``ROAD_QUESTION`` and the expected answer is the drifting option. The database sub-query of
each check is drawn from the participant's seed (a permutation of every suitable pair, so
participants see different checks where the database allows), and so is its screen side. A
check is a ``CheckAnswer`` row, never a ``ShownSubquery``: it never enters the likelihood or
the posterior.

**Comprehension check.** Built-in multiple-choice questions about the task (``COMPREHENSION``),
options shuffled per participant and attempt; a wrong answer shows the instructions again with
the questions' hints until ``comprehension_attempts`` run out.

**Flags** (``update_flags``): ``same_side``, ``too_fast`` and ``hidden_tab``, computed from the
sub-query answers and the per-trial events, stored in ``Participant.flags``.
"""

from __future__ import annotations

import statistics
from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.driving import checkdrift
from app.driving.clips import segment_clip
from app.driving.dynamics import ASPHALT_HALF_WIDTH, DT, STEPS, lateral_extent
from app.driving.features import scale_features
from app.driving.querydb import QueryDatabase
from app.driving.sampling import MANOEUVRES
from app.driving.scenarios import FAMILIES
from app.driving.tree import level, node_label
from app.study import seeds
from app.study.config import StudyConfig
from app.study.errors import BadInputError
from app.study.models import CheckAnswer, Participant, ShownSubquery, utcnow
from app.worlds.base import QueryDb
from app.worlds.registry import world_of_database

LANE_KEEPING = ("keep_lane", "speed_up", "brake", "follow")
"""Manoeuvres that keep the lane: the other option of an attention check."""
ROAD_QUESTION = "Which car drives over the solid white line onto the grey shoulder?"
ROAD_NOTE = (
    "This is a check question: watch your car (blue) in A and B. The dark grey road has a "
    "solid white line along each side; beyond it lies a light grey strip, the shoulder, which "
    "ends at a red dashed line. In one of A and B your car drives over the solid white line "
    "until more than half of it is on the light grey shoulder, then comes back; choose that one."
)
# The other option's car stays this far (road units) inside the solid white outer lane line.
MIN_INSIDE = 0.02
CLIP_MS = STEPS * DT * 1000.0  # a clip's length at normal speed (5 s)
MIN_SIDE_ANSWERS = 6
MIN_FAST_ANSWERS = 3
FLAG_RULES = ("same_side", "too_fast", "hidden_tab")
CHECK_RULES = {"attention": "attention_check", "comprehension": "comprehension_check"}
COMPREHENSION_WORLDS = ("driving",)
"""The worlds the built-in comprehension questions (``COMPREHENSION``) are written for."""


# --- attention checks -------------------------------------------------------------------------


def attention_placements(n_queries: int, checks: int) -> list[int]:
    """After how many answered queries each of ``checks`` attention checks is shown."""
    if checks <= 0 or n_queries < 2:
        return []
    return [min(n_queries - 1, max(1, (i + 1) * n_queries // (checks + 1))) for i in range(checks)]


@dataclass(frozen=True)
class CheckPair:
    """A database sub-query fit for an attention check: query, context node and the option
    ("A" = node 2p+1, "B" = 2p+2) that drives onto the shoulder."""

    db_query: int
    context: int
    expected: str


@lru_cache(maxsize=16)
def _pairs_of(checksum: str, db: QueryDatabase) -> tuple[CheckPair, ...]:  # noqa: ARG001
    drift = MANOEUVRES.index("drift_shoulder")
    keep = np.isin(db.manoeuvre, [MANOEUVRES.index(m) for m in LANE_KEEPING])
    labelled = []
    for p in range((db.n_nodes - 1) // 2):
        a, b = db.manoeuvre[:, 2 * p + 1], db.manoeuvre[:, 2 * p + 2]
        for q in np.flatnonzero((a == drift) & keep[:, 2 * p + 2]):
            labelled.append(CheckPair(int(q), p, "A"))
        for q in np.flatnonzero((b == drift) & keep[:, 2 * p + 1]):
            labelled.append(CheckPair(int(q), p, "B"))
    ordered = sorted(labelled, key=lambda c: (c.db_query, c.context))
    if not ordered:
        return ()
    visible = _visible(db, ordered)
    return tuple(c for c, ok in zip(ordered, visible, strict=True) if ok)


def _signed_outside(states: np.ndarray) -> np.ndarray:
    """How far each state's footprint reaches beyond the edge of the lanes (negative: inside)."""
    return np.abs(states[..., 0]) + lateral_extent(states[..., 2]) - ASPHALT_HALF_WIDTH


def _nodes(pair: CheckPair) -> tuple[int, int]:
    """(drifting node, lane-keeping node) of a check pair."""
    first, second = 2 * pair.context + 1, 2 * pair.context + 2
    return (first, second) if pair.expected == "A" else (second, first)


def _check_tree(db: QueryDatabase, pairs: list[CheckPair]):  # noqa: ANN202
    nodes = np.array([_nodes(c)[0] for c in pairs])
    queries = np.array([c.db_query for c in pairs])
    return checkdrift.check_trees(db, queries, np.array([c.context for c in pairs]), nodes)


def _visible(db: QueryDatabase, pairs: list[CheckPair]) -> np.ndarray:
    """Whether each pair makes a fair check: its re-planned deep drift is plain to see
    (``checkdrift.plain_drift``) and the other car stays MIN_INSIDE inside the lanes. The
    trajectories are simulated as the clips are, all queries in one batch."""
    tree = _check_tree(db, pairs)
    ok = np.zeros(len(pairs), dtype=bool)
    for i, c in enumerate(pairs):
        drifting, other = _nodes(c)
        plain = checkdrift.plain_drift(tree.ego_states[i, drifting], tree.env_states[i, drifting])
        inside = -_signed_outside(tree.ego_states[i, other]).max()
        ok[i] = bool(plain) and inside >= MIN_INSIDE
    return ok


@lru_cache(maxsize=256)
def _drift_clip(checksum: str, db: QueryDatabase, pair: CheckPair) -> dict:  # noqa: ARG001
    drifting, _ = _nodes(pair)
    tree = _check_tree(db, [pair])
    raw = tree.raw[0, drifting]
    extra = {
        "id": f"{pair.db_query}:{drifting}:check",
        "query": pair.db_query,
        "node": drifting,
        "label": node_label(drifting),
        "manoeuvre": "drift_shoulder",
        "check_drift": True,
    }
    return segment_clip(
        tree.ego_states[0, drifting],
        tree.env_states[0, drifting],
        raw,
        scale_features(raw, db.feature_mean, db.feature_std),
        feature_names=db.feature_names,
        scenario=FAMILIES[int(db.family[pair.db_query])],
        t0=level(drifting) * STEPS * DT,
        extra=extra,
    )


def check_drift_clip(db: QueryDatabase, db_query: int, context: int, expected: str) -> dict:
    """The clip an attention check shows for its drifting option (``expected``): the deep
    drift re-planned from the end of ``context`` (``app.driving.checkdrift``)."""
    return _drift_clip(db.checksum, db, CheckPair(int(db_query), int(context), expected))


def check_pairs(db: QueryDatabase) -> tuple[CheckPair, ...]:
    """Every sub-query of ``db`` whose one option is a labelled drift that makes a plain
    check drift and the other keeps its lane, in database order."""
    return _pairs_of(db.checksum, db)


def check_query_db(config: StudyConfig, db: QueryDb) -> None:
    """Raise BadInputError (field ``attention_checks``) if checks are asked for and ``db``'s
    world has none (issue 30: only driving has) or ``db`` has no sub-query to build them from;
    (field ``comprehension_check``) if the built-in questions, which are about driving, are
    asked for on another world's database."""
    world = world_of_database(db)
    if config.comprehension_check == "on" and world.name not in COMPREHENSION_WORLDS:
        raise BadInputError(
            f"comprehension_check: the built-in questions are about driving and the query "
            f"database is of the world {world.name!r} ({world.title}); set it to off",
            field="comprehension_check",
        )
    if config.attention_checks and not world.attention_checks:
        raise BadInputError(
            f"attention_checks: the query database's world {world.name!r} ({world.title}) has "
            "no attention checks; set attention_checks to 0",
            field="attention_checks",
        )
    if config.attention_checks and not check_pairs(db):
        raise BadInputError(
            "attention_checks: the query database has no sub-query whose one option is a "
            "labelled drift_shoulder manoeuvre (re-planned as a deep drift with over half of "
            "the car on the shoulder for a second) and the other keeps its lane; "
            "set attention_checks to 0 or use a driving query database",
            field="attention_checks",
        )


def attention_content(db: QueryDatabase, seed: int, check_index: int) -> dict:
    """What attention check ``check_index`` of the participant with ``seed`` shows:
    ``{"db_query", "context", "nodes", "left", "question", "expected"}``."""
    pairs = check_pairs(db)
    order = seeds.participant_rng(seed, seeds.PURPOSE_ATTENTION).permutation(len(pairs))
    pair = pairs[int(order[check_index % len(pairs)])]
    side = seeds.participant_rng(seed, seeds.PURPOSE_ATTENTION, check_index + 1).integers(2)
    return {
        "db_query": pair.db_query,
        "context": pair.context,
        "nodes": {"A": 2 * pair.context + 1, "B": 2 * pair.context + 2},
        "left": seeds.CHOICES[int(side)],
        "question": ROAD_QUESTION,
        "expected": pair.expected,
    }


def answered_checks(*, session: Session, participant_id: str, kind: str) -> list[CheckAnswer]:
    """The participant's check rows of ``kind`` in order."""
    stmt = select(CheckAnswer).where(
        CheckAnswer.participant_id == participant_id, CheckAnswer.kind == kind
    )
    return list(session.scalars(stmt.order_by(CheckAnswer.check_index)))


def due_attention_index(
    *, session: Session, participant: Participant, config: StudyConfig, done: int
) -> int | None:
    """The first attention check due (placed at or before ``done`` answered queries) and not
    answered yet, or None."""
    places = attention_placements(config.n_queries, config.attention_checks)
    if not places:
        return None
    rows = answered_checks(session=session, participant_id=participant.id, kind="attention")
    answered = {r.check_index for r in rows if r.answer is not None}
    return next((i for i, at in enumerate(places) if at <= done and i not in answered), None)


def shown_attention_check(
    *,
    session: Session,
    db: QueryDatabase,
    participant: Participant,
    config: StudyConfig,
    index: int,
) -> CheckAnswer:
    """The row of attention check ``index``, created (shown now) if it is not there yet."""
    stmt = select(CheckAnswer).where(
        CheckAnswer.participant_id == participant.id,
        CheckAnswer.kind == "attention",
        CheckAnswer.check_index == index,
    )
    row = session.scalars(stmt).one_or_none()
    if row is None:
        content = attention_content(db, participant.seed, index)
        places = attention_placements(config.n_queries, config.attention_checks)
        shown = {k: content[k] for k in ("context", "nodes", "left", "question")}
        row = CheckAnswer(
            participant_id=participant.id,
            kind="attention",
            check_index=index,
            after_query=places[index],
            db_query=content["db_query"],
            shown=shown,
            expected=content["expected"],
        )
        session.add(row)
        session.flush()
    return row


# --- comprehension check ----------------------------------------------------------------------


@dataclass(frozen=True)
class Question:
    """A built-in comprehension question: its id, text, options (id → text), the correct
    option and the hint shown after a wrong answer."""

    id: str
    text: str
    options: tuple[tuple[str, str], ...]
    correct: str
    hint: str


COMPREHENSION = (
    Question(
        "shown",
        "What does each question show you?",
        (
            ("continuations", "What happened so far, then two ways your car could go on"),
            ("maps", "Two maps of different routes to the same place"),
            ("photos", "Photos of two real cars to compare"),
        ),
        "continuations",
        "Each question first shows what happened so far, then two ways your car could "
        "continue, side by side.",
    ),
    Question(
        "choose",
        "What do you choose in each question?",
        (
            ("ride", "The car I would rather be driven in"),
            ("fastest", "Always the faster car"),
            ("first", "The clip that finished playing first"),
        ),
        "ride",
        "You choose the one you would rather be driven in: there is no right or wrong "
        "answer to that.",
    ),
    Question(
        "replay",
        "Can you watch the clips again before you choose?",
        (
            ("yes", "Yes, with the Replay buttons"),
            ("no", "No, each clip plays only once"),
        ),
        "yes",
        "You may replay the clips as often as you like before you choose.",
    ),
)


def comprehension_questions(seed: int, attempt: int) -> list[dict]:
    """The questions as shown on attempt ``attempt`` (options shuffled per participant and
    attempt): ``[{"id", "text", "options": [{"id", "text"}]}]``."""
    rng = seeds.participant_rng(seed, seeds.PURPOSE_COMPREHENSION, attempt)
    out = []
    for q in COMPREHENSION:
        order = rng.permutation(len(q.options))
        options = [{"id": q.options[i][0], "text": q.options[i][1]} for i in order]
        out.append({"id": q.id, "text": q.text, "options": options})
    return out


def check_comprehension_answers(answers: dict[str, str]) -> None:
    """Raise BadInputError unless ``answers`` answers every question with one of its options."""
    ids = [q.id for q in COMPREHENSION]
    if set(answers) != set(ids):
        raise BadInputError(
            f"answers must answer exactly the questions {', '.join(ids)}", field="answers"
        )
    for q in COMPREHENSION:
        if answers[q.id] not in dict(q.options):
            allowed = ", ".join(dict(q.options))
            raise BadInputError(f"answers.{q.id} must be one of {allowed}", field="answers")


# --- flags ------------------------------------------------------------------------------------


def _dicts(events: object) -> list[dict]:
    return [e for e in events if isinstance(e, dict)] if isinstance(events, list) else []


def _number(value: object) -> float | None:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    return float(value) if ok else None


def hidden_ms(events: object) -> float:
    """Milliseconds the page was hidden during one trial: the sum of each ``hidden`` event's
    time to the next ``visible`` one (``t_ms``); a trial ending hidden counts to its last
    event."""
    total, since, last = 0.0, None, 0.0
    for event in _dicts(events):
        t = _number(event.get("t_ms"))
        if t is None:
            continue
        last = max(last, t)
        if event.get("type") == "hidden" and since is None:
            since = t
        elif event.get("type") == "visible" and since is not None:
            total += max(0.0, t - since)
            since = None
    if since is not None:
        total += max(0.0, last - since)
    return total


def watched_ms(events: object) -> dict[str, float]:
    """Milliseconds each clip of a trial was watched (visible and playing), from its
    ``watched`` events (``{"type": "watched", "clip", "ms"}``)."""
    out: dict[str, float] = {}
    for event in _dicts(events):
        ms = _number(event.get("ms"))
        if event.get("type") == "watched" and isinstance(event.get("clip"), str) and ms is not None:
            out[event["clip"]] = out.get(event["clip"], 0.0) + ms
    return out


def compute_flags(
    *,
    answers: Iterable[ShownSubquery],
    trial_events: Iterable[object],
    config: StudyConfig,
    clip_ms: float | None = None,
) -> list[dict]:
    """The suspicious-pattern flags of a session, ``[{"flag", "detail"}]``.

    - ``same_side``: at least ``flag_same_side_share`` % of ≥ 6 sub-query answers on one side
      of the screen (the chosen option's side: ``left`` says which option was drawn left);
    - ``too_fast``: the median time from a sub-query shown to its answer (its events'
      ``choose`` time, scaled to normal clip speed) of ≥ 3 timed answers below the clips'
      length (what happened so far, then both options: 2 × ``clip_ms``, the study's clips at
      normal speed; None: driving's 5 s), or an answer sent before
      both options were watched to their end (its ``watched`` events);
    - ``hidden_tab``: the page hidden for more than ``flag_hidden_seconds`` in total.
    """
    answered = [a for a in answers if a.choice is not None]
    sided = [a for a in answered if a.choice != seeds.SAME]  # "about the same" has no side
    flags = []
    if len(sided) >= MIN_SIDE_ANSWERS:
        left = sum(1 for a in sided if a.choice == a.left)
        share = max(left, len(sided) - left) / len(sided)
        if share * 100 >= config.flag_same_side_share:
            side = "left" if left * 2 >= len(sided) else "right"
            flags.append(
                {
                    "flag": "same_side",
                    "detail": f"{share:.0%} of {len(sided)} answers on the {side}",
                }
            )
    trials = [(trial_ms(a.events), _speed(a.events)) for a in answered]
    timed = [(t, speed) for t, speed in trials if t is not None]
    clip_ms = CLIP_MS if clip_ms is None else clip_ms
    unwatched = sum(1 for a in answered if _unwatched(a.events, clip_ms))
    if len(timed) >= MIN_FAST_ANSWERS:
        median = statistics.median(t * speed for t, speed in timed)  # at normal speed
        clips = 2 * clip_ms
        if median < clips:
            detail = f"median time to answer {median:.0f} ms, below the clips' {clips:.0f} ms"
            flags.append({"flag": "too_fast", "detail": detail})
            unwatched = 0
    if unwatched:
        flags.append(
            {"flag": "too_fast", "detail": f"{unwatched} answers before both clips were watched"}
        )
    hidden = sum(hidden_ms(e) for e in trial_events) / 1000.0
    if hidden > config.flag_hidden_seconds:
        flags.append({"flag": "hidden_tab", "detail": f"page hidden {hidden:.0f} s during trials"})
    return flags


def trial_ms(events: object) -> float | None:
    """Milliseconds from a trial being shown to its answer (its ``choose`` event), or None."""
    for event in _dicts(events):
        if event.get("type") == "choose":
            return _number(event.get("t_ms"))
    return None


def _speed(events: object) -> float:
    """The clip speed a trial was played at (its ``shown`` event; 1 by default)."""
    for event in _dicts(events):
        speed = _number(event.get("speed")) if event.get("type") == "shown" else None
        if speed is not None and speed > 0:
            return speed
    return 1.0


def _unwatched(events: object, clip_ms: float = CLIP_MS) -> bool:
    """Whether an answer's events say an option (of ``clip_ms`` at normal speed) was not
    watched to its end (no ``watched`` entries: unknown, not flagged)."""
    watched = watched_ms(events)
    if not watched:
        return False
    full = 0.95 * clip_ms / _speed(events)
    return any(watched.get(o, 0.0) < full for o in ("A", "B"))


def set_flags(participant: Participant, raised: list[dict], *, rules: Iterable[str]) -> list[str]:
    """Replace the participant's flags of ``rules`` by ``raised`` (other flags, e.g. a
    failed check or monitoring's, are kept; a flag already raised keeps its time); return the
    names newly raised."""
    rules = set(rules)
    before = {f.get("flag"): f for f in participant.flags or [] if isinstance(f, dict)}
    kept = [
        f for f in participant.flags or [] if not isinstance(f, dict) or f.get("flag") not in rules
    ]
    now = utcnow().isoformat()
    fresh = []
    for flag in raised:
        old = before.get(flag["flag"])
        kept.append({**flag, "at": old["at"] if old and "at" in old else now})
        if old is None:
            fresh.append(flag["flag"])
    participant.flags = kept  # a new list: the JSON column sees the change
    return fresh


def add_flag(participant: Participant, flag: str, detail: str) -> None:
    """Append one flag (e.g. a failed check) to the participant's flags."""
    participant.flags = [
        *(participant.flags or []),
        {"flag": flag, "detail": detail, "at": utcnow().isoformat()},
    ]
