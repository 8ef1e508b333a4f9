"""The benchmarks' study: a migrated SQLite database with one open study (used by
``bench_server.py`` and ``bench_learning_job.py``)."""

from __future__ import annotations

from app.study import migrate
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.learning.runtime import LearningRuntime
from app.study.research import admin


def open_study(url: str, config: dict, slug: str = "bench") -> None:
    """Migrate the database at ``url`` and create the open study ``slug`` with ``config``,
    through the API's validated path (it reads the query database)."""
    migrate.upgrade(url)
    engine = make_engine(url)
    resources = LearningRuntime()
    try:
        with transaction(make_sessionmaker(engine)) as session:
            admin.create_study(
                session=session,
                slug=slug,
                name=slug.capitalize(),
                config=config,
                resources=resources,
                open_now=True,
            )
    finally:
        resources.close()
        engine.dispose()
