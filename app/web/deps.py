"""Request dependencies: the per-request session, the authenticated participant (a thin actor
over ``app.study.session.turn.Turn.act``). Each participant request marks the participant
timed out when past the time limit, and the study's other late sessions at most every few
seconds per process (``recruitment.mark_timed_out_lazily``); a timed-out participant's
requests are 410 with the study's ``timed_out_text``."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from app.study import faults
from app.study.config import StudyConfig, participant_config
from app.study.learning.runtime import LearningRuntime
from app.study.session import participants, recruitment
from app.study.session.turn import Action, Turn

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
    """The authenticated participant of a request, with the request's session and their
    configuration (parsed once per request): a thin handle on ``Turn.act`` (the locks and the
    commit–work–apply loop live in ``app.study.session.turn``)."""

    session: Session
    participant_id: str
    resources: LearningRuntime
    config: StudyConfig

    def act(self, action: Action | None = None, /, **fields: object) -> dict:
        """Run ``action`` (a ``flow`` action; None: read the state) and return the state."""
        return Turn.act(
            self.session, self.participant_id, self.resources, action, config=self.config, **fields
        )


# scope="function": the session's exit (its commit) runs before the response is sent.
SessionDep = Annotated[Session, Depends(get_session, scope="function")]


def current_actor(request: Request, session: SessionDep) -> Actor:
    """Authenticate the request's participant (Bearer token or cookie) or raise 401."""
    participant = participants.authenticate(session=session, tokens=presented_tokens(request))
    config = participant_config(participant)  # the request's one parse of the configuration
    recruitment.mark_timed_out_lazily(session=session, participant=participant, config=config)
    session.commit()  # never wait for a participant lock while holding the SQLite write lock
    if participant.phase == "timed_out":  # the session is over: say so with the study's text
        raise recruitment.SessionTimedOutError(config.timed_out_text)
    return Actor(session, participant.id, request.app.state.resources, config)


ActorDep = Annotated[Actor, Depends(current_actor)]
