"""The admin REST API under /api/v1/admin (studies, exports, posteriors, deletion, dry runs).

Every route here requires the admin token (``Authorization: Bearer``) or an admin session
(``app.web.auth.require_admin``). The routes that were under ``/api/v1`` before the one admin
prefix keep their old paths as aliases (``OLD_PATHS``): the same endpoint, checks and answers,
hidden from the OpenAPI schema (docs/admin-api.md, "Old paths").
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import StreamingResponse
from fastapi.routing import APIRoute
from sqlalchemy.orm import Session

from app.study import studies
from app.study.errors import NotFoundError
from app.study.models import Study
from app.study.research import admin, exports, monitoring, psychds
from app.study.session import participants
from app.web.admin.schemas import (
    CohortDep,
    DryRunIn,
    MonitoringCohortDep,
    StudyIn,
    StudyOut,
    StudyPatch,
)
from app.web.auth import require_admin
from app.web.deps import SessionDep
from app.web.dryrun.jobs import jobs_of

API = "/api/v1"
PREFIX = f"{API}/admin"
documented = APIRouter(prefix=PREFIX, tags=["admin"], dependencies=[Depends(require_admin)])
MEDIA = {"csv": "text/csv; charset=utf-8", "json": "application/json"}


def study_out(study: Study, counts: dict) -> StudyOut:
    """The API view of a study, with its participant counts."""
    return StudyOut(
        slug=study.slug,
        name=study.name,
        status=study.status,
        is_open=study.status == "open",  # kept in the API; the table has status only
        config_version=study.config_version,
        config=study.config,
        counts=counts,
    )


def counted(study: Study, session: Session) -> StudyOut:
    """``study_out`` with the study's counts read now (after the request's changes)."""
    return study_out(study, admin.counts(session=session, study=study))


@documented.get("/studies")
def list_studies(session: SessionDep) -> list[StudyOut]:
    """List every study (draft, open, paused, closed) with participant counts."""
    return [study_out(s.study, s.counts) for s in admin.list_studies(session=session)]


@documented.post("/studies", status_code=201)
def create_study(body: StudyIn, request: Request, session: SessionDep) -> StudyOut:
    """Create a draft study from a validated configuration."""
    study = admin.create_study(
        session=session,
        slug=body.slug,
        name=body.name,
        config=body.config.changes(),
        resources=request.app.state.resources,
    )
    return counted(study, session)


@documented.get("/studies/{slug}")
def get_study(slug: str, session: SessionDep) -> StudyOut:
    """Return one study (any status) with its configuration and counts."""
    return counted(studies.get_or_raise(session=session, slug=slug, open_only=False), session)


@documented.patch("/studies/{slug}")
def update_study(slug: str, body: StudyPatch, request: Request, session: SessionDep) -> StudyOut:
    """Rename a study or change its configuration (409 once a participant started)."""
    study = admin.update_study(
        session=session,
        slug=slug,
        name=body.name,
        config=body.config.changes() if body.config else None,
        resources=request.app.state.resources,
    )
    return counted(study, session)


def _status_route(action: str) -> None:
    def change_status(slug: str, session: SessionDep) -> StudyOut:
        return counted(admin.set_status(session=session, slug=slug, action=action), session)

    change_status.__doc__ = f"{action.capitalize()} a study."
    change_status.__name__ = f"{action}_study"
    documented.post(f"/studies/{{slug}}/{action}")(change_status)


for _action in admin.ACTIONS:
    _status_route(_action)


@documented.get(
    "/studies/{slug}/export/psychds.zip",
    responses={200: {"content": {"application/zip": {"schema": {"type": "string"}}}}},
)
def export_psychds(
    slug: str, request: Request, session: SessionDep, cohort: CohortDep
) -> StreamingResponse:
    """Download every export of the cohort as one Psych-DS dataset (ZIP)."""
    state = request.app.state
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    body = psychds.build(
        session=session,
        sessions=state.sessions,
        resources=state.resources,
        study=study,
        cohort=cohort,
    )
    name = f"study-{psychds.keyword(slug)}_psychds.zip"
    headers = {"Content-Disposition": f'attachment; filename="{name}"'}
    return StreamingResponse(body, media_type="application/zip", headers=headers)


EXPORT_TYPES = {"text/csv": {"schema": {"type": "string"}}, "application/json": {}}


@documented.get("/studies/{slug}/export/{filename}", responses={200: {"content": EXPORT_TYPES}})
def export(
    slug: str, filename: str, request: Request, session: SessionDep, cohort: CohortDep
) -> StreamingResponse:
    """Stream one export (``participants|subqueries|ratings|posteriors|events|summary`` as
    ``.csv`` or ``.json``) of the cohort (default: real participants, exclusions respected)."""
    kind, _, fmt = filename.partition(".")
    if fmt not in exports.FORMATS:
        raise NotFoundError(f"unknown export format {fmt!r} (csv or json)")
    state = request.app.state
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    job = exports.Export(sessions=state.sessions, resources=state.resources, study=study, kind=kind)
    rows = job.rows(cohort)
    session.commit()  # release SQLite's write lock: the rows are read in their own transactions
    body = (exports.csv_lines if fmt == "csv" else exports.json_chunks)(job.columns(), rows)
    headers = {"Content-Disposition": f'attachment; filename="{slug}-{filename}"'}
    return StreamingResponse(body, media_type=MEDIA[fmt], headers=headers)


@documented.get("/studies/{slug}/monitoring")
def study_monitoring(slug: str, session: SessionDep, cohort: MonitoringCohortDep) -> dict:
    """Return a study's monitoring: time in step and stuck participants, the funnel, worker
    health and server errors (default: real participants, the excluded ones included)."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    return monitoring.study_monitoring(session=session, study=study, cohort=cohort)


@documented.get("/participants/{participant_id}/posterior")
def participant_posterior(
    participant_id: str, session: SessionDep, iteration: int | None = Query(None, ge=0, le=10**6)
) -> dict:
    """Return a participant's posterior samples after ``iteration`` queries (default latest)."""
    return admin.participant_posterior(
        session=session, participant_id=participant_id, iteration=iteration
    )


@documented.delete("/participants/{participant_id}")
def delete_participant(participant_id: str, session: SessionDep) -> dict:
    """Delete all of a participant's data (GDPR erasure)."""
    deleted = participants.delete_participant(session=session, participant_id=participant_id)
    return {"deleted": deleted}


@documented.post("/studies/{slug}/dry-run", status_code=202)
def start_dry_run(slug: str, body: DryRunIn, request: Request, session: SessionDep) -> dict:
    """Start a dry run of simulated participants in a background thread; return its job."""
    admin.get_for_dry_run(session=session, slug=slug)
    jobs = jobs_of(request.app)
    job = jobs.start(
        session=session, app=request.app, slug=slug, n=body.n, user=body.user, queries=body.queries
    )
    return job.as_dict()


@documented.get("/dry-runs/{job_id}")
def dry_run_status(job_id: str, request: Request, session: SessionDep) -> dict:
    """Return a dry run's status and, when finished, its result."""
    return jobs_of(request.app).get_or_raise(job_id, session=session).as_dict()


# The paths of the routes above before issue 28 gave the admin API one prefix (relative to
# /api/v1): kept as aliases. GET /api/v1/studies[/{slug}] were never admin routes (the public
# ones of api.py), so the listing and the detail have no alias.
OLD_PATHS = {
    ("POST", "/studies"),
    ("PATCH", "/studies/{slug}"),
    *(("POST", f"/studies/{{slug}}/{action}") for action in admin.ACTIONS),
    ("GET", "/studies/{slug}/export/{filename}"),
    ("GET", "/participants/{participant_id}/posterior"),
    ("DELETE", "/participants/{participant_id}"),
    ("POST", "/studies/{slug}/dry-run"),
    ("GET", "/dry-runs/{job_id}"),
}


def old_path_aliases(routes: list) -> APIRouter:
    """A router of the ``OLD_PATHS`` of ``routes``: each the same endpoint with the same
    dependencies (the admin check), status code, response model and responses."""
    aliases = APIRouter(prefix=API, include_in_schema=False)
    for route in routes:
        if not isinstance(route, APIRoute):
            continue
        path = route.path.removeprefix(PREFIX)
        for method in sorted(route.methods):
            if (method, path) in OLD_PATHS:
                aliases.add_api_route(
                    path,
                    route.endpoint,
                    methods=[method],
                    name=f"{route.name}_old_path",
                    status_code=route.status_code,
                    response_model=route.response_model,
                    responses=route.responses,
                    dependencies=route.dependencies,
                )
    return aliases


router = APIRouter()  # what the app includes: the documented routes, then their old paths
router.include_router(documented)
router.include_router(old_path_aliases(documented.routes))
