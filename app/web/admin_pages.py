"""The researcher dashboard under /admin (login, studies, participants, analysis)."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter(prefix="/admin", tags=["admin pages"], include_in_schema=False)
