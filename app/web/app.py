"""The app factory: ``create_app(settings)`` builds a configured FastAPI application."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import replace
from pathlib import Path

import anyio.to_thread
import jinja2
from fastapi import Depends, FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from sqlalchemy.orm import Session, sessionmaker

from app.study import studies
from app.study.config import config_of
from app.study.db import make_engine, make_sessionmaker
from app.study.learning.runtime import LearningRuntime
from app.study.research import monitoring
from app.study.session import background
from app.web import api, dryrun, errors, media, pages, security, storable
from app.web.admin import api as admin_api
from app.web.admin import pages as admin_pages
from app.web.admin import study_ops as admin_study_ops
from app.web.admin.quality import router as quality_router
from app.web.auth import ensure_admin_token
from app.web.settings import Settings


def create_app(settings: Settings) -> FastAPI:
    """Build the app for ``settings``: database, learning runtime, routers, error pages."""
    settings = settings.validated()
    settings = replace(settings, admin_token=ensure_admin_token(settings))
    engine = make_engine(settings.database_url)
    sessions = make_sessionmaker(engine)
    resources = learning_runtime(settings, sessions)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        # the sync routes' threadpool (anyio's default: 40 threads, too few for 200 participants)
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.threads
        await run_in_threadpool(warm_up, app)
        # this process's heartbeat rows (the monitoring page's worker health)
        heartbeat = monitoring.HeartbeatWriter(
            sessions,
            lambda: monitoring.process_report(resources, {"busy_503": errors.busy_responses()}),
        )
        await run_in_threadpool(heartbeat.start)  # the first beat before the first request
        yield
        heartbeat.close()
        resources.close()  # its background planner first
        engine.dispose()

    # every route's path and query parameters: one answer to a NUL on every backend
    url_check = [Depends(storable.check_url)]
    app = FastAPI(title="Reward Dynamics Lab", lifespan=lifespan, dependencies=url_check)
    app.state.settings, app.state.engine, app.state.sessions = settings, engine, sessions
    app.state.resources = resources
    app.state.templates = templates(settings)
    Path(settings.static_dir).mkdir(parents=True, exist_ok=True)
    app.mount("/static", StaticFiles(directory=settings.static_dir), name="static")
    for router in ROUTERS:
        app.include_router(router)
    errors.install(app)
    security.install(app, settings)
    return app


# participant API and pages, the admin API and pages, quality (issue 12), study operations
ROUTERS = (
    api.router,
    admin_api.router,
    pages.router,
    admin_pages.router,
    quality_router,
    admin_study_ops.router,
    media.router,  # imported databases' media files (app.web.media)
)


def learning_runtime(settings: Settings, sessions: sessionmaker[Session]) -> LearningRuntime:
    """The process's learning runtime for ``settings``, planning ahead if configured."""
    resources = LearningRuntime(
        selection_workers=settings.selection_workers,
        planner_workers=settings.planner_workers,
        learning_workers=settings.learning_workers,
        query_db_policy=security.query_db_policy(settings),
        job_timeout=settings.job_timeout or None,
        step_deadline=settings.step_deadline,
    )
    if settings.background_planning:
        background.start(resources, sessions, threads=max(1, settings.planner_workers))
    return resources


def templates(settings: Settings) -> Jinja2Templates:
    """The pages' templates (autoescaped), with the dry-run form's bounds."""
    loader = jinja2.FileSystemLoader(settings.templates_dir)
    out = Jinja2Templates(env=jinja2.Environment(loader=loader, autoescape=True))
    out.env.globals["dry_run_size"] = dryrun.DRY_RUN_SIZE  # the form's bounds
    return out


def warm_up(app: FastAPI) -> None:
    """Load the query databases and start the selectors of every open study (best effort)."""
    try:
        with app.state.sessions() as session:
            configs = [config_of(s) for s in studies.list_open(session=session)]
    except Exception:  # noqa: BLE001 - e.g. a database not migrated yet; requests will say so
        return
    for config in configs:
        try:
            app.state.resources.warm_up(config)
        except Exception:  # noqa: BLE001 - a missing query database is reported per request
            continue
