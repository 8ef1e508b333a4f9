"""Study operations of issue 12: preview, clone, the recruitment panel's JSON twin and the
configuration versions (dashboard routes under /admin, API routes under /api/v1/admin)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Form, Request
from fastapi.responses import RedirectResponse
from pydantic import BaseModel, ConfigDict

from app.study import studies
from app.study.config import config_of
from app.study.models import StudyConfigVersion
from app.study.research import admin
from app.study.session import participants, recruitment
from app.web import auth
from app.web.admin.api import counted
from app.web.admin.schemas import Name, Slug, StudyOut
from app.web.deps import COOKIE_PREFIX, SessionDep
from app.web.storable import StorableModel, check_form

router = APIRouter()
api = APIRouter(prefix="/api/v1/admin", tags=["admin"], dependencies=[Depends(auth.require_admin)])


class CloneIn(StorableModel):
    """The slug and name of a study's copy."""

    model_config = ConfigDict(extra="forbid")

    slug: Slug
    name: Name


def base_url(request: Request) -> str:
    """This server's address as participants reach it (the forwarded scheme behind a proxy)."""
    return str(request.base_url).rstrip("/")


# --- dashboard -------------------------------------------------------------------------------


@router.get("/admin/studies/{slug}/preview", include_in_schema=False)
def preview(
    request: Request,
    slug: str,
    _: auth.AdminPageDep,
    session: SessionDep,
    condition: str | None = None,
) -> RedirectResponse:
    """Start a preview of the study (draft, open or paused) and go to its participant page."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    owner = auth.session_id(request) or ""
    _participant, token = participants.start_preview(
        session=session, study=study, owner=owner, condition=condition
    )
    response = RedirectResponse(f"/s/{study.slug}", status_code=303)
    secure = request.app.state.settings.cookie_secure or request.url.scheme == "https"
    response.set_cookie(
        COOKIE_PREFIX + study.slug, token, httponly=True, samesite="lax", path="/", secure=secure
    )
    return response


@router.post("/admin/studies/{slug}/clone", include_in_schema=False)
def clone_form(
    request: Request,
    slug: str,
    _: auth.AdminPageDep,
    session: SessionDep,
    new_slug: Annotated[str, Form()] = "",
    name: Annotated[str, Form()] = "",
    csrf_token: Annotated[str, Form()] = "",
) -> RedirectResponse:
    """Clone the study from the dashboard's form and go to the copy."""
    auth.verify_csrf(request, csrf_token)
    check_form({"new_slug": new_slug, "name": name})
    copy = admin.clone_study(
        session=session,
        slug=slug,
        new_slug=new_slug.strip(),
        name=name.strip(),
        resources=request.app.state.resources,
    )
    return RedirectResponse(f"/admin/studies/{copy.slug}", status_code=303)


# --- admin API -------------------------------------------------------------------------------


@api.post("/studies/{slug}/clone", status_code=201)
def clone_study(slug: str, body: CloneIn, request: Request, session: SessionDep) -> StudyOut:
    """Create a draft copy of a study (configuration, texts, conditions; a new pilot key)."""
    copy = admin.clone_study(
        session=session,
        slug=slug,
        new_slug=body.slug,
        name=body.name,
        resources=request.app.state.resources,
    )
    return counted(copy, session)


@api.get("/studies/{slug}/recruitment")
def recruitment_json(slug: str, request: Request, session: SessionDep) -> dict:
    """The recruitment panel as JSON: links, codes, pilot and preview, target and quotas."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    clip_seconds = request.app.state.resources.clip_seconds(config_of(study))
    return recruitment.recruitment_info(session, study, base_url(request), clip_seconds)


class ConfigVersionOut(BaseModel):
    """One stored configuration of a study."""

    version: int
    changed: list[str]
    config: dict
    created_at: datetime


@api.get("/studies/{slug}/config-versions")
def config_versions(slug: str, session: SessionDep) -> list[ConfigVersionOut]:
    """Every configuration the study has had, oldest first, with the keys each changed."""
    return [_version_out(v) for v in admin.config_versions(session=session, slug=slug)]


def _version_out(row: StudyConfigVersion) -> ConfigVersionOut:
    return ConfigVersionOut(
        version=row.version,
        changed=row.changed,
        config=row.config,
        created_at=row.created_at,
    )


router.include_router(api)
