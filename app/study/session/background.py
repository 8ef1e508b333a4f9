"""Rating items planned ahead in the background (opt-in: ``RDYN_BACKGROUND_PLANNING=true``).

The item a participant needs now is planned in their request (``session.turn.Turn.settle``:
about 0.1-0.2 s of CPU with the compiled planner), so the last learning answer's response
carries the first item (or, past ``RDYN_STEP_DEADLINE``, in a thread of
``learning.inflight``, whose step this planner joins instead of planning it again). With
this planner on, the item after it is planned *ahead* while the participant rates, so a
rating answer finds the next item stored; and an item whose planning
failed in the request is retried here first (*urgent*: the participant sees ``preparing``).
``BackgroundPlanner`` keeps a priority queue of participants, urgent before ahead; its threads
hand the numerical work to the planner process (``LearningRuntime.plan``; the read–plan–store order
is ``session.turn.prepare_rating_item``'s), and each participant is planned by one thread at a
time. The queue is per process, so the default configuration runs without it (stateless: any
number of server processes on one PostgreSQL, docs/deployment.md).

Nothing depends on a job finishing: an item is a deterministic function of the participant's
seed, final posterior and earlier items, so one planned ahead equals, bit for bit, one planned
when needed; storing is idempotent under the participant's lock; and after a restart the next
request plans whatever is still due."""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
from datetime import UTC, datetime

from sqlalchemy.orm import Session, sessionmaker

from app.study.learning.runtime import Hold, LearningRuntime
from app.study.session import turn

log = logging.getLogger(__name__)

URGENT, AHEAD = 0, 1


class BackgroundPlanner:
    """Threads planning participants' rating items, urgent ones first."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        resources: LearningRuntime,
        hold: Hold,
        threads: int = 1,
    ) -> None:
        self._sessions, self._resources, self._hold = sessions, resources, hold
        self._cond = threading.Condition()
        self._heap: list[tuple[int, int, str]] = []
        self._queued: dict[str, int] = {}  # participant -> best queued priority
        self._running: set[str] = set()
        self._again: dict[str, int] = {}  # scheduled while running: queue again afterwards
        self._seq = itertools.count()
        self._closed = False
        self.prepared = {URGENT: 0, AHEAD: 0}  # items stored, by kind (tests, the log)
        self.last_prepared_at: datetime | None = None  # when the last item was stored (UTC)
        self._threads = [
            threading.Thread(target=self._work, name=f"rdyn-planner-{i}", daemon=True)
            for i in range(max(1, threads))
        ]
        for thread in self._threads:
            thread.start()

    def schedule(self, participant_id: str, *, urgent: bool) -> None:
        """Plan whatever rating item of the participant is due (``urgent``: they wait for it)."""
        with self._cond:
            self._push(participant_id, URGENT if urgent else AHEAD)

    def _push(self, participant_id: str, priority: int) -> None:
        """Queue (called with the condition held); a participant being planned is queued again
        once that job ends."""
        if self._closed:
            return
        if participant_id in self._running:
            self._again[participant_id] = min(priority, self._again.get(participant_id, 9))
            return
        if self._queued.get(participant_id, 9) <= priority:
            return
        self._queued[participant_id] = priority
        heapq.heappush(self._heap, (priority, next(self._seq), participant_id))
        self._cond.notify()

    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._heap and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                priority, _, pid = heapq.heappop(self._heap)
                if self._queued.get(pid) != priority:
                    continue  # superseded by an entry of higher priority
                del self._queued[pid]
                self._running.add(pid)
            kind = None
            try:
                kind = self.prepare(pid)
            except Exception:  # noqa: BLE001 - the next state request schedules it again
                log.exception("planning a rating item failed for participant %s", pid)
            finally:
                with self._cond:  # one step, so idle() never sees a gap before the follow-up
                    self._running.discard(pid)
                    again = self._again.pop(pid, None)
                    if kind == URGENT:
                        # the item they waited for is stored: what is due now is the one ahead
                        # (requests that came in meanwhile saw them waiting for this one)
                        self._push(pid, AHEAD)
                    elif again is not None:
                        self._push(pid, again)
                    self._cond.notify_all()

    def prepare(self, participant_id: str) -> int | None:
        """Plan and store the participant's due item: the one they wait for (returns URGENT),
        else the one after it (AHEAD); None if nothing is due (``turn.prepare_rating_item``)."""
        urgent = turn.prepare_rating_item(
            sessions=self._sessions,
            resources=self._resources,
            hold=self._hold,
            participant_id=participant_id,
        )
        if urgent is None:
            return None
        kind = URGENT if urgent else AHEAD
        with self._cond:
            self.prepared[kind] += 1
            self.last_prepared_at = datetime.now(UTC)
        return kind

    def queue_length(self) -> int:
        """Participants queued or being planned now (the monitoring heartbeat)."""
        with self._cond:
            return len(self._queued) + len(self._running)

    def prepared_counts(self) -> dict[str, int]:
        """Items stored so far, urgent and ahead."""
        with self._cond:
            return {"urgent": self.prepared[URGENT], "ahead": self.prepared[AHEAD]}

    def idle(self) -> bool:
        """True when nothing is queued or running."""
        with self._cond:
            return not self._heap and not self._running

    def close(self) -> None:
        """Stop: queued work is dropped (planned when next needed), running work finishes."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout=60)


def start(resources: LearningRuntime, sessions: sessionmaker[Session], *, threads: int) -> None:
    """Plan ahead for ``resources``: its background planner (``resources.background``, closed
    with it), on its participant locks."""
    resources.background = BackgroundPlanner(
        sessions, resources, resources.locks.hold, threads=threads
    )
