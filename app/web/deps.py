"""Request dependencies: the per-request session, the authenticated participant (a thin actor
over ``app.study.session.turn``). Each participant request marks the participant timed out
when past the time limit, and the study's other late sessions at most every few seconds per
process (``recruitment.mark_timed_out_lazily``); a timed-out participant's requests are 410
with the study's ``timed_out_text``."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from app.study import faults
from app.study.config import config_of
from app.study.learning.runtime import Resources
from app.study.models import Participant
from app.study.session import participants, recruitment, turn
from app.study.session.turn import ParticipantLocks, Schedule

COOKIE_PREFIX = "rdyn_p_"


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
    """The authenticated participant of a request, with the request's session: a thin handle
    on ``session.turn`` (the locks and the commit–work–apply loop live there)."""

    session: Session
    participant_id: str
    resources: Resources
    locks: ParticipantLocks
    # BackgroundPlanner.schedule: rating items are planned there, never in the request
    background: Schedule | None = None

    @contextmanager
    def turn(self) -> Iterator[Participant]:
        """Take the participant's locks and yield a freshly loaded participant."""
        with turn.locked(self.session, self.participant_id, self.locks.hold) as participant:
            yield participant or self.session.get_one(Participant, self.participant_id)

    def settle(self) -> dict:
        """Commit the action, do the pending numerical work, return the state (``Turn.settle``)."""
        participant = self.session.get_one(Participant, self.participant_id)
        return turn.Turn.of(self.session, participant, self.resources).settle(
            background=self.background
        )


# scope="function": the session's exit (its commit) runs before the response is sent.
SessionDep = Annotated[Session, Depends(get_session, scope="function")]


def current_actor(request: Request, session: SessionDep) -> Actor:
    """Authenticate the request's participant (Bearer token or cookie) or raise 401."""
    participant = participants.authenticate(session=session, tokens=presented_tokens(request))
    recruitment.mark_timed_out_lazily(session=session, participant=participant)  # issue 12
    session.commit()  # never wait for a participant lock while holding the SQLite write lock
    if participant.phase == "timed_out":  # the session is over: say so with the study's text
        raise recruitment.SessionTimedOutError(config_of(participant.study).timed_out_text)
    state = request.app.state
    planner = getattr(state, "planner", None)
    background = None if planner is None else planner.schedule
    return Actor(session, participant.id, state.resources, state.locks, background)


ActorDep = Annotated[Actor, Depends(current_actor)]
