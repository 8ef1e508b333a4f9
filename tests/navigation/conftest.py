"""Shared fixtures for the navigation-world tests: tiny databases, built once per session."""

from __future__ import annotations

import pytest

from app.navigation.querydb import NavigationDatabase, build_navigation_database


@pytest.fixture(scope="session")
def nav_db() -> NavigationDatabase:
    """20 queries, s = 2."""
    return build_navigation_database(20, subqueries=2, seed=7)


@pytest.fixture(scope="session")
def nav_file(nav_db, tmp_path_factory):
    """``nav_db`` saved to a file."""
    path = tmp_path_factory.mktemp("nav") / "nav.npz"
    nav_db.save(path)
    return path
