"""Fixtures of the API tests: a real app on a real database made by the migration.

SQLite files by default; a fresh PostgreSQL database per test when ``RDYN_TEST_DATABASE_URL``
is set (``.ci/run`` runs this suite both ways).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NoReturn

import pytest
from sqlalchemy import create_engine, func, make_url, select
from sqlalchemy.pool import NullPool

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette prefers httpx2; httpx works
    from fastapi.testclient import TestClient

from app.driving.querydb import build_query_database
from app.study import migrate
from app.study.config import EDITABLE, StudyConfig
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.learning.runtime import LearningRuntime
from app.study.models import Base
from app.study.research import admin
from app.web.app import create_app
from app.web.settings import Settings
from tests.browser.harness import launch, stop
from tests.web.helpers import ADMIN_TOKEN, SLUG


def create_open_study(*, session, **study: object) -> None:  # noqa: ANN001
    """Create an open study (``slug``, ``name``, ``config``) through the API's path
    (``admin.create_study``: every check)."""
    resources = LearningRuntime()
    try:
        admin.create_study(session=session, resources=resources, open_now=True, **study)
    finally:
        resources.close()


def add_open_study(url: str, *, name: str, config: StudyConfig) -> None:
    """Add the open study ``test`` with ``config`` (its editable settings) to the database."""
    engine = make_engine(url)
    with transaction(make_sessionmaker(engine)) as session:
        editable = {k: getattr(config, k) for k in EDITABLE}
        create_open_study(session=session, slug=SLUG, name=name, config=editable)
    engine.dispose()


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


PG_URL_ENV = "RDYN_TEST_DATABASE_URL"  # e.g. the URL printed by scripts/pg_test_server.sh
PG_SERVER_ENV = "RDYN_TEST_PG_URL"  # a server for the PostgreSQL tests only (the suite: SQLite)


def skip_without_postgresql() -> NoReturn:
    """Skip a test that needs a PostgreSQL server (fail under CI=true, where it must run)."""
    reason = (
        f"no PostgreSQL server: set {PG_SERVER_ENV} or {PG_URL_ENV} "
        "(scripts/pg_test_server.sh start prints one)"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true requires the PostgreSQL tests to run, but {reason}")
    pytest.skip(reason)


class PgDatabases:
    """Create and drop databases on the PostgreSQL server of ``RDYN_TEST_DATABASE_URL``."""

    def __init__(self, url: str) -> None:
        self.url = make_url(url)
        self.admin = create_engine(self.url, isolation_level="AUTOCOMMIT", poolclass=NullPool)
        self.template: str | None = None

    def url_of(self, name: str) -> str:
        return self.url.set(database=name).render_as_string(hide_password=False)

    def create(self, *, migrated: bool) -> str:
        """A new database (a copy of the migrated template when ``migrated``); its URL."""
        if migrated and self.template is None:
            self.template = f"rdyn_tpl_{uuid.uuid4().hex[:12]}"
            self._execute(f'CREATE DATABASE "{self.template}"')
            migrate.upgrade(self.url_of(self.template))
        name = f"rdyn_t_{uuid.uuid4().hex[:12]}"
        template = f' TEMPLATE "{self.template}"' if migrated else ""
        self._execute(f'CREATE DATABASE "{name}"{template}')
        return self.url_of(name)

    def drop(self, url: str) -> None:
        self._execute(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)')

    def close(self) -> None:
        if self.template is not None:
            self.drop(self.url_of(self.template))
        self.admin.dispose()

    def _execute(self, sql: str) -> None:
        with self.admin.connect() as conn:
            conn.exec_driver_sql(sql)


@pytest.fixture(scope="session")
def pg_databases() -> Iterator[PgDatabases | None]:
    """The PostgreSQL server to test against, or None (then every test uses SQLite)."""
    url = os.environ.get(PG_URL_ENV)
    if not url:
        yield None
        return
    databases = PgDatabases(url)
    yield databases
    databases.close()


@pytest.fixture
def fresh_database(
    migrated_template: Path, pg_databases: PgDatabases | None
) -> Iterator[Callable[..., str]]:
    """Make a new database for this test (dropped after it): ``fresh_database(path)`` → URL.

    SQLite: a copy of the migrated template at ``path``. With ``RDYN_TEST_DATABASE_URL``: a new
    PostgreSQL database cloned from a migrated one. ``migrated=False`` gives an empty database.
    """
    made: list[str] = []

    def build(path: Path, *, migrated: bool = True) -> str:
        if pg_databases is None:
            if migrated:
                shutil.copy(migrated_template, path)
            made.append(f"sqlite:///{path}")
        else:
            made.append(pg_databases.create(migrated=migrated))
        return made[-1]

    yield build
    if pg_databases is not None:
        for url in made:
            pg_databases.drop(url)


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
        """Row counts of every table of study data (not the servers' own monitoring rows)."""
        return {m.__tablename__: self.count(m) for m in _models()}


# written by the servers themselves (heartbeats every few seconds, 5xx responses), not data
OPERATIONAL_TABLES = ("worker_heartbeats", "server_errors")


def _models() -> list[type[Base]]:
    mappers = Base.registry.mappers
    return [m.class_ for m in mappers if m.class_.__tablename__ not in OPERATIONAL_TABLES]


@pytest.fixture
def make_env(
    tmp_path: Path, query_db_path: Path, fresh_database: Callable[..., str]
) -> Iterator[Callable[..., Env]]:
    """Build an app whose database has one study ``test`` configured by keyword overrides."""
    made: list[Env] = []

    def build(server: dict | None = None, **config: object) -> Env:
        """``server``: Settings overrides (e.g. learning processes); ``config``: the study's."""
        url = fresh_database(tmp_path / f"study{len(made)}.sqlite3")
        settings = Settings(
            environment="test",
            secret_key="not-a-placeholder",
            database_url=url,
            selection_workers=1,
            learning_workers=0,  # in-thread; test_learning_workers.py covers the processes
            planner_workers=0,  # in-thread; test_background_planning.py covers the planner process
            step_deadline=0.0,  # requests wait for their steps; test_step_deadline.py covers it
            admin_token=ADMIN_TOKEN,
        )
        settings = replace(settings, **(server or {}))
        engine = make_engine(url)
        defaults = dict(n_queries=2, n_ratings=1, samples=200, planner_restarts=1)
        cfg = {"query_db": str(query_db_path), **defaults, **config}
        with transaction(make_sessionmaker(engine)) as session:
            create_open_study(session=session, slug=SLUG, name="Test study", config=cfg)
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


# --- a real `rdyn serve` (fault, dry-run and commit tests) ----------------------------------


@dataclass
class Server:
    """One ``rdyn serve`` process on a free loopback port."""

    process: subprocess.Popen
    url: str


def launch_server(env: dict[str, str], log: Path) -> Server:
    """Start ``rdyn serve`` with ``env`` on a free loopback port (output to ``log``) and wait
    until it answers."""
    return Server(*launch(env, log, f"/api/v1/studies/{SLUG}"))


def server_env(database_url: str, *, learning_workers: int) -> dict[str, str]:
    """The environment of a test ``rdyn serve``: this one's minus fault points, a test
    secret and admin token, in-process selection, ``learning_workers`` learning processes."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RDYN_FAULT_")}
    env.update(
        DATABASE_URL=database_url,
        RDYN_ENVIRONMENT="test",
        RDYN_SECRET_KEY="not-a-placeholder",
        RDYN_ADMIN_TOKEN=ADMIN_TOKEN,
        RDYN_SELECTION_WORKERS="1",
        RDYN_LEARNING_WORKERS=str(learning_workers),
        RDYN_STEP_DEADLINE="0",  # responses carry their steps, whatever the machine's load
    )
    return env


@pytest.fixture
def study_db(tmp_path: Path, migrated_template: Path, query_db_path: Path) -> Callable[..., Path]:
    """``study_db(name, n_ratings)``: a migrated SQLite file in this test's directory with the
    fault tests' study ``test`` (``test_faults.make_study_db``); its path."""
    from tests.web.test_faults import make_study_db

    def make(name: str, n_ratings: int) -> Path:
        path = tmp_path / name
        make_study_db(path, migrated_template, query_db_path, n_ratings)
        return path

    return make


@pytest.fixture
def servers(tmp_path: Path) -> Iterator[Callable[..., Server]]:
    """``servers(env, grace=0)`` starts an ``rdyn serve`` with ``env``; at the end each is
    stopped (SIGTERM and ``grace`` seconds, then SIGKILL)."""
    started: list[tuple[Server, float]] = []

    def start(env: dict[str, str], grace: float = 0.0) -> Server:
        server = launch_server(env, tmp_path / f"server{len(started)}.log")
        started.append((server, grace))
        return server

    yield start
    for server, grace in started:
        stop(server.process, grace)


@pytest.fixture
def serve(servers: Callable[..., Server]) -> Callable[..., Server]:
    """``serve(db_path, fault=None, after=1)`` starts a server; every one is killed at the end."""

    def start(db_path: Path, fault: str | None = None, after: int = 1) -> Server:
        # one learning process: updates and selections run there (the default's path), and a
        # fault point's n-th hit counts in one process as it would in the server's thread
        env = server_env(f"sqlite:///{db_path}", learning_workers=1)
        if fault is not None:
            env.update(RDYN_FAULT_POINT=fault, RDYN_FAULT_AFTER=str(after))
        return servers(env)

    return start
