"""Alembic environment: the URL comes from the app's settings unless the caller set one."""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine, pool

from app.study.models import Base
from app.web.settings import Settings

config = context.config
target_metadata = Base.metadata


def database_url() -> str:
    """The URL given by the caller (``rdyn db``, tests) or the settings' DATABASE_URL."""
    return config.attributes.get("url") or Settings.from_env().database_url


def run_migrations_offline() -> None:
    """Emit SQL without a database connection."""
    context.configure(url=database_url(), target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Run the migrations against the database."""
    url = database_url()
    if url.startswith("sqlite"):
        from app.study.db import make_engine

        engine = make_engine(url)
    else:
        engine = create_engine(url, poolclass=pool.NullPool)
    with engine.connect() as connection:
        context.configure(
            connection=connection,
            target_metadata=target_metadata,
            render_as_batch=url.startswith("sqlite"),
        )
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
