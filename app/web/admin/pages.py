"""The researcher dashboard under /admin (login, studies, participants, analysis).

Every page but the login has a JSON twin (``….json``) built from the same context; pages add
only the rendered SVG charts (``figures``) and the CSRF token for their forms.
"""

from __future__ import annotations

import hmac
import secrets
from typing import Annotated

from fastapi import APIRouter, Depends, Form, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response

from app.study import studies
from app.study.cohort import Cohort
from app.study.config import config_of
from app.study.research import admin, analysis, dashboard
from app.study.session import participants, recruitment
from app.web import auth
from app.web.admin import forms
from app.web.admin.figures import analysis_figures, participant_figures
from app.web.admin.schemas import CohortDep
from app.web.deps import SessionDep

router = APIRouter(prefix="/admin", tags=["admin pages"], include_in_schema=False)
LOGIN_CSRF_COOKIE = "rdyn_admin_login"  # double-submit token of the login form (no session yet)


def render(request: Request, template: str, context: dict, status: int = 200) -> HTMLResponse:
    """Render an admin template with the CSRF token of the session."""
    extra = {"csrf_token": auth.csrf_token(request), "csrf_field": auth.CSRF_FIELD}
    templates = request.app.state.templates
    return templates.TemplateResponse(request, template, {**context, **extra}, status_code=status)


def safe_next(target: str | None) -> str:
    """A local path to go to after login (never another site)."""
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/admin"
    return target


# --- login ---------------------------------------------------------------------------------


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, next: str = "/admin") -> HTMLResponse:  # noqa: A002
    """Render the login form (the admin token is the password)."""
    return _login_form(request, safe_next(next), None, 200)


def _login_form(request: Request, target: str, error: str | None, status: int) -> HTMLResponse:
    token = secrets.token_urlsafe(24)
    response = render(
        request, "admin/login.html", {"next": target, "error": error, "login_csrf": token}, status
    )
    secure = request.app.state.settings.cookie_secure or request.url.scheme == "https"
    response.set_cookie(
        LOGIN_CSRF_COOKIE,
        token,
        max_age=3600,
        httponly=True,
        samesite="strict",
        secure=secure,
        path="/admin",
    )
    return response


@router.post("/login", response_model=None)
def login(
    request: Request,
    password: Annotated[str, Form()] = "",
    csrf_token: Annotated[str, Form()] = "",
    next: Annotated[str, Form()] = "/admin",  # noqa: A002
) -> Response:
    """Check the login form's token; set the session cookie and go to ``next``.

    Failed passwords are rate limited per client address (``security.LoginLimiter``): once the
    limit is reached every attempt, right or wrong, is 429 with Retry-After until it expires.
    """
    limiter, client = request.app.state.login_limiter, _client(request)
    wait = limiter.retry_after(client)
    if wait is not None:
        message = f"Too many failed logins; try again in {wait} seconds."
        response = _login_form(request, safe_next(next), message, 429)
        response.headers["Retry-After"] = str(wait)
        return response
    expected = request.cookies.get(LOGIN_CSRF_COOKIE, "")
    if not expected or not hmac.compare_digest(expected, csrf_token):
        return _login_form(request, safe_next(next), "The form expired; please try again.", 403)
    if not auth.check_login_password(request.app.state.settings, password):
        limiter.failed(client)
        return _login_form(request, safe_next(next), "That is not the admin token.", 401)
    limiter.succeeded(client)
    response = RedirectResponse(safe_next(next), status_code=303)
    auth.login_session(response, request.app.state.settings, request=request)
    response.delete_cookie(LOGIN_CSRF_COOKIE, path="/admin")
    return response


def _client(request: Request) -> str:
    return request.app.state.login_limiter.client_of(request)


@router.post("/logout")
def logout(request: Request, csrf_token: Annotated[str, Form()] = "") -> RedirectResponse:
    """End the admin session."""
    auth.verify_csrf(request, csrf_token)
    response = RedirectResponse("/admin/login", status_code=303)
    auth.logout_session(response)
    return response


# --- studies -------------------------------------------------------------------------------


@router.get(".json")
def studies_json(_: auth.AdminPageDep, session: SessionDep) -> dict:
    """The study list as JSON."""
    return forms.studies_overview(session=session)


@router.get("", response_class=HTMLResponse)
def studies_page(request: Request, _: auth.AdminPageDep, session: SessionDep) -> HTMLResponse:
    """List the studies with their state and participant counts."""
    return render(request, "admin/studies.html", forms.studies_overview(session=session))


FormDep = Annotated[dict[str, str], Depends(forms.read_form)]


@router.get("/studies/new", response_class=HTMLResponse)
def new_study_page(request: Request, _: auth.AdminPageDep) -> HTMLResponse:
    """Render the empty study form (the defaults of StudyConfig)."""
    return render(request, "admin/study_form.html", forms.form_context(None, None))


@router.post("/studies", response_model=None)
def create_study(
    request: Request, _: auth.AdminPageDep, session: SessionDep, form: FormDep
) -> Response:
    """Create a draft study from the form; on invalid values show the form with the messages."""
    resources = request.app.state.resources
    result = forms.create_study(session=session, form=form, resources=resources)
    if isinstance(result, dict):
        return render(request, "admin/study_form.html", result, 422)
    return RedirectResponse(f"/admin/studies/{result}", status_code=303)


@router.get("/studies/{slug}/edit", response_class=HTMLResponse)
def edit_study_page(
    request: Request, slug: str, _: auth.AdminPageDep, session: SessionDep
) -> HTMLResponse:
    """Render the study form filled with the study's configuration."""
    context = forms.edit_context(session=session, slug=slug)
    return render(request, "admin/study_form.html", context)


@router.post("/studies/{slug}/edit", response_model=None)
def edit_study(
    request: Request, slug: str, _: auth.AdminPageDep, session: SessionDep, form: FormDep
) -> Response:
    """Save the edited configuration (refused once a participant has started)."""
    resources = request.app.state.resources
    result = forms.update_study(session=session, slug=slug, form=form, resources=resources)
    if isinstance(result, dict):
        return render(request, "admin/study_form.html", result, 422)
    return RedirectResponse(f"/admin/studies/{result}", status_code=303)


@router.post("/studies/{slug}/status")
def set_status(
    request: Request,
    slug: str,
    _: auth.AdminPageDep,
    session: SessionDep,
    action: Annotated[str, Form()],
    csrf_token: Annotated[str, Form()] = "",
) -> RedirectResponse:
    """Open, pause or close a study."""
    auth.verify_csrf(request, csrf_token)
    admin.set_status(session=session, slug=slug, action=action)
    return RedirectResponse(f"/admin/studies/{slug}", status_code=303)


@router.post("/studies/{slug}/dry-run")
def start_dry_run(
    request: Request,
    slug: str,
    _: auth.AdminPageDep,
    session: SessionDep,
    n: Annotated[int, Form()] = 5,
    user: Annotated[str, Form()] = "oracle",
    csrf_token: Annotated[str, Form()] = "",
) -> JSONResponse:
    """Start a dry run of ``n`` simulated participants; return the job to poll."""
    auth.verify_csrf(request, csrf_token)
    job = forms.start_dry_run(request=request, session=session, slug=slug, n=n, user=user)
    return JSONResponse(job, status_code=202)


# --- dashboard, participants, analysis -----------------------------------------------------


def _dashboard(request: Request, session: SessionDep, slug: str, cohort: Cohort) -> dict:
    """The study page's context, for the page and its JSON twin alike (add keys here)."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    context = dashboard.study_dashboard(session=session, study=study, cohort=cohort)
    clip_seconds = request.app.state.resources.clip_seconds(config_of(study))
    context["recruitment"] = recruitment.recruitment_info(
        session, study, str(request.base_url), clip_seconds
    )
    context["actions"] = admin.allowed_actions(study.status)  # the status buttons shown
    return context


@router.get("/studies/{slug}.json")
def dashboard_json(
    request: Request, slug: str, _: auth.AdminPageDep, session: SessionDep, cohort: CohortDep
) -> dict:
    """The live dashboard of a study as JSON (polled by the page)."""
    return _dashboard(request, session, slug, cohort)


@router.get("/studies/{slug}", response_class=HTMLResponse)
def dashboard_page(
    request: Request, slug: str, _: auth.AdminPageDep, session: SessionDep, cohort: CohortDep
) -> HTMLResponse:
    """Render the live dashboard of a study."""
    context = _dashboard(request, session, slug, cohort)
    return render(request, "admin/study.html", context)


def _analysis(request: Request, session: SessionDep, slug: str, cohort: Cohort) -> dict:
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    resources = request.app.state.resources
    context = analysis.study_analysis(
        session=session, study=study, resources=resources, cohort=cohort
    )
    return {**context, "query": dashboard.cohort_query(cohort)}  # the page's links keep it


@router.get("/studies/{slug}/analysis.json")
def analysis_json(
    request: Request, slug: str, _: auth.AdminPageDep, session: SessionDep, cohort: CohortDep
) -> dict:
    """The study-wide analysis (Section VII), overall and per condition, as JSON."""
    return _analysis(request, session, slug, cohort)


@router.get("/studies/{slug}/analysis", response_class=HTMLResponse)
def analysis_page(
    request: Request, slug: str, _: auth.AdminPageDep, session: SessionDep, cohort: CohortDep
) -> HTMLResponse:
    """Render the study-wide analysis with its figures and tests."""
    context = _analysis(request, session, slug, cohort)
    figures = analysis_figures(context)
    return render(request, "admin/analysis.html", {**context, "figures": figures})


def _participant(request: Request, session: SessionDep, pid: str, iteration: int | None) -> dict:
    participant = participants.get_participant_or_raise(session=session, participant_id=pid)
    return dashboard.participant_detail(
        session=session,
        participant=participant,
        resources=request.app.state.resources,
        iteration=iteration,
    )


@router.get("/participants/{pid}.json")
def participant_json(
    request: Request,
    pid: str,
    _: auth.AdminPageDep,
    session: SessionDep,
    iteration: int | None = None,
) -> dict:
    """One participant's answers, posterior and ratings as JSON."""
    return _participant(request, session, pid, iteration)


@router.get("/participants/{pid}", response_class=HTMLResponse)
def participant_page(
    request: Request,
    pid: str,
    _: auth.AdminPageDep,
    session: SessionDep,
    iteration: int | None = None,
) -> HTMLResponse:
    """Render one participant: answers with clips, posterior charts, diagnostics, ratings."""
    context = _participant(request, session, pid, iteration)
    figures = participant_figures(context)
    speed = request.app.state.settings.clip_speed
    return render(
        request, "admin/participant.html", {**context, "figures": figures, "clip_speed": speed}
    )


@router.get("/participants/{pid}/clips/{db_query}/{node}.json")
def participant_clip(
    request: Request, pid: str, db_query: int, node: int, _: auth.AdminPageDep, session: SessionDep
) -> dict:
    """The clip of one node of a query the participant was shown (for replay)."""
    participant = participants.get_participant_or_raise(session=session, participant_id=pid)
    return dashboard.shown_clip(
        session=session,
        participant=participant,
        resources=request.app.state.resources,
        db_query=db_query,
        node=node,
    )


@router.post("/participants/{pid}/delete")
def delete_participant(
    request: Request,
    pid: str,
    _: auth.AdminPageDep,
    session: SessionDep,
    csrf_token: Annotated[str, Form()] = "",
) -> RedirectResponse:
    """Delete all of a participant's data (GDPR) and go back to their study."""
    auth.verify_csrf(request, csrf_token)
    participant = participants.get_participant_or_raise(session=session, participant_id=pid)
    slug = participant.study.slug
    participants.delete_participant(session=session, participant_id=pid)
    return RedirectResponse(f"/admin/studies/{slug}?deleted=1", status_code=303)
