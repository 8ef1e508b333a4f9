"""The HTML pages: the study list and the participant page (rendered by the JS from the API)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from app.study import studies
from app.web.deps import SessionDep

router = APIRouter()
API_BASE = "/api/v1"


@router.get("/", response_class=HTMLResponse)
def index(request: Request, session: SessionDep) -> HTMLResponse:
    """Render the list of open studies."""
    listed = [{"slug": s.slug, "name": s.name} for s in studies.list_open(session=session)]
    return request.app.state.templates.TemplateResponse(request, "index.html", {"studies": listed})


@router.get("/s/{slug}", response_class=HTMLResponse)
def participant_page(slug: str, request: Request, session: SessionDep) -> HTMLResponse:
    """Render the participant page of a study (recruiter parameters are read by the JS)."""
    study = studies.get_or_raise(session=session, slug=slug)
    context = {
        "study": {"slug": study.slug, "name": study.name},
        "api_base": API_BASE,
        "clip_speed": request.app.state.settings.clip_speed,
    }
    return request.app.state.templates.TemplateResponse(request, "participant.html", context)
