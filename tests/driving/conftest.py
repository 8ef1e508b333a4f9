"""Shared fixtures for the driving-world tests."""

from __future__ import annotations

import pytest

from app.driving.querydb import QueryDatabase, build_query_database


@pytest.fixture(scope="session")
def small_db() -> QueryDatabase:
    """A small database built once per test session (s = 2)."""
    return build_query_database(40, subqueries=2, seed=11)


@pytest.fixture(scope="session")
def default_settings_db() -> QueryDatabase:
    """A database built with the default settings (same generator as the 10 000-query one)."""
    return build_query_database(600, subqueries=2, seed=0)
