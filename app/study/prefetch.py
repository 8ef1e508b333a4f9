"""Rating items planned ahead, in the background, while the participant rates the current one.

Planning a rating item (five continuations by L-BFGS-B) takes about a second of CPU. The first
item is planned when the participant needs it (inside the request that ends learning); from
then on, whenever a participant is rating item i and item i + 1 is not planned yet, the server
schedules it here, so their next rating answer finds it ready. Planning runs in the planner
process (``Resources.plan``); one background thread feeds it, one participant at a time,
so prefetching never takes more than the planner's share of the machine.

Nothing depends on a prefetch finishing: an item is a deterministic function of the
participant's seed, final posterior and earlier items, so one planned ahead equals, bit for
bit, one planned when needed, and storing is idempotent (the first stored wins, under the
participant's lock). If the server stops first, the item is simply planned when needed.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager

from sqlalchemy.orm import Session, sessionmaker

from app.study import learning
from app.study.db import participant_lock
from app.study.models import Participant
from app.study.resources import Resources

log = logging.getLogger(__name__)


class Prefetcher:
    """A background thread that plans participants' next rating items ahead of need."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        resources: Resources,
        hold: Callable[[str], AbstractContextManager[None]],
    ) -> None:
        self._sessions, self._resources, self._hold = sessions, resources, hold
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rdyn-prefetch")
        self._queued: set[str] = set()
        self._guard = threading.Lock()
        self._closed = False
        self.prepared = 0  # items stored by this prefetcher (for tests and the log)

    def schedule(self, participant_id: str) -> None:
        """Plan the participant's next rating item in the background, if it is due."""
        with self._guard:
            if self._closed or participant_id in self._queued:
                return
            self._queued.add(participant_id)
        self._pool.submit(self._run, participant_id)

    def _run(self, participant_id: str) -> None:
        try:
            self.prepare(participant_id)
        except Exception:  # noqa: BLE001 - the item is planned when needed instead
            log.exception("planning a rating item ahead failed for %s", participant_id)
        finally:
            with self._guard:
                self._queued.discard(participant_id)

    def prepare(self, participant_id: str) -> bool:
        """Plan and store the item after the participant's current one; False if none is due."""
        with self._sessions() as session:
            participant = session.get(Participant, participant_id)
            work = None
            if participant is not None:
                work = learning.pending_work(session=session, participant=participant, ahead=True)
            session.commit()
        if work is None:
            return False
        result = learning.compute(work=work, resources=self._resources)
        with (
            self._sessions() as session,
            self._hold(participant_id),
            participant_lock(session, participant_id),
        ):
            participant = session.get(Participant, participant_id)
            if participant is None or participant.phase != "rating":  # deleted, or finished
                return False
            learning.apply(session=session, participant=participant, result=result)
            session.commit()
        with self._guard:
            self.prepared += 1
        return True

    def idle(self) -> bool:
        """True when nothing is queued or running."""
        with self._guard:
            return not self._queued

    def close(self) -> None:
        """Stop taking work; wait for the item being planned, drop the queued ones."""
        with self._guard:
            self._closed = True
        self._pool.shutdown(wait=True, cancel_futures=True)
