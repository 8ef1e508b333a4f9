"""The study-level tests reuse the API tests' databases and factories (``tests/web/conftest``):
a real database made by the migration, a study created through ``admin.create_study``."""

from tests.web.conftest import (  # noqa: F401 - fixtures
    env,
    fresh_database,
    make_env,
    migrated_template,
    pg_databases,
    query_db_path,
)
