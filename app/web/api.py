"""The participant JSON API (docs/participant-api.md), mounted at /api/v1."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from app.study import studies
from app.study.config import config_of
from app.study.errors import NotFoundError
from app.study.models import Study
from app.study.session import flow, participants, recruitment
from app.web.auth import require_admin
from app.web.deps import COOKIE_PREFIX, ActorDep, SessionDep
from app.web.schemas import (
    AdvanceIn,
    AnswerIn,
    CheckIn,
    ComprehensionIn,
    ConsentIn,
    ParticipantIn,
    ParticipantOut,
    RatingIn,
)

router = APIRouter(prefix="/api/v1")


@router.get("/studies")
def list_studies(request: Request, session: SessionDep) -> list[dict]:
    """List the open studies by public title (the JSON twin of the index page); 404 unless
    the server's ``public_index`` is on."""
    if not request.app.state.settings.public_index:
        raise NotFoundError(PUBLIC_INDEX_OFF)
    return [public_view(s) for s in studies.list_open(session=session)]


@router.get("/studies/{slug}")
def get_study(slug: str, session: SessionDep) -> dict:
    """Return one open study by its public title (the JSON twin of the participant page)."""
    return public_view(studies.get_or_raise(session=session, slug=slug))


PUBLIC_INDEX_OFF = (
    "there is no public list of studies; open the study link you were given (RDYN_PUBLIC_INDEX)"
)


def public_view(study: Study) -> dict:
    """What participants may know of a study: its slug and public title (never its name)."""
    return {"slug": study.slug, "title": config_of(study).public_title}


def _pilot_key(body: ParticipantIn) -> str | None:
    """The pilot key of a join: the body's, else the page's ``?pilot=`` (taken out of the
    stored params: it is a secret)."""
    from_page = body.params.pop("pilot", None)
    key = body.pilot_key or from_page
    return None if key in (None, "") else str(key)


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
    study = studies.get(session=session, slug=slug)
    if study is None:
        raise NotFoundError(f"no study {slug!r}")
    key = _pilot_key(body)
    if key is not None and not recruitment.pilot_key_matches(study, key):
        raise recruitment.PilotKeyError()
    cookie = COOKIE_PREFIX + slug
    participant, token, created = participants.create_or_resume(
        session=session,
        study=study,
        external_id=body.external_id,
        params=body.params,
        user_agent=request.headers.get("user-agent"),
        cookie_token=request.cookies.get(cookie),
        simulated=simulated,
        pilot=key is not None,
    )
    response.status_code = 201 if created else 200
    secure = request.app.state.settings.cookie_secure or request.url.scheme == "https"
    response.set_cookie(cookie, token, httponly=True, samesite="lax", path="/", secure=secure)
    return ParticipantOut(participant_id=participant.id, token=token)


@router.get("/participant/state")
def read_state(actor: ActorDep) -> dict:
    """Return the participant's phase, progress and pending step."""
    return actor.act()


@router.post("/participant/heartbeat", status_code=204)
def heartbeat(actor: ActorDep) -> Response:  # noqa: ARG001 - authenticating is the work
    """Say the participant's page is still open: authenticating the request stamps
    ``last_seen_at`` (one UPDATE, at most every 10 s); no state, no numerical work."""
    return Response(status_code=204)


@router.post("/participant/consent")
def give_consent(body: ConsentIn, actor: ActorDep) -> dict:
    """Record consent or its refusal and return the new state."""
    return actor.act(flow.consent, **body.fields())


@router.post("/participant/advance")
def advance(actor: ActorDep, body: AdvanceIn | None = None) -> dict:
    """Leave the instructions or the practice sub-query and return the new state."""
    return actor.act(flow.advance, **(body or AdvanceIn()).fields())


@router.post("/participant/answers")
def answer(body: AnswerIn, actor: ActorDep) -> dict:
    """Record the answer to the current sub-query and return the new state."""
    seconds = actor.resources.clip_seconds(actor.config)  # the flags' "too fast" rule
    return actor.act(flow.answer, clip_seconds=seconds, **body.fields())


@router.post("/participant/ratings")
def rate(body: RatingIn, actor: ActorDep) -> dict:
    """Record the ratings of the current rating item and return the new state."""
    seconds = actor.resources.clip_seconds(actor.config)
    return actor.act(flow.rate, clip_seconds=seconds, **body.fields())


@router.post("/participant/checks")
def answer_check(body: CheckIn, actor: ActorDep) -> dict:
    """Record the answer to the due attention check and return the new state."""
    db = actor.resources.query_db(actor.config)  # the check's content
    return actor.act(flow.answer_check, db=db, **body.fields())


@router.post("/participant/comprehension")
def answer_comprehension(body: ComprehensionIn, actor: ActorDep) -> dict:
    """Record one attempt at the comprehension questions and return the new state."""
    return actor.act(flow.answer_comprehension, **body.fields())
