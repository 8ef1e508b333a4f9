"""The participant JSON API (docs/participant-api.md), mounted at /api/v1."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from app.study import flow, participants, studies
from app.web.auth import require_admin
from app.web.deps import COOKIE_PREFIX, ActorDep, SessionDep
from app.web.schemas import AdvanceIn, AnswerIn, ConsentIn, ParticipantIn, ParticipantOut, RatingIn

router = APIRouter(prefix="/api/v1")


@router.get("/studies")
def list_studies(session: SessionDep) -> list[dict]:
    """List the open studies (the JSON twin of the index page)."""
    return [{"slug": s.slug, "name": s.name} for s in studies.list_open(session=session)]


@router.get("/studies/{slug}")
def get_study(slug: str, session: SessionDep) -> dict:
    """Return one open study (the JSON twin of the participant page)."""
    study = studies.get_or_raise(session=session, slug=slug)
    return {"slug": study.slug, "name": study.name}


@router.post("/studies/{slug}/participants", response_model=ParticipantOut)
def join_study(
    slug: str,
    body: ParticipantIn,
    request: Request,
    response: Response,
    session: SessionDep,
) -> ParticipantOut:
    """Create a participant from the study link, or resume the same external id / cookie."""
    simulated = body.simulated or request.headers.get("x-rdyn-simulated") == "1"
    if simulated:
        require_admin(request)  # only a dry run (with the admin token) marks data simulated
    study = studies.get_public_or_raise(session=session, slug=slug)
    cookie = COOKIE_PREFIX + slug
    participant, token, created = participants.create_or_resume(
        session=session,
        study=study,
        external_id=body.external_id,
        params=body.params,
        user_agent=request.headers.get("user-agent"),
        cookie_token=request.cookies.get(cookie),
        simulated=simulated,
    )
    response.status_code = 201 if created else 200
    secure = request.app.state.settings.cookie_secure or request.url.scheme == "https"
    response.set_cookie(cookie, token, httponly=True, samesite="lax", path="/", secure=secure)
    return ParticipantOut(participant_id=participant.id, token=token)


@router.get("/participant/state")
def read_state(actor: ActorDep) -> dict:
    """Return the participant's phase, progress and pending step."""
    with actor.turn():
        return actor.settle()


@router.post("/participant/consent")
def give_consent(body: ConsentIn, actor: ActorDep) -> dict:
    """Record consent or its refusal and return the new state."""
    with actor.turn() as participant:
        flow.consent(session=actor.session, participant=participant, agree=body.agree)
        return actor.settle()


@router.post("/participant/advance")
def advance(actor: ActorDep, body: AdvanceIn | None = None) -> dict:
    """Leave the instructions or the practice sub-query and return the new state."""
    body = body or AdvanceIn()
    rt_ms = None if body.rt_ms is None else round(body.rt_ms)
    with actor.turn() as participant:
        flow.advance(
            session=actor.session, participant=participant, choice=body.choice, rt_ms=rt_ms
        )
        return actor.settle()


@router.post("/participant/answers")
def answer(body: AnswerIn, actor: ActorDep) -> dict:
    """Record the answer to the current sub-query and return the new state."""
    with actor.turn() as participant:
        flow.answer(
            session=actor.session,
            participant=participant,
            query_index=body.query_index,
            subquery=body.subquery,
            choice=body.choice,
            rt_ms=round(body.rt_ms),
            replays=body.replays,
            events=body.events,
        )
        return actor.settle()


@router.post("/participant/ratings")
def rate(body: RatingIn, actor: ActorDep) -> dict:
    """Record the ratings of the current rating item and return the new state."""
    with actor.turn() as participant:
        flow.rate(
            session=actor.session,
            participant=participant,
            item_index=body.item_index,
            ratings=body.ratings,
            rt_ms=round(body.rt_ms),
        )
        return actor.settle()
