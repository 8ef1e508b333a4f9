"""Long-format exports of a study: participants, sub-queries, ratings, posteriors (CSV / JSON).

One row per event. Rows are produced page by page (``PAGE`` participants per short
transaction): on SQLite every transaction takes the write lock (``BEGIN IMMEDIATE``), so a
single transaction held open while a slow client downloads would stall the participants.
Posterior means and sds are of the modes in the one naming the product reports
(``snapshots.named``), each with its ``naming_certainty``; the stored samples stay as they are.
The summary's model evidence of a participant stored before it was computed at the end of
learning is computed on its first export and stored (``research.evidence``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Iterator
from datetime import datetime

import numpy as np
from sqlalchemy import select, tuple_
from sqlalchemy.orm import Session, sessionmaker

from app.core.naming import NamedPosterior
from app.study import seeds
from app.study.cohort import REAL, Cohort, cohort_filter, is_completed, kind_of
from app.study.config import config_of, participant_config
from app.study.errors import NotFoundError
from app.study.learning import snapshots
from app.study.learning.runtime import LearningRuntime
from app.study.models import (
    CheckAnswer,
    Exclusion,
    Participant,
    PosteriorSnapshot,
    QuerySelection,
    Rating,
    RatingItem,
    ShownSubquery,
    Study,
)
from app.study.research import admin, evidence
from app.study.session.flow import screen_label
from app.worlds.base import QueryDb

KINDS = ("participants", "subqueries", "ratings", "posteriors", "events", "summary", "checks")
LONG_KINDS = KINDS[:4]  # the dashboard's long-format exports, as before issue 12
FORMATS = ("csv", "json")
PAGE = 50
RECRUITER_KEYS = ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "workerId", "assignmentId", "hitId")
PARTICIPANT_COLUMNS = [
    "study",
    "config_version",
    "participant_id",
    "external_id",
    *RECRUITER_KEYS,
    "condition",
    "simulated",
    "kind",
    "excluded",
]


class Export:
    """One export of one study: its columns and a generator of its rows."""

    def __init__(
        self,
        *,
        sessions: sessionmaker[Session],
        resources: LearningRuntime,
        study: Study,
        kind: str,
    ) -> None:
        if kind not in KINDS:
            raise NotFoundError(f"unknown export {kind!r} ({', '.join(KINDS)})")
        self.sessions, self.kind, self.resources = sessions, kind, resources
        self.slug, self.study_id = study.slug, study.id
        self.config = config_of(study)
        self.spec = self.config.model_spec()
        self.db: QueryDb = resources.query_db(self.config)
        self.features = list(self.db.feature_names)
        self.params = named_parameters(self.spec.parameter_names(), self.features)

    def columns(self) -> list[str]:
        """The column names of this export, in order."""
        extra = {
            "participants": [
                "phase",
                "state",
                "completed",
                "seed",
                "user_agent",
                "completion_code",
                "queries_answered",
                "learning_stop",
                "created_at",
                "consented_at",
                "finished_at",
                "last_seen_at",
            ],
            "subqueries": self._subquery_columns(),
            "ratings": [
                "item_index",
                "db_query",
                "clip_id",
                "position",
                "variant",
                *[f"w_{f}" for f in self.features],
                "rating",
                "rt_ms",
                "shown_at",
                "answered_at",
                "planning_seconds",
                "item_passed",
                "item_redraws",
                "item_demos",
            ],
            "posteriors": [
                "iteration",
                "n_samples",
                "seconds",
                *[f"mean_{p}" for p in self.params],
                *[f"sd_{p}" for p in self.params],
                "naming_certainty",
                "diagnostics",
                "created_at",
            ],
            "events": list(EVENT_COLUMNS),
            "summary": self._summary_columns(),
            "checks": list(CHECK_COLUMNS),
        }[self.kind]
        return PARTICIPANT_COLUMNS + extra

    def variants(self) -> list[str]:
        """The rating variants a k-mode study's items can show, in order."""
        k = self.config.modes
        return (
            [f"w{j}" for j in range(1, k + 1)]
            + [f"w{j}_perturbed" for j in range(1, k + 1)]
            + ["random"]
        )

    def _summary_columns(self) -> list[str]:
        return [
            "phase",
            "state",
            "completed",
            "started_at",
            "consented_at",
            "finished_at",
            "total_seconds",
            "queries_answered",
            "learning_stop",
            "posterior_iteration",
            *[f"mean_{p}" for p in self.params],
            *[f"sd_{p}" for p in self.params],
            "naming_certainty",
            *evidence.COLUMNS,
            *[f"rating_mean_{v}" for v in self.variants()],
            "checks_passed",
            "checks_failed",
            "comprehension_attempts",
            "flags",
            "exclusion_rule",
            "exclusion_reason",
        ]

    def _subquery_columns(self) -> list[str]:
        clips = []
        for role in ("context", "a", "b"):
            clips += [f"{role}_clip", *[f"{role}_{f}" for f in self.features]]
        return [
            "query_index",
            "subquery",
            "db_query",
            *clips,
            "left",
            "choice",
            "choice_on_screen",
            "chosen_clip",
            "rt_ms",
            "replays",
            "shown_at",
            "answered_at",
            "acquisition",
            "selection_score",
            "selection_seconds",
            *[f"before_{p}" for p in self.params],
            *[f"after_{p}" for p in self.params],
            "before_naming_certainty",
            "after_naming_certainty",
        ]

    def rows(self, cohort: Cohort | bool | None = REAL) -> Iterator[dict]:
        """Every row of the ``cohort``'s participants, oldest first (a short transaction per
        page). A bool or None is the pre-issue-12 ``simulated`` filter (False: real only,
        True: simulated only, None: both)."""
        cohort = _as_cohort(cohort)
        after: tuple | None = None
        while True:
            with self.sessions() as session:
                stmt = select(Participant).where(
                    Participant.study_id == self.study_id, cohort_filter(cohort)
                )
                if after is not None:
                    stmt = stmt.where(tuple_(Participant.created_at, Participant.id) > after)
                order = (Participant.created_at, Participant.id)
                page = list(session.scalars(stmt.order_by(*order).limit(PAGE)))
                exclusions = _exclusions(session, [p.id for p in page])
                chunk = [row for p in page for row in self._rows_of(session, p, exclusions)]
                session.rollback()
            yield from chunk
            if len(page) < PAGE:
                return
            after = (page[-1].created_at, page[-1].id)

    def _rows_of(self, session: Session, p: Participant, exclusions: dict) -> list[dict]:
        base = {
            "study": self.slug,
            "config_version": p.config_version,
            "participant_id": p.id,
            "external_id": p.external_id,
            **{key: (p.params or {}).get(key) for key in RECRUITER_KEYS},
            "condition": p.condition,
            "simulated": p.simulated,
            "kind": kind_of(p),
            "excluded": p.id in exclusions,
        }
        return getattr(self, f"_{self.kind}")(
            session, p, {**base, "_exclusion": exclusions.get(p.id)}
        )

    def _participants(self, session: Session, p: Participant, base: dict) -> list[dict]:
        answered = session.scalars(
            select(ShownSubquery).where(
                ShownSubquery.participant_id == p.id, ShownSubquery.choice.is_not(None)
            )
        ).all()
        done = sum(1 for r in answered if r.subquery == self.config.subqueries)
        row = {
            "phase": p.phase,
            "state": admin.participant_state(p),
            "completed": is_completed(p, excluded=base["excluded"]),
            "seed": p.seed,
            "user_agent": p.user_agent,
            "completion_code": p.completion_code,
            "queries_answered": done,
            "learning_stop": p.learning_stop,  # why the stopping rule ended learning early
            "created_at": p.created_at,
            "consented_at": p.consented_at,
            "finished_at": p.finished_at,
            "last_seen_at": p.last_seen_at,
        }
        return [{**base, **row}]

    def _named(self, session: Session, p: Participant) -> dict[int, NamedPosterior]:
        """The participant's posterior after each stored iteration, in the reported naming."""
        stmt = select(PosteriorSnapshot).where(PosteriorSnapshot.participant_id == p.id)
        return {snap.iteration: snapshots.named(snap, self.spec) for snap in session.scalars(stmt)}

    def _clip(self, role: str, q: int, node: int) -> dict:
        values = self.db.features[q, node]
        named = {f"{role}_{f}": float(v) for f, v in zip(self.features, values, strict=True)}
        return {f"{role}_clip": f"{q}:{node}", **named}

    def _subqueries(self, session: Session, p: Participant, base: dict) -> list[dict]:
        named = self._named(session, p)
        chosen = {
            s.query_index: s
            for s in session.scalars(
                select(QuerySelection).where(QuerySelection.participant_id == p.id)
            )
        }
        stmt = select(ShownSubquery).where(ShownSubquery.participant_id == p.id)
        stmt = stmt.order_by(ShownSubquery.query_index, ShownSubquery.subquery)
        out = []
        for r in session.scalars(stmt):
            sel = chosen.get(r.query_index)
            before, after = named.get(r.query_index), named.get(r.query_index + 1)
            option = r.choice and seeds.continued_option(
                p.seed, r.query_index, r.subquery, r.choice
            )
            node = {"A": r.node_a, "B": r.node_b}.get(option or "")
            out.append(
                {
                    **base,
                    "query_index": r.query_index,
                    "subquery": r.subquery,
                    "db_query": r.db_query,
                    **self._clip("context", r.db_query, r.context_node),
                    **self._clip("a", r.db_query, r.node_a),
                    **self._clip("b", r.db_query, r.node_b),
                    "left": r.left,
                    "choice": r.choice,
                    "choice_on_screen": r.choice and screen_label(r.choice, r.left),
                    "chosen_clip": None if node is None else f"{r.db_query}:{node}",
                    "rt_ms": r.rt_ms,
                    "replays": r.replays,
                    "shown_at": r.shown_at,
                    "answered_at": r.answered_at,
                    "acquisition": sel.acquisition if sel else None,
                    "selection_score": sel.score if sel else None,
                    "selection_seconds": sel.seconds if sel else None,
                    **self._stats("before", _mean(before)),
                    **self._stats("after", _mean(after)),
                    "before_naming_certainty": _certainty(before),
                    "after_naming_certainty": _certainty(after),
                }
            )
        return out

    def _ratings(self, session: Session, p: Participant, base: dict) -> list[dict]:
        stmt = select(RatingItem).where(RatingItem.participant_id == p.id)
        out, previous_answer = [], None
        for item in session.scalars(stmt.order_by(RatingItem.item_index)):
            # an item planned ahead was shown when the one before it was answered
            shown_at = item.created_at
            if previous_answer is not None and previous_answer > shown_at:
                shown_at = previous_answer
            previous_answer = item.answered_at
            position = {clip["id"]: i for i, clip in enumerate(item.clips)}
            planning = _planning_columns(item)
            for rating in item.ratings:
                w = item.variants.get(rating.clip_id, {}).get("w") or [None] * len(self.features)
                row = {
                    "item_index": item.item_index,
                    "db_query": item.db_query,
                    "clip_id": rating.clip_id,
                    "position": position.get(rating.clip_id),
                    "variant": rating.variant,
                    **{f"w_{f}": v for f, v in zip(self.features, w, strict=True)},
                    "rating": rating.value,
                    "rt_ms": item.rt_ms,
                    "shown_at": shown_at,
                    "answered_at": item.answered_at,
                    **planning,
                }
                out.append({**base, **row})
        return out

    def _posteriors(self, session: Session, p: Participant, base: dict) -> list[dict]:
        stmt = select(PosteriorSnapshot).where(PosteriorSnapshot.participant_id == p.id)
        out = []
        for snap in session.scalars(stmt.order_by(PosteriorSnapshot.iteration)):
            named = snapshots.named(snap, self.spec)
            row = {
                "iteration": snap.iteration,
                "n_samples": snap.n_samples,
                "seconds": snap.seconds,
                **self._stats("mean", named.mean()),
                **self._stats("sd", named.sd()),
                "naming_certainty": named.certainty,
                "diagnostics": snap.diagnostics,
                "created_at": snap.created_at,
            }
            out.append({**base, **row})
        return out

    def _events(self, session: Session, p: Participant, base: dict) -> list[dict]:
        trials: list[tuple[str, int, int | None, list | None]] = []
        stmt = select(ShownSubquery).where(ShownSubquery.participant_id == p.id)
        for r in session.scalars(stmt.order_by(ShownSubquery.query_index, ShownSubquery.subquery)):
            trials.append(("subquery", r.query_index, r.subquery, r.events))
        checks = select(CheckAnswer).where(CheckAnswer.participant_id == p.id)
        for c in session.scalars(checks.order_by(CheckAnswer.kind, CheckAnswer.check_index)):
            trials.append((c.kind, c.check_index, None, c.events))
        items = select(RatingItem).where(RatingItem.participant_id == p.id)
        for item in session.scalars(items.order_by(RatingItem.item_index)):
            trials.append(("rating", item.item_index, None, item.events))
        return [
            {**base, **event_row(kind, index, sub, i, event)}
            for kind, index, sub, events in trials
            for i, event in enumerate(events or [])
        ]

    def _summary(self, session: Session, p: Participant, base: dict) -> list[dict]:
        [row] = self._participants(session, p, base)
        final = session.scalars(
            select(PosteriorSnapshot)
            .where(PosteriorSnapshot.participant_id == p.id)
            .order_by(PosteriorSnapshot.iteration.desc())
            .limit(1)
        ).first()
        named = None if final is None else snapshots.named(final, self.spec)
        allowed = participant_config(p).comprehension_attempts
        checks = check_tally(session=session, participant_id=p.id, allowed_attempts=allowed)
        exclusion: Exclusion | None = base.get("_exclusion")
        started, finished = p.created_at, p.finished_at
        total = None if finished is None else (finished - started).total_seconds()
        summary = {
            "started_at": started,
            "total_seconds": total,
            "posterior_iteration": None if final is None else final.iteration,
            **self._stats("mean", _mean(named)),
            **self._stats("sd", None if named is None else named.sd()),
            "naming_certainty": _certainty(named),
            **evidence.columns(
                evidence.participant_evidence(
                    session=session, participant=p, resources=self.resources
                )
            ),
            **self._rating_means(session, p),
            **checks,
            "flags": sorted({str(f.get("flag")) for f in (p.flags or []) if isinstance(f, dict)}),
            "exclusion_rule": exclusion.rule if exclusion else None,
            "exclusion_reason": exclusion.reason if exclusion else None,
        }
        return [{**row, **summary}]

    def _checks(self, session: Session, p: Participant, base: dict) -> list[dict]:
        stmt = select(CheckAnswer).where(CheckAnswer.participant_id == p.id)
        rows = session.scalars(stmt.order_by(CheckAnswer.kind, CheckAnswer.check_index))
        return [{**base, **check_row(c)} for c in rows]

    def _stats(self, prefix: str, values: np.ndarray | None) -> dict:
        if values is None:
            return {f"{prefix}_{p}": None for p in self.params}
        return {f"{prefix}_{p}": float(v) for p, v in zip(self.params, values, strict=True)}

    def _rating_means(self, session: Session, p: Participant) -> dict:
        stmt = (
            select(Rating.variant, Rating.value)
            .join(RatingItem, Rating.item_id == RatingItem.id)
            .where(RatingItem.participant_id == p.id)
        )
        values: dict[str, list[int]] = {}
        for variant, value in session.execute(stmt):
            values.setdefault(variant, []).append(value)
        return {
            f"rating_mean_{v}": float(np.mean(values[v])) if v in values else None
            for v in self.variants()
        }


CHECK_COLUMNS = (
    "check_kind",
    "check_index",
    "attempt",
    "after_query",
    "db_query",
    "context_node",
    "question",
    "left",
    "expected",
    "expected_on_screen",
    "answer",
    "answer_on_screen",
    "correct",
    "rt_ms",
    "shown_at",
    "answered_at",
)


def check_row(c: CheckAnswer) -> dict:
    """One row of the checks table: an attention check or a comprehension question as shown,
    what was expected and answered (an attention check's options both as the tree option and
    as labelled on screen), whether it was right, and when."""
    shown = c.shown or {}
    attention = c.kind == "attention"
    left = shown.get("left") if attention else None

    def on_screen(option: str | None) -> str | None:
        return None if option is None or left not in ("A", "B") else screen_label(option, left)

    return {
        "check_kind": c.kind,
        "check_index": c.check_index,
        "attempt": 0 if attention else shown.get("attempt"),
        "after_query": c.after_query,
        "db_query": c.db_query,
        "context_node": shown.get("context") if attention else None,
        "question": shown.get("question"),
        "left": left,
        "expected": c.expected,
        "expected_on_screen": on_screen(c.expected) if attention else None,
        "answer": c.answer,
        "answer_on_screen": on_screen(c.answer) if attention else None,
        "correct": c.passed,
        "rt_ms": c.rt_ms,
        "shown_at": c.shown_at,
        "answered_at": c.answered_at,
    }


def check_tally(*, session: Session, participant_id: str, allowed_attempts: int) -> dict:
    """``checks_passed`` / ``checks_failed`` count checks, not questions × attempts: each
    answered attention check once (it has no retry); the comprehension check once, passed
    when an attempt had every question right, failed when ``allowed_attempts`` attempts were
    made without one (a retry still open: neither). ``comprehension_attempts``: attempts
    made (0: none)."""
    rows = session.scalars(
        select(CheckAnswer).where(
            CheckAnswer.participant_id == participant_id, CheckAnswer.answer.is_not(None)
        )
    ).all()
    attention = [bool(r.passed) for r in rows if r.kind == "attention"]
    attempts: dict[int, list[bool]] = {}
    for r in rows:
        if r.kind == "comprehension":
            attempts.setdefault(int((r.shown or {}).get("attempt", 0)), []).append(bool(r.passed))
    passed = any(all(v) for v in attempts.values())
    failed = bool(attempts) and not passed and len(attempts) >= allowed_attempts
    return {
        "checks_passed": attention.count(True) + int(passed),
        "checks_failed": attention.count(False) + int(failed),
        "comprehension_attempts": len(attempts),
    }


def named_parameters(names: list[str], features: list[str]) -> list[str]:
    """The model's parameter names with each feature index replaced by the feature's name
    (``w1[0]`` → ``w1[road_boundary]``, ``alpha1[4]`` → ``alpha1[heading]``); the index stays
    when the query database's names are not usable (missing, repeated or with brackets)."""
    usable = len(set(features)) == len(features) and all(
        f and not set(f) & set("[]") for f in features
    )

    def name(found: re.Match) -> str:
        i = int(found[1])
        return f"[{features[i]}]" if usable and i < len(features) else found[0]

    return [re.sub(r"\[(\d+)\]$", name, n) for n in names]


EVENT_COLUMNS = (
    "trial_kind",
    "trial_index",
    "subquery",
    "event_index",
    "event_type",
    "t_ms",
    "extra",
)
EVENT_TIME_KEYS = ("t_ms", "t")


def event_row(kind: str, index: int, subquery: int | None, i: int, event: object) -> dict:
    """One row of the events log: the trial (kind, index, sub-query), the event's place in
    it, its type, its time in ms since the trial was shown, and any other fields as JSON."""
    data = dict(event) if isinstance(event, dict) else {"value": event}
    kind_of_event = data.pop("type", None)
    t_ms = next((data.pop(k) for k in EVENT_TIME_KEYS if k in data), None)
    return {
        "trial_kind": kind,
        "trial_index": index,
        "subquery": subquery,
        "event_index": i,
        "event_type": None if kind_of_event is None else str(kind_of_event),
        "t_ms": t_ms if isinstance(t_ms, (int, float)) and not isinstance(t_ms, bool) else None,
        "extra": json.dumps(data, sort_keys=True) if data else None,
    }


def _mean(named: NamedPosterior | None) -> np.ndarray | None:
    return None if named is None else named.mean()


def _certainty(named: NamedPosterior | None) -> float | None:
    return None if named is None else named.certainty


def _exclusions(session: Session, ids: list[str]) -> dict[str, Exclusion]:
    """The exclusion of each of ``ids`` that has one."""
    if not ids:
        return {}
    rows = session.scalars(select(Exclusion).where(Exclusion.participant_id.in_(ids)))
    return {row.participant_id: row for row in rows}


def _as_cohort(cohort: Cohort | bool | None) -> Cohort:
    if isinstance(cohort, Cohort):
        return cohort
    if cohort is None:
        return Cohort(kinds=("real", "simulated"))
    return Cohort(kinds=("simulated",)) if cohort else REAL


def _plain(value: object) -> object:
    if isinstance(value, datetime):
        return value.isoformat()  # ISO 8601 with its zone (+00:00), also from SQLite
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def csv_lines(columns: list[str], rows: Iterator[dict]) -> Iterator[str]:
    """The CSV text of ``rows`` (header first), a line at a time; JSON values as JSON text."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\r\n")  # RFC 4180; a CR in a cell is quoted too

    def flush() -> str:
        text = buf.getvalue()
        buf.seek(0)
        buf.truncate()
        return text

    writer.writerow([spreadsheet_safe(c) for c in columns])
    yield flush()
    for row in rows:
        cells = []
        for c in columns:
            v = _plain(row.get(c))
            cells.append(json.dumps(v) if isinstance(v, (dict, list)) else v)
        writer.writerow(["" if v is None else spreadsheet_safe(v) for v in cells])
        yield flush()


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def _planning_columns(item: RatingItem) -> dict:
    """What planning a rating item did (its ``planning`` record; None before migration 0007)."""
    record = item.planning or {}
    attempts = record.get("attempts") or []
    redraws = sum(sum(a.get("redrawn", {}).values()) for a in attempts)
    return {
        "planning_seconds": item.seconds,
        "item_passed": record.get("passed"),
        "item_redraws": redraws if record else None,
        "item_demos": len(attempts) if record else None,
    }


def spreadsheet_safe(value: object) -> object:
    """A CSV cell a spreadsheet will not run: text starting with ``= + - @``, tab or carriage
    return gets a leading ``'`` (OWASP's CSV-injection advice). Numbers stay numbers; the JSON
    export keeps every raw value."""
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def json_chunks(columns: list[str], rows: Iterator[dict]) -> Iterator[str]:
    """A JSON array of row objects (keys in column order), a row at a time."""
    yield "["
    for i, row in enumerate(rows):
        obj = {c: _plain(row.get(c)) for c in columns}
        yield ("," if i else "") + "\n" + json.dumps(obj)
    yield "\n]\n"
