"""A participant's turn: the locks, in their order, and the commit–work–apply loop.

The one place that says in what order an action and its numerical follow-up run, used by the
request path (``Turn.act``, called by ``app.web.deps.Actor``) and by background planning
(``app.study.session.background``):

1. take the participant's per-process lock (``LearningRuntime.locks``: threads of one process
   queue here), then the database-wide lock (``db.participant_lock``: PostgreSQL advisory lock; on
   SQLite ``BEGIN IMMEDIATE`` serialises writers), and reload the participant;
2. the action's own transaction is committed **before any posterior work**;
3. ``steps.pending_work`` reads what the next step needs in the action's transaction; if
   there is work, that transaction commits, ``steps.compute`` runs with no transaction open
   and ``steps.apply`` stores its rows in a new transaction (skipping rows already there),
   and so on until nothing is pending; the state is read in the last of these transactions.

The participant's configuration is parsed once per turn (``Turn.config``), and once per
request (the request's, passed to ``Turn.act``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from sqlalchemy.orm import Session, joinedload, sessionmaker

from app.study import faults
from app.study.config import StudyConfig, participant_config
from app.study.db import participant_lock
from app.study.learning import steps
from app.study.learning.runtime import Hold, LearningRuntime
from app.study.models import Participant
from app.study.session import flow
from app.study.session.state import get_state

log = logging.getLogger(__name__)

MAX_FOLLOW_UPS = 4
# BackgroundPlanner.schedule: (participant id, urgent=...) -> None
Schedule = Callable[..., None]
# a ``flow`` action: (session=, participant=, config=, **its fields) -> None
Action = Callable[..., None]


@contextmanager
def locked(session: Session, participant_id: str, hold: Hold) -> Iterator[Participant | None]:
    """Hold both of the participant's locks (per-process first, then the database's) and yield
    the participant freshly loaded (None if deleted)."""
    with hold(participant_id), participant_lock(session, participant_id):
        session.expire_all()
        # with its study (the configuration): one statement, not a lazy load after it
        yield session.get(
            Participant,
            participant_id,
            options=[joinedload(Participant.study)],
            populate_existing=True,  # the options apply to an object already in the session
        )


@dataclass
class Turn:
    """One participant's turn: their session, their configuration parsed once, the resources."""

    session: Session
    participant: Participant
    resources: LearningRuntime
    config: StudyConfig
    deadline_at: float | None = None  # monotonic end of ``settle``'s waiting (step_deadline)

    @classmethod
    def of(cls, session: Session, participant: Participant, resources: LearningRuntime) -> Turn:
        """The turn of ``participant`` (its configuration parsed here, once)."""
        return cls(session, participant, resources, participant_config(participant))

    @classmethod
    def act(
        cls,
        session: Session,
        participant_id: str,
        resources: LearningRuntime,
        action: Action | None = None,
        /,
        *,
        config: StudyConfig | None = None,
        **fields: object,
    ) -> dict:
        """Run a participant's action: take both locks, run ``action`` (a ``flow`` action,
        with the turn's configuration; None: only read the state), then ``settle`` with the
        runtime's background planner, if any; return the state.

        ``config``: the participant's configuration when the caller has parsed it already
        (the request, once per request); None: parsed here, once."""
        with locked(session, participant_id, resources.locks.hold) as participant:
            participant = participant or session.get_one(Participant, participant_id)
            turn = cls(session, participant, resources, config or participant_config(participant))
            if action is not None:
                action(session=session, participant=participant, config=turn.config, **fields)
            background = resources.background
            return turn.settle(background=None if background is None else background.schedule)

    def pending(self, *, ahead: bool = False) -> steps.UpdateWork | steps.RatingWork | None:
        """The numerical work the next step needs (``steps.pending_work``)."""
        return steps.pending_work(
            session=self.session, participant=self.participant, ahead=ahead, config=self.config
        )

    def apply(self, result: steps.Result) -> None:
        """Store computed rows (``steps.apply``)."""
        steps.apply(
            session=self.session, participant=self.participant, result=result, config=self.config
        )

    def settle(self, *, background: Schedule | None = None) -> dict:
        """Check for pending numerical work, do it with no transaction open (the action is
        committed first), and return the participant's state, committed.

        The pending check and the state share the transaction of the action (or of the
        last stored result): a request that needs no numerical work is one transaction
        after authentication. A selected query's clips are simulated right after the
        computation, also with no transaction open (on SQLite every transaction holds the
        one write lock), so the state finds them cached; shown clips not cached (after a
        restart, in another process) are simulated after a commit, too.

        A rating item the participant needs now is planned here, under their locks (about
        0.1-0.2 s of CPU), so the response carries it. If planning fails the state says
        ``preparing`` and the next state request (or ``background``, scheduled urgent) tries
        again. With a background planner (``background``), the item after it is scheduled
        to be planned ahead while the participant rates.

        Steps not done within the resources' ``step_deadline`` (for the request as a whole,
        not per step) go on in the background (``learning.inflight``): the state is returned
        as it is (``preparing``: the page says so and polls) and the poll that finds the step
        done stores it.
        """
        session, participant = self.session, self.participant
        failed = False
        deadline = self.resources.step_deadline
        self.deadline_at = time.monotonic() + deadline if deadline else None
        for _ in range(MAX_FOLLOW_UPS):
            work = self.pending()
            if work is None:
                self._simulate_shown_clips()
                break
            session.commit()  # the answer is durable before any posterior work starts
            if isinstance(work, steps.RatingWork):
                done, result = self._plan(work)
                if not done:
                    break
                if result is None:
                    failed = True
                    break
                faults.point("planner:before_store")  # planned, not stored
            else:
                faults.point("answer:after_commit")  # committed; posterior work next
                done, result = self._step(work, self._update)
                if not done:
                    break
            self.apply(result)
        state = get_state(
            session=session, resources=self.resources, participant=participant, config=self.config
        )
        rating = participant.phase == "rating"
        session.commit()  # under the participant's locks, before the response
        if rating and background is not None:
            background(participant.id, urgent=failed)
        return state

    def _simulate_shown_clips(self) -> None:
        """If the clips of the query the state shows (learning) are not cached (a restart,
        another process, an eviction), commit and simulate them with no transaction open,
        so the state read does not simulate while holding SQLite's one write lock."""
        if self.participant.phase != "learning":
            return
        row = flow.current_subquery(session=self.session, participant_id=self.participant.id)
        if row is None or self.resources.clips_cached(self.config, row.db_query):
            return
        self.session.commit()
        self.resources.clip(self.config, row.db_query, 0)  # caches every node of the query

    def _update(self, work: steps.UpdateWork) -> steps.Result:
        """An answer's update and selection, and the selected query's clips (simulated here,
        with no transaction open, so the state finds them cached)."""
        result = steps.compute(work=work, resources=self.resources)
        if result.selection is not None:
            self.resources.clip(self.config, result.selection.db_query, 0)
        return result

    def _plan(self, work: steps.RatingWork) -> tuple[bool, steps.Result | None]:
        """Plan a rating item (see ``_step``); the result None (logged) when planning fails:
        the participant sees ``preparing`` and the next state request tries again."""
        try:
            return self._step(work, lambda w: steps.compute(work=w, resources=self.resources))
        except Exception:  # noqa: BLE001 - the page polls; the work is still pending
            log.exception("planning rating item %s failed", work.item_index)
            return True, None

    def _step(self, work, compute) -> tuple[bool, steps.Result | None]:  # noqa: ANN001
        """(True, compute(work)), here when the resources have no ``step_deadline``, else in
        a thread of ``resources.in_flight`` waited for until the request's deadline (set by
        ``settle``): (False, None) if it is still running then (the next request for the same
        work takes its result)."""
        if self.deadline_at is None:
            return True, compute(work)
        key = steps.work_key(work)
        remaining = max(0.0, self.deadline_at - time.monotonic())
        return self.resources.in_flight.wait(key, lambda: compute(work), remaining)


def prepare_rating_item(
    *,
    sessions: sessionmaker[Session],
    resources: LearningRuntime,
    hold: Hold,
    participant_id: str,
) -> bool | None:
    """Plan and store the participant's due rating item off the request: the one they wait for
    (returns True: urgent), else the one after it (False: ahead); None if nothing is due.

    Read and plan without a lock (the item is a function of the seed, the final posterior and
    the earlier items), then take both locks to store it unless the participant was deleted or
    finished meanwhile (storing is idempotent).
    """
    with sessions() as session:
        participant = session.get(Participant, participant_id)
        work, urgent = None, None
        if participant is not None:
            turn = Turn.of(session, participant, resources)
            work, urgent = turn.pending(), True
            if not isinstance(work, steps.RatingWork):
                work, urgent = turn.pending(ahead=True), False
        session.commit()
    if not isinstance(work, steps.RatingWork):
        return None
    # through the request's registry: an item a request is still planning is not planned twice
    _, result = resources.in_flight.wait(
        steps.work_key(work), lambda: steps.compute(work=work, resources=resources), None
    )
    if result is None:  # cancelled by a close
        return None
    faults.point("planner:before_store")
    with sessions() as session, locked(session, participant_id, hold) as participant:
        if participant is None or participant.phase != "rating":  # deleted, or finished
            return None
        Turn.of(session, participant, resources).apply(result)
        session.commit()
    return urgent
