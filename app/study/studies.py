"""Study lookups: get / get_or_raise / list_open (studies are created by
``app.study.research.admin.create_study``)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.study.errors import NotFoundError
from app.study.models import Study


def get(*, session: Session, slug: str) -> Study | None:
    """Return the study with ``slug``, or None."""
    return session.scalars(select(Study).where(Study.slug == slug)).one_or_none()


def get_or_raise(*, session: Session, slug: str, open_only: bool = True) -> Study:
    """Return the study with ``slug`` (``open_only``: only if open) or raise NotFoundError.

    The one lookup: participants' routes use ``open_only``, the researcher's services not.
    (Studies are created by ``app.study.research.admin.create_study`` only, whoever creates them.)
    """
    study = get(session=session, slug=slug)
    if study is None:
        raise NotFoundError(f"no {'open ' if open_only else ''}study {slug!r}")
    if open_only and study.status != "open":
        raise NotFoundError(f"no open study {slug!r}")
    return study


def list_open(*, session: Session) -> list[Study]:
    """Return every open study, oldest first."""
    stmt = select(Study).where(Study.status == "open").order_by(Study.id)
    return list(session.scalars(stmt))
