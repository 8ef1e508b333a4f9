"""The admin REST API under /api/v1 (studies, exports, posteriors, deletion, dry runs)."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter(prefix="/api/v1", tags=["admin"])
