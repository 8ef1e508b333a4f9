"""Fixtures for the report tests: a small query database built once."""

from __future__ import annotations

import pytest

from app.driving.querydb import QueryDatabase, build_query_database


@pytest.fixture(scope="session")
def tiny_db() -> QueryDatabase:
    """Nine queries with s = 1 (three segments each)."""
    return build_query_database(9, subqueries=1, seed=4)
