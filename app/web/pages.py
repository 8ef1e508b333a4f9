"""The HTML pages: the study list and the participant page (rendered by the JS from the API)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from app.study import participants, studies
from app.study.models import Study
from app.web.deps import COOKIE_PREFIX, SessionDep

router = APIRouter()
API_BASE = "/api/v1"


@router.get("/", response_class=HTMLResponse)
def index(request: Request, session: SessionDep) -> HTMLResponse:
    """Render the list of open studies."""
    listed = [{"slug": s.slug, "name": s.name} for s in studies.list_open(session=session)]
    return request.app.state.templates.TemplateResponse(request, "index.html", {"studies": listed})


@router.get("/s/{slug}", response_class=HTMLResponse)
def participant_page(slug: str, request: Request, session: SessionDep) -> HTMLResponse:
    """Render the participant page of a study (recruiter parameters are read by the JS).

    Paused: only to the study's participants (by cookie; the JS rejoins by recruiter id too);
    closed: to nobody. Both get a participant-facing page (``study_unavailable.html``).
    """
    study = studies.get_public_or_raise(session=session, slug=slug)
    cookie = request.cookies.get(COOKIE_PREFIX + slug)
    try:
        participants.check_page_open(session=session, study=study, cookie_token=cookie)
    except participants.StudyPausedError:
        if _recruiter_id(request) is None:
            return _unavailable(request, study, "paused", participants.PAUSED_MESSAGE, 403)
    except participants.StudyClosedError:
        return _unavailable(request, study, "closed", participants.CLOSED_MESSAGE, 410)
    context = {
        "study": {"slug": study.slug, "name": study.name},
        "api_base": API_BASE,
        "clip_speed": request.app.state.settings.clip_speed,
    }
    return request.app.state.templates.TemplateResponse(request, "participant.html", context)


def _recruiter_id(request: Request) -> str | None:
    """The recruiter's participant id in the link (the JS resumes a paused participant by it)."""
    params = request.query_params
    return next((params[k] for k in participants.EXTERNAL_ID_KEYS if params.get(k)), None)


def _unavailable(
    request: Request, study: Study, status: str, message: str, code: int
) -> HTMLResponse:
    """The participant-facing page of a paused or closed study."""
    context = {"study": {"slug": study.slug, "name": study.name, "status": status}}
    context["message"] = message
    templates = request.app.state.templates
    return templates.TemplateResponse(request, "study_unavailable.html", context, status_code=code)
