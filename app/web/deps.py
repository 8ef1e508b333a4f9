"""Request dependencies: the per-request session, the authenticated participant, locks."""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from app.study import faults, learning, participants
from app.study.db import participant_lock
from app.study.models import Participant
from app.study.resources import Resources
from app.study.state import get_state

COOKIE_PREFIX = "rdyn_p_"
MAX_FOLLOW_UPS = 4


class ParticipantLocks:
    """One lock per participant, so one participant's actions and updates run one at a time."""

    def __init__(self) -> None:
        self._locks: weakref.WeakValueDictionary[str, threading.Lock] = (
            weakref.WeakValueDictionary()
        )
        self._guard = threading.Lock()

    @contextmanager
    def hold(self, participant_id: str) -> Iterator[None]:
        """Hold the participant's lock for the duration of the block."""
        with self._guard:
            lock = self._locks.get(participant_id)
            if lock is None:
                lock = threading.Lock()
                self._locks[participant_id] = lock
        with lock:
            yield


WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def get_session(request: Request) -> Iterator[Session]:
    """Open the request's session; commit when the handler returns, roll back on error.

    Used with ``scope="function"`` (``SessionDep``): the commit runs when the handler has
    returned and before the response starts, so every acknowledged write is durable, and a
    failing commit (e.g. a locked database) is the response (503) instead of a lost write.
    The session takes a pooled connection only for a transaction and gives it back at each
    commit, so a request holds none while it waits for a lock or computes.
    """
    with request.app.state.sessions() as session:
        try:
            yield session
            if request.method in WRITE_METHODS:
                faults.point("request:before_commit")  # the response is not started yet
            session.commit()
        except BaseException:
            session.rollback()
            raise


def presented_tokens(request: Request) -> list[str]:
    """Tokens from the Authorization header (preferred) or the participant cookies."""
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return [header[7:].strip()]
    return [v for k, v in request.cookies.items() if k.startswith(COOKIE_PREFIX)]


@dataclass
class Actor:
    """The authenticated participant of a request, with the request's session."""

    session: Session
    participant_id: str
    resources: Resources
    locks: ParticipantLocks
    # BackgroundPlanner.schedule: rating items are planned there, never in the request
    background: Callable[..., None] | None = None

    @contextmanager
    def turn(self) -> Iterator[Participant]:
        """Take the participant's lock and yield a freshly loaded participant."""
        with (
            self.locks.hold(self.participant_id),
            participant_lock(self.session, self.participant_id),
        ):
            self.session.expire_all()
            yield self.session.get_one(Participant, self.participant_id)

    def settle(self) -> dict:
        """Commit what was recorded, do any pending numerical work in its own transaction
        (none is open while computing), and return the participant's state.

        With a background planner, a rating item is never planned here: the participant's
        due item is scheduled (urgent when they wait for it: the state says ``preparing``).
        """
        session, resources = self.session, self.resources
        participant = session.get_one(Participant, self.participant_id)
        background = self.background
        for _ in range(MAX_FOLLOW_UPS):
            session.commit()  # the answer is durable before any posterior work starts
            if participant.phase == "rating" and background is not None:
                break  # rating items: the background planner's (no snapshot read here)
            work = learning.pending_work(session=session, participant=participant)
            session.commit()
            if work is None:
                break
            faults.point("answer:after_commit")  # committed; posterior work next
            result = learning.compute(work=work, resources=resources)
            learning.apply(session=session, participant=participant, result=result)
        session.commit()
        if participant.phase == "rating" and background is not None:
            waiting = learning.waiting_for_item(session=session, participant=participant)
            background(participant.id, urgent=waiting)
        return get_state(session=session, resources=resources, participant=participant)


# scope="function": the session's exit (its commit) runs before the response is sent.
SessionDep = Annotated[Session, Depends(get_session, scope="function")]


def current_actor(request: Request, session: SessionDep) -> Actor:
    """Authenticate the request's participant (Bearer token or cookie) or raise 401."""
    participant = participants.authenticate(session=session, tokens=presented_tokens(request))
    session.commit()  # never wait for a participant lock while holding the SQLite write lock
    state = request.app.state
    planner = getattr(state, "planner", None)
    background = None if planner is None else planner.schedule
    return Actor(session, participant.id, state.resources, state.locks, background)


ActorDep = Annotated[Actor, Depends(current_actor)]
