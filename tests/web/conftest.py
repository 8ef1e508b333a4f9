"""Fixtures of the API tests: a real app on a real SQLite file made by the migration."""

from __future__ import annotations

import shutil
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import func, select

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette prefers httpx2; httpx works
    from fastapi.testclient import TestClient

from app.driving.querydb import build_query_database
from app.study import migrate, studies
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.models import Base
from app.study.studies import StudyConfig
from app.web.app import create_app
from app.web.settings import Settings
from tests.web.helpers import ADMIN_TOKEN, SLUG


@pytest.fixture(scope="session")
def query_db_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small query database (n = 300) shared by every test."""
    path = tmp_path_factory.mktemp("querydb") / "q300.npz"
    build_query_database(300, 2, 0).save(path)
    return path


@pytest.fixture(scope="session")
def migrated_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An empty database file made by the Alembic migration, copied for each test."""
    path = tmp_path_factory.mktemp("template") / "template.sqlite3"
    migrate.upgrade(f"sqlite:///{path}")
    return path


@dataclass
class Env:
    """One test's app, its database and a way to make clients and participants."""

    app: object
    url: str
    engine: object
    clients: list

    def client(self) -> TestClient:
        """A new browser-like client (its own cookie jar)."""
        client = TestClient(self.app, raise_server_exceptions=True)
        client.__enter__()
        self.clients.append(client)
        return client

    def count(self, model: type[Base]) -> int:
        """Rows in ``model``'s table."""
        with make_sessionmaker(self.engine)() as session:
            return int(session.scalar(select(func.count()).select_from(model)))

    def counts(self) -> dict[str, int]:
        """Row counts of every table."""
        return {m.__tablename__: self.count(m) for m in _models()}


def _models() -> list[type[Base]]:
    return [mapper.class_ for mapper in Base.registry.mappers]


@pytest.fixture
def make_env(
    tmp_path: Path, query_db_path: Path, migrated_template: Path
) -> Iterator[Callable[..., Env]]:
    """Build an app whose database has one study ``test`` configured by keyword overrides."""
    made: list[Env] = []

    def build(**config: object) -> Env:
        db_file = tmp_path / f"study{len(made)}.sqlite3"
        shutil.copy(migrated_template, db_file)
        url = f"sqlite:///{db_file}"
        settings = Settings(
            environment="test",
            secret_key="not-a-placeholder",
            database_url=url,
            selection_workers=1,
            admin_token=ADMIN_TOKEN,
        )
        engine = make_engine(url)
        defaults = dict(n_queries=2, n_ratings=1, samples=200, planner_restarts=1)
        cfg = StudyConfig(query_db=str(query_db_path), **{**defaults, **config})
        with transaction(make_sessionmaker(engine)) as session:
            studies.create(session=session, slug=SLUG, name="Test study", config=cfg)
        env = Env(create_app(settings), url, engine, [])
        made.append(env)
        return env

    yield build
    for env in made:
        for client in env.clients:
            client.__exit__(None, None, None)
        env.engine.dispose()


@pytest.fixture
def env(make_env: Callable[..., Env]) -> Env:
    """The default test app: N = 2 queries, 1 rating item, M = 200."""
    return make_env()
