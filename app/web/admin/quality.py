"""The admin API of data quality (issue 12): a study's exclusion list, flagged sessions and
check pass rates. Every route requires the admin token or an admin session
(``app.web.auth.require_admin``; cookie writes need the CSRF header or a same-origin page)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Response
from pydantic import StringConstraints

from app.study import exclusions, studies
from app.study.research import quality
from app.web.auth import require_admin
from app.web.deps import SessionDep
from app.web.storable import StorableModel

router = APIRouter(
    prefix="/api/v1/admin/studies/{slug}", tags=["admin"], dependencies=[Depends(require_admin)]
)


class ExclusionIn(StorableModel):
    """Exclude one participant by hand, with a reason."""

    participant_id: Annotated[str, StringConstraints(max_length=36)]
    reason: Annotated[str, StringConstraints(max_length=exclusions.MAX_REASON)]


@router.get("/exclusions")
def list_exclusions(slug: str, session: SessionDep) -> list[dict]:
    """List the study's exclusions (participant, rule, reason, when, by), oldest first."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    return exclusions.list_exclusions(session=session, study=study)


@router.post("/exclusions", status_code=201)
def exclude(slug: str, body: ExclusionIn, session: SessionDep) -> dict:
    """Exclude a participant by hand (409 if already excluded, 404 if not of this study)."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    return exclusions.create(
        session=session, study=study, participant_id=body.participant_id, reason=body.reason
    )


@router.delete("/exclusions/{participant_id}", status_code=204)
def re_include(slug: str, participant_id: str, session: SessionDep) -> Response:
    """Re-include a participant: delete their exclusion (404 if they have none)."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    exclusions.delete(session=session, study=study, participant_id=participant_id)
    return Response(status_code=204)


@router.get("/quality")
def study_quality(slug: str, session: SessionDep) -> dict:
    """Return the study's exclusions, flagged sessions and check pass rates (the JSON twin
    of the dashboard's data-quality section)."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    summary = quality.study_summary(session=session, study=study)
    return {"exclusions": exclusions.list_exclusions(session=session, study=study), **summary}
