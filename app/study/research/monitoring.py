"""Monitoring a running study: time in the current step, idle and stuck participants, slow
rating items, the health of the planner and selection workers, server errors and a drop-off
funnel (issue 12, item 5; issue 27, item 3).

Everything is derived from stored data, so any server process reports the same: a
participant's progress from their answers (sub-queries, rating items, checks, consent), whether
their page is still open from ``last_seen_at`` (every participant request stamps it, the page's
heartbeat ``POST /participant/heartbeat`` included), the workers' health from the
``WorkerHeartbeat`` rows that every server process writes (``HeartbeatWriter``, started in the
app's lifespan) and the errors from ``ServerError`` rows (written by the web layer's 5xx
handler), plus this process's ``ErrorBacklog``: the requests a full disk refused and the errors
not stored yet.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import weakref
from collections.abc import Callable
from datetime import datetime, timedelta

from sqlalchemy import Engine, func, select
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.study.cohort import Cohort, cohort_filter, kind_of
from app.study.config import config_of
from app.study.models import (
    CheckAnswer,
    Participant,
    PracticeAnswer,
    RatingItem,
    ServerError,
    ShownSubquery,
    Study,
    WorkerHeartbeat,
    utcnow,
)

log = logging.getLogger(__name__)

HEARTBEAT_SECONDS = 5.0  # how often every server process writes its heartbeat rows
MISSED_BEATS = 3  # a server not seen for more than this many heartbeats is shown as not alive
TERMINAL_PHASES = ("done", "declined", "screened_out", "timed_out")
OUTCOMES = ("declined", "screened_out", "timed_out")
ROLES = ("server", "selection", "planner")
# The participant page beats every RDYN_PAGE_HEARTBEAT_SECONDS (default 20, at most 30: app.web.
# settings.PAGE_HEARTBEAT_MAX_SECONDS) while it is open and visible; a participant with no
# request for 3 beats of the longest period is idle: the page is closed or hidden.
IDLE_AFTER_S = 90.0
SLOW_ITEM_SECONDS = 2.0  # a rating item whose planning took longer is listed as slow
SLOW_ITEMS_LISTED = 20  # the monitoring page lists this many of them, slowest first
# The cohort of the monitoring page: real participants, the excluded ones included (a
# screened-out or timed-out participant always has an exclusion; monitoring is about them too).
MONITORING_COHORT = Cohort(kinds=("real",), include_excluded=True)


def _iso(moment: datetime | None) -> str | None:
    return None if moment is None else moment.isoformat()


def server_name() -> str:
    """This process: host and pid (one heartbeat row per server and role)."""
    return f"{socket.gethostname()}:{os.getpid()}"[:120]


# --- participants: progress, time in step, stuck ------------------------------------------


class Progress:
    """What one participant has reached, read from their stored rows."""

    def __init__(self) -> None:
        self.queries_shown = 0  # hierarchical queries shown (max query_index + 1)
        self.current_query: tuple[int, int] | None = None  # unanswered (query, sub-query)
        self.items_answered = 0
        self.items_stored = 0
        self.queries_answered = 0  # hierarchical queries with an answered sub-query
        self.pending_check: int | None = None  # an attention check shown and not answered
        self.practice = False
        self.last_progress: datetime | None = None
        self.slow_items: list[tuple[int, float]] = []  # (item_index, planning seconds)

    def saw(self, moment: datetime | None) -> None:
        """Take ``moment`` as a sign of progress (the latest one counts)."""
        if moment is not None and (self.last_progress is None or moment > self.last_progress):
            self.last_progress = moment


def progress_of(session: Session, people: list[Participant]) -> dict[str, Progress]:
    """Each participant's ``Progress`` (a few grouped queries for all of them)."""
    out = {p.id: Progress() for p in people}
    ids = list(out)
    if not ids:
        return out
    for p in people:
        out[p.id].saw(p.created_at)
        out[p.id].saw(p.consented_at)
        out[p.id].saw(p.step_started_at)
    rows = session.execute(
        select(
            ShownSubquery.participant_id,
            ShownSubquery.query_index,
            ShownSubquery.subquery,
            ShownSubquery.shown_at,
            ShownSubquery.answered_at,
        ).where(ShownSubquery.participant_id.in_(ids))
    )
    for pid, q, sub, shown, answered in rows:
        mine = out[pid]
        mine.queries_shown = max(mine.queries_shown, q + 1)
        mine.saw(shown)
        mine.saw(answered)
        if answered is None:
            mine.current_query = (q, sub)
        else:
            mine.queries_answered = max(mine.queries_answered, q + 1)
    items = session.execute(
        select(
            RatingItem.participant_id,
            RatingItem.item_index,
            RatingItem.seconds,
            RatingItem.created_at,
            RatingItem.answered_at,
        ).where(RatingItem.participant_id.in_(ids))
    )
    for pid, index, seconds, created, answered in items:
        out[pid].items_stored += 1
        out[pid].items_answered += answered is not None
        out[pid].saw(created)
        out[pid].saw(answered)
        if (seconds or 0.0) > SLOW_ITEM_SECONDS:
            out[pid].slow_items.append((index, float(seconds)))
    practice = session.execute(
        select(PracticeAnswer.participant_id, PracticeAnswer.created_at).where(
            PracticeAnswer.participant_id.in_(ids)
        )
    )
    for pid, created in practice:
        out[pid].practice = True
        out[pid].saw(created)
    checks = session.execute(
        select(
            CheckAnswer.participant_id,
            CheckAnswer.kind,
            CheckAnswer.check_index,
            CheckAnswer.shown_at,
            CheckAnswer.answered_at,
        ).where(CheckAnswer.participant_id.in_(ids))
    )
    for pid, kind, index, shown, answered in checks:
        out[pid].saw(shown)
        out[pid].saw(answered)
        if kind == "attention" and answered is None:
            pending = out[pid].pending_check
            out[pid].pending_check = index if pending is None else min(pending, index)
    for mine in out.values():
        mine.slow_items.sort()
    return out


def queries_reached(p: Participant, progress: Progress) -> int:
    """How many hierarchical queries were shown to the participant: those with an answer, and
    the unanswered one unless an attention check stands before it (the next query is stored
    when the previous one is answered, before a check due there is shown) or the session
    ended at a check (screened out)."""
    if p.phase == "screened_out" or progress.pending_check is not None:
        return progress.queries_answered
    return progress.queries_shown


def current_step(p: Participant, progress: Progress) -> str:
    """The participant's step in words: ``consent``, ``practice``, ``query 3.2``, ``rating 1``."""
    if p.phase == "learning":
        if progress.pending_check is not None:
            return f"attention check {progress.pending_check + 1}"
        if progress.current_query is not None:
            q, sub = progress.current_query
            return f"query {q + 1}.{sub}"
        return f"query {progress.queries_shown + 1}"
    if p.phase == "rating":
        return f"rating {progress.items_answered + 1}"
    return p.phase.replace("_", " ")


def participant_monitoring(
    p: Participant,
    progress: Progress,
    *,
    now: datetime,
    stuck_after: timedelta,
    idle_after: timedelta = timedelta(seconds=IDLE_AFTER_S),
) -> dict:
    """One active participant's row: step, time in it, last seen, alive or idle, stuck (alive
    with no progress for ``stuck_after``, in any step) and their slow rating items."""
    since = progress.last_progress or p.created_at
    in_step = max((now - since).total_seconds(), 0.0)
    seen = max((now - p.last_seen_at).total_seconds(), 0.0)
    # the page is open: a request (its heartbeat or any other) within the idle window
    alive = seen <= idle_after.total_seconds()
    return {
        "id": p.id,
        "external_id": p.external_id,
        "kind": kind_of(p),
        "condition": p.condition,
        "phase": p.phase,
        "step": current_step(p, progress),
        "step_since": since.isoformat(),
        "seconds_in_step": round(in_step, 1),
        "last_seen_at": _iso(p.last_seen_at),
        "seconds_since_seen": round(seen, 1),
        "alive": alive,
        "idle": not alive,
        "stuck": alive and in_step >= stuck_after.total_seconds(),
        "slow_items": len(progress.slow_items),
    }


def slow_items(people: list[Participant], progress: dict[str, Progress]) -> dict:
    """The rating items whose planning took more than ``SLOW_ITEM_SECONDS`` (stored
    ``seconds``): their count and the ``SLOW_ITEMS_LISTED`` slowest."""
    rows = [
        {
            "participant_id": p.id,
            "external_id": p.external_id,
            "item_index": index,
            "seconds": round(seconds, 2),
        }
        for p in people
        for index, seconds in progress[p.id].slow_items
    ]
    rows.sort(key=lambda row: -row["seconds"])
    return {
        "slow_item_seconds": SLOW_ITEM_SECONDS,
        "n_slow_items": len(rows),
        "slow_items": rows[:SLOW_ITEMS_LISTED],
    }


# --- the funnel -----------------------------------------------------------------------------


def funnel_steps(n_queries: int, n_ratings: int) -> list[str]:
    """The steps of the flow in order: joined … query 1..N, rating 1..R, done."""
    return [
        "joined",
        "consented",
        "instructions",
        "practice",
        *[f"query {i}" for i in range(1, n_queries + 1)],
        *[f"rating {i}" for i in range(1, n_ratings + 1)],
        "done",
    ]


def reached(p: Participant, progress: Progress, n_queries: int) -> int:
    """How many steps of ``funnel_steps`` the participant reached (1 = joined only)."""
    if p.phase == "done":
        return 10**6  # every step
    level = 1
    if p.consented_at is not None or p.phase in ("instructions", "practice", "learning", "rating"):
        level = 3  # consent leads straight to the instructions
    queries = queries_reached(p, progress)
    if progress.practice or p.phase == "practice" or queries:
        level = 4
    if queries:
        level = 4 + min(queries, n_queries)
    items = progress.items_answered + (
        p.phase == "rating" or progress.items_stored > progress.items_answered
    )
    if items:
        level = 4 + n_queries + items
    return level


def funnel(people: list[Participant], progress: dict[str, Progress], config) -> dict:  # noqa: ANN001
    """How many participants reached each step, and the outcomes (declined, screened out,
    timed out)."""
    n_queries = max([config.n_queries, *[c.get("n_queries") or 0 for c in config.conditions]])
    steps = funnel_steps(n_queries, config.n_ratings)
    levels = [reached(p, progress[p.id], n_queries) for p in people]
    counts = [sum(1 for lv in levels if lv > i) for i in range(len(steps))]
    total = len(people)
    return {
        "steps": [
            {"step": s, "reached": c, "fraction": (c / total) if total else 0.0}
            for s, c in zip(steps, counts, strict=True)
        ],
        "outcomes": {o: sum(1 for p in people if p.phase == o) for o in OUTCOMES},
        "total": total,
    }


# --- workers and errors ---------------------------------------------------------------------


def worker_health(session: Session, *, now: datetime, interval: float = HEARTBEAT_SECONDS) -> list:
    """Per server process and role: alive (seen within ``MISSED_BEATS`` heartbeats), queue
    length, the time of its last item and what else it reported."""
    rows = session.scalars(
        select(WorkerHeartbeat).order_by(WorkerHeartbeat.server, WorkerHeartbeat.role)
    )
    limit = MISSED_BEATS * interval
    return [
        {
            "server": r.server,
            "role": r.role,
            "alive": (now - r.alive_at).total_seconds() <= limit,
            "alive_at": _iso(r.alive_at),
            "seconds_since_seen": round(max((now - r.alive_at).total_seconds(), 0.0), 1),
            "queue_length": r.queue_length,
            "last_item_at": _iso(r.last_item_at),
            "detail": r.detail or {},
        }
        for r in rows
    ]


def error_counts(session: Session, *, slug: str | None, now: datetime) -> dict:
    """Server errors (5xx): in the last 24 h and in total, all and of this study's requests."""
    day = now - timedelta(hours=24)

    def count(*where) -> int:  # noqa: ANN002
        return int(session.scalar(select(func.count(ServerError.id)).where(*where)) or 0)

    last = session.scalars(select(ServerError).order_by(ServerError.at.desc()).limit(5))
    return {
        "last_24h": count(ServerError.at >= day),
        "total": count(),
        "study_last_24h": count(ServerError.study_slug == slug, ServerError.at >= day),
        "study_total": count(ServerError.study_slug == slug),
        "latest": [
            {"at": _iso(e.at), "path": e.path, "status": e.status, "detail": e.detail[:200]}
            for e in last
        ],
        # this process: requests a full disk refused, errors not stored yet
        "this_process": backlog_of(session.get_bind()).snapshot(),
    }


def record_error(
    sessions: sessionmaker[Session], *, path: str, status: int, detail: str, slug: str | None
) -> bool:
    """Store one server error in a session of its own (best effort: False if it failed; the
    error then waits in the database's ``backlog_of`` and is stored with the next one that
    can be)."""
    backlog = backlog_of(sessions.kw.get("bind"))
    backlog.add(path=path, status=status, detail=detail, slug=slug)
    return backlog.flush(sessions)


class ErrorBacklog:
    """This process's server errors not stored yet (the database could not take them: a full
    disk, an I/O error), oldest first and at most ``limit``, and its storage failures: how many
    and the last one. The monitoring page shows it (``error_counts``), the heartbeat stores
    the waiting errors once the database takes writes again (``flush``)."""

    def __init__(self, limit: int = 1000) -> None:
        self.limit = limit
        self._waiting: list[dict] = []
        self._lock = threading.Lock()
        self._flushing = threading.Lock()
        self.dropped = 0
        self.storage_failures = 0
        self.last_storage_failure: dict | None = None

    def add(self, *, path: str, status: int, detail: str, slug: str | None) -> None:
        """Keep an error to be stored (the oldest is dropped past ``limit``)."""
        row = {
            "at": utcnow(),
            "study_slug": (slug or None) and slug[:80],
            "path": path[:500],
            "status": status,
            "detail": detail[:2000],
        }
        with self._lock:
            self._waiting.append(row)
            if len(self._waiting) > self.limit:
                del self._waiting[0]
                self.dropped += 1

    def storage_failure(self, *, path: str, cause: str, slug: str | None) -> None:
        """Count a request that failed because the database could not store it, and keep its
        error (503) to be stored once it can."""
        log.warning("refused %s (503): %s; its transaction rolled back", path, cause)
        with self._lock:
            self.storage_failures += 1
            self.last_storage_failure = {"at": _iso(utcnow()), "path": path[:500], "cause": cause}
        self.add(path=path, status=503, detail=f"storage: {cause}", slug=slug)

    def flush(self, sessions: sessionmaker[Session]) -> bool:
        """Store the waiting errors in one transaction of their own; True if none is left
        (False, and they wait, if the database refused them)."""
        with self._flushing:  # one flush at a time: no error stored twice
            with self._lock:
                rows = list(self._waiting)
            if not rows:
                return True
            try:
                with sessions() as session:
                    session.add_all(ServerError(**row) for row in rows)
                    session.commit()
            except Exception as exc:  # noqa: BLE001 - never hide the error being reported
                log.warning("could not store %d server errors yet: %s", len(rows), exc)
                return False
            stored = {id(row) for row in rows}
            with self._lock:
                self._waiting = [row for row in self._waiting if id(row) not in stored]
                return not self._waiting

    def snapshot(self) -> dict:
        """What the monitoring page shows of this process."""
        with self._lock:
            return {
                "storage_failures": self.storage_failures,
                "last_storage_failure": self.last_storage_failure,
                "waiting": len(self._waiting),
                "dropped": self.dropped,
            }


_backlogs: weakref.WeakKeyDictionary[Engine, ErrorBacklog] = weakref.WeakKeyDictionary()
_backlogs_guard = threading.Lock()


def backlog_of(engine: Engine | None) -> ErrorBacklog:
    """This process's ``ErrorBacklog`` of the database of ``engine`` (one per engine: an app;
    a new one, kept nowhere, for None)."""
    if engine is None:
        return ErrorBacklog()
    with _backlogs_guard:
        backlog = _backlogs.get(engine)
        if backlog is None:
            backlog = _backlogs[engine] = ErrorBacklog()
        return backlog


# --- the whole page -------------------------------------------------------------------------


def study_monitoring(
    *,
    session: Session,
    study: Study,
    cohort: Cohort = MONITORING_COHORT,
    now: datetime | None = None,
) -> dict:
    """Return a study's monitoring: active participants (time in step, idle, stuck), slow
    rating items, the funnel, worker health and error counts."""
    now = now or utcnow()
    config = config_of(study)
    stuck_minutes = int(getattr(config, "stuck_minutes", 10) or 10)
    people = list(
        session.scalars(
            select(Participant)
            .where(Participant.study_id == study.id, cohort_filter(cohort))
            .order_by(Participant.created_at, Participant.id)
        )
    )
    progress = progress_of(session, people)
    after = timedelta(minutes=stuck_minutes)
    active = [
        participant_monitoring(p, progress[p.id], now=now, stuck_after=after)
        for p in people
        if p.phase not in TERMINAL_PHASES
    ]
    return {
        "generated_at": now.isoformat(),
        "cohort": {"kinds": list(cohort.kinds), "include_excluded": cohort.include_excluded},
        "stuck_minutes": stuck_minutes,
        "idle_after_seconds": IDLE_AFTER_S,
        "active": active,
        "n_stuck": sum(1 for row in active if row["stuck"]),
        "n_idle": sum(1 for row in active if row["idle"]),
        **slow_items(people, progress),
        "funnel": funnel(people, progress, config),
        "workers": worker_health(session, now=now),
        "heartbeat_seconds": HEARTBEAT_SECONDS,
        "errors": error_counts(session, slug=study.slug, now=now),
    }


# --- heartbeats -----------------------------------------------------------------------------


Report = Callable[[], dict[str, dict]]  # role -> {"queue_length", "last_item_at", "detail"}


def process_report(resources, server: dict | None = None) -> dict[str, dict]:  # noqa: ANN001
    """What this process's heartbeat rows say: the server itself (``server``: more detail,
    e.g. its count of 503 answers for a busy database), the selection workers (selections
    waiting or running, the last one's time) and the planner (rating items waiting or being
    planned, here and in the runtime's background planner, the last one's time)."""
    planner = resources.background
    stats = resources.activity()
    planner_queue = stats["plans_in_flight"]
    last_plan = stats["last_plan_at"]
    detail: dict = {"workers": resources.planner_workers, "background": planner is not None}
    if planner is not None:
        planner_queue += planner.queue_length()
        detail["prepared"] = dict(planner.prepared_counts())
        last_plan = max((t for t in (last_plan, planner.last_prepared_at) if t), default=None)
    return {
        "server": {"queue_length": 0, "detail": {"pid": os.getpid(), **(server or {})}},
        "selection": {
            "queue_length": stats["selections_in_flight"],
            "last_item_at": stats["last_selection_at"],
            "detail": {
                "workers": resources.selection_workers,
                "learning_workers": resources.learning_workers,
            },
        },
        "planner": {"queue_length": planner_queue, "last_item_at": last_plan, "detail": detail},
    }


class HeartbeatWriter:
    """A daemon thread that upserts this process's ``WorkerHeartbeat`` rows (one per role)
    every ``interval`` seconds, with what ``report`` says about its queues."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        report: Report,
        *,
        interval: float = HEARTBEAT_SECONDS,
        server: str | None = None,
    ) -> None:
        self._sessions, self._report, self.interval = sessions, report, interval
        self.server = server or server_name()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rdyn-heartbeat", daemon=True)
        self.beats = 0

    def start(self) -> HeartbeatWriter:
        """Beat once now, in the caller (so the rows exist before the server answers its
        first request), then every ``interval`` seconds in the thread."""
        self._beat_safely()
        self._thread.start()
        return self

    def _beat_safely(self) -> None:
        try:
            self.beat()
        except OperationalError as exc:  # e.g. the database restarts: a line, not a trace
            reason = str(exc.orig or exc).splitlines()[0]
            log.warning("heartbeat failed (database error; the next beat retries): %s", reason)
        except Exception:  # noqa: BLE001 - a missed beat; the next one may succeed
            log.warning("heartbeat failed", exc_info=True)

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._beat_safely()

    def beat(self) -> None:
        """Write one heartbeat per role now."""
        reports = self._report()
        now = utcnow()
        for role, data in reports.items():
            self._upsert(role, data, now)
        self.beats += 1
        backlog_of(self._sessions.kw.get("bind")).flush(self._sessions)  # what was not stored

    def _upsert(self, role: str, data: dict, now: datetime) -> None:
        for _attempt in range(2):
            with self._sessions() as session:
                row = session.scalars(
                    select(WorkerHeartbeat).where(
                        WorkerHeartbeat.server == self.server, WorkerHeartbeat.role == role
                    )
                ).one_or_none()
                if row is None:
                    row = WorkerHeartbeat(server=self.server, role=role)
                    session.add(row)
                row.alive_at = now
                row.queue_length = int(data.get("queue_length") or 0)
                row.last_item_at = data.get("last_item_at")
                row.detail = data.get("detail") or {}
                try:
                    session.commit()
                    return
                except IntegrityError:  # another thread inserted it first: update it
                    session.rollback()

    def close(self) -> None:
        """Stop the thread (it finishes the beat it is writing)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
