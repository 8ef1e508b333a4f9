"""The HTML pages: the start page and the participant page (rendered by the JS from the API).

Participant-facing pages show a study's public title (``public_title``), never its internal
name; the start page lists studies only when the server's ``public_index`` is on.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse
from sqlalchemy import text
from sqlalchemy.orm import Session

from app.study import studies
from app.study.config import config_of
from app.study.errors import NotFoundError, StudyError
from app.study.models import Participant, Study
from app.study.session import participants, recruitment
from app.web.deps import COOKIE_PREFIX, SessionDep

router = APIRouter()


@router.get("/healthz", include_in_schema=False)
def healthz(session: SessionDep) -> JSONResponse:
    """Liveness and readiness for load balancers and compose: 200 when the database answers
    (a failing database is the 503 of the session dependency)."""
    session.execute(text("SELECT 1"))
    return JSONResponse({"status": "ok"})


@router.get("/favicon.ico", include_in_schema=False)
def favicon() -> RedirectResponse:
    """Send browsers that ask for /favicon.ico to the site's SVG icon (pages link it too)."""
    return RedirectResponse("/static/favicon.svg", status_code=301)


API_BASE = "/api/v1"
PREVIEW_BANNER = "Preview — nothing you do here is stored as data."
PILOT_BANNER = "Pilot — thank you for trying this study before it starts."


@router.get("/", response_class=HTMLResponse)
def index(request: Request, session: SessionDep) -> HTMLResponse:
    """Render the start page: the open studies by public title when the index is public,
    else a neutral page that lists nothing."""
    listed = None
    if request.app.state.settings.public_index:
        listed = [
            {"slug": s.slug, "title": config_of(s).public_title}
            for s in studies.list_open(session=session)
        ]
    return request.app.state.templates.TemplateResponse(request, "index.html", {"studies": listed})


@router.get("/s/{slug}", response_class=HTMLResponse)
def participant_page(slug: str, request: Request, session: SessionDep) -> HTMLResponse:
    """Render the participant page of a study (recruiter parameters are read by the JS).

    The study's participants (by cookie, or by the recruiter id of the link) see it unless it
    closed (those who finished see their code even then) or their session timed out; a
    newcomer only if the study is open and not full, or with a valid pilot link
    (``?pilot=KEY``) while it is not closed. Everyone else gets a participant-facing page
    (``study_unavailable.html``) with the study's text for it.
    """
    study = studies.get(session=session, slug=slug)
    if study is None:
        raise NotFoundError(f"no study {slug!r}")
    key = request.query_params.get("pilot")
    if key is not None and not recruitment.pilot_key_matches(study, key):
        return _unavailable(request, study, "pilot", recruitment.PilotKeyError())
    recruitment.mark_timed_out(session=session, study=study)
    session.commit()  # the marks stay even when the page says the study is unavailable
    cookie = request.cookies.get(COOKIE_PREFIX + slug)
    try:
        known = participants.check_page_open(
            session=session, study=study, cookie_token=cookie, pilot=key is not None
        )
    except (participants.StudyPausedError, recruitment.StudyFullError) as exc:
        known = _by_recruiter_id(session, study, request)
        if known is None:
            status = "paused" if isinstance(exc, participants.StudyPausedError) else "full"
            return _unavailable(request, study, status, exc)
    except participants.StudyClosedError as exc:
        known = _by_recruiter_id(session, study, request)
        if known is None or known.phase not in participants.FINISHED_PHASES:
            return _unavailable(request, study, "closed", exc)
    if known is not None and known.phase == "timed_out":
        text = config_of(study).timed_out_text
        return _unavailable(request, study, "timed_out", recruitment.SessionTimedOutError(text))
    return _page(request, study, known, pilot=key is not None)


def _page(
    request: Request, study: Study, known: Participant | None, *, pilot: bool
) -> HTMLResponse:
    banner = None
    if known is not None and known.preview:
        banner = PREVIEW_BANNER
    elif pilot or (known is not None and known.pilot):
        banner = PILOT_BANNER
    context = {
        "study": {"slug": study.slug, "title": config_of(study).public_title},
        "api_base": API_BASE,
        "clip_speed": request.app.state.settings.clip_speed,
        "mode_banner": banner,
        "preview": known is not None and known.preview,
    }
    return request.app.state.templates.TemplateResponse(request, "participant.html", context)


def _recruiter_id(request: Request) -> str | None:
    """The recruiter's participant id in the link (the JS resumes a participant by it)."""
    params = request.query_params
    return next((params[k] for k in participants.EXTERNAL_ID_KEYS if params.get(k)), None)


def _by_recruiter_id(session: Session, study: Study, request: Request) -> Participant | None:
    """The study's participant with the link's recruiter id (they may continue), or None."""
    external_id = _recruiter_id(request)
    return participants.by_external_id(session=session, study=study, external_id=external_id)


def _unavailable(request: Request, study: Study, status: str, exc: StudyError) -> HTMLResponse:
    """The participant-facing page of a paused, closed or full study, a timed-out session or
    a wrong pilot link."""
    context = {
        "study": {
            "slug": study.slug,
            "title": config_of(study).public_title,
            "status": status,
        },
        "message": exc.detail,
    }
    templates = request.app.state.templates
    return templates.TemplateResponse(
        request, "study_unavailable.html", context, status_code=exc.status
    )
