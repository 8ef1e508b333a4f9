"""The study server's `rdyn` commands (``app.web.cli``), run through the CLI's ``main`` and,
once, as the real command.

``rdyn db upgrade|downgrade`` migrates the ``DATABASE_URL`` database; ``rdyn demo`` creates an
open study through the API's checks, idempotently, and refuses a bad configuration with a
message and exit code 2, creating nothing; the admin token comes from the environment or a
generated private file.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from sqlalchemy import select

from app.cli import build_parser, main
from app.driving.querydb import QueryDatabase, build_query_database
from app.study.db import make_engine, make_sessionmaker
from app.study.models import Base, Study
from app.web import cli as web_cli
from app.web.settings import Settings
from tests.browser.harness import ROOT, rdyn
from tests.sqlite_files import alembic_version as version
from tests.sqlite_files import tables

TOKEN = "cli-test-admin-token"


@pytest.fixture
def database(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A SQLite file named by ``DATABASE_URL`` (not created yet) and a test environment."""
    path = tmp_path / "cli.sqlite3"
    for key in list(os.environ):
        if key.startswith("RDYN_"):
            monkeypatch.delenv(key)
    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{path}")
    monkeypatch.setenv("RDYN_ENVIRONMENT", "test")
    monkeypatch.setenv("RDYN_SECRET_KEY", "a-cli-test-secret")
    monkeypatch.setenv("RDYN_ADMIN_TOKEN", TOKEN)
    monkeypatch.setenv("RDYN_SELECTION_WORKERS", "1")
    monkeypatch.setenv("RDYN_PLANNER_WORKERS", "0")
    monkeypatch.setenv("RDYN_LEARNING_WORKERS", "0")
    return path


@pytest.fixture(scope="module")
def small_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small query database (n = 100) for the demo studies."""
    path = tmp_path_factory.mktemp("cli-querydb") / "q100.npz"
    build_query_database(100, 2, 0).save(path)
    return path


def studies_in(path: Path) -> dict[str, Study]:
    engine = make_engine(f"sqlite:///{path}")
    try:
        with make_sessionmaker(engine)() as session:
            return {s.slug: s for s in session.scalars(select(Study))}
    finally:
        engine.dispose()


def demo(query_db: Path, *extra: str) -> int:
    """``rdyn demo`` on a small study over ``query_db``."""
    args = ["demo", "--query-db", str(query_db), "--queries", "2", "--ratings", "1"]
    return main([*args, "--samples", "40", *extra])


# --- the parser ------------------------------------------------------------------------------


def test_every_server_command_is_registered() -> None:
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    assert {"db", "demo", "dry-run", "serve"} <= set(commands)
    args = parser.parse_args(["demo"])
    assert (args.slug, args.queries, args.ratings, args.samples) == ("demo", 10, 3, 2000)
    assert args.func is web_cli.run_demo
    up, down = parser.parse_args(["db", "upgrade"]), parser.parse_args(["db", "downgrade"])
    assert (up.direction, up.revision) == ("upgrade", "head")
    assert (down.direction, down.revision) == ("downgrade", "base")


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["db"],
        ["nonsense"],
        ["demo", "--queries", "ten"],
        ["dry-run"],
        ["dry-run", "--study", "s", "--user", "robot"],
    ],
)
def test_bad_command_lines_exit_2_with_usage(
    argv: list[str], capsys: pytest.CaptureFixture
) -> None:
    with pytest.raises(SystemExit) as caught:
        main(argv)
    assert caught.value.code == 2
    assert "usage: rdyn" in capsys.readouterr().err


# --- rdyn db ---------------------------------------------------------------------------------


def test_db_upgrade_and_downgrade_migrate_the_configured_database(
    database: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["db", "upgrade"]) == 0
    assert tables(database) == set(Base.metadata.tables)
    assert "upgrade to head done" in capsys.readouterr().out
    assert main(["db", "downgrade", "0005"]) == 0
    assert version(database) == "0005" and "downgrade to 0005 done" in capsys.readouterr().out
    assert main(["db", "upgrade", "head"]) == 0 and version(database) == "0009"
    assert main(["db", "downgrade"]) == 0
    assert tables(database) == set()


def test_db_upgrade_runs_as_the_real_command(tmp_path: Path) -> None:
    path = tmp_path / "real.sqlite3"
    env = {
        "PATH": "/usr/bin:/bin",
        "DATABASE_URL": f"sqlite:///{path}",
        "RDYN_ENVIRONMENT": "test",
        "RDYN_SECRET_KEY": "a-cli-test-secret",
    }
    done = subprocess.run(
        rdyn("db", "upgrade"), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert f"database sqlite:///{path}: upgrade to head done" in done.stdout
    assert tables(path) == set(Base.metadata.tables)


# --- rdyn demo -------------------------------------------------------------------------------


def test_demo_creates_an_open_study_once(
    database: Path, small_db: Path, capsys: pytest.CaptureFixture
) -> None:
    main(["db", "upgrade"])
    capsys.readouterr()
    extra = ["--slug", "pilot-run", "--redirect-url", "https://example.org/done?c={code}"]
    assert demo(small_db, *extra, "--completion-code", "DEMO-1") == 0
    out = capsys.readouterr().out
    assert "created study 'pilot-run'" in out
    assert "participant link: http://127.0.0.1:8000/s/pilot-run" in out
    assert f"admin token: {TOKEN}" in out
    study = studies_in(database)["pilot-run"]
    assert study.status == "open" and study.name == "Driving preferences (demo)"
    config = study.config
    assert (config["n_queries"], config["n_ratings"], config["samples"]) == (2, 1, 40)
    assert config["completion_code"] == "DEMO-1"
    assert config["redirect_url"] == "https://example.org/done?c={code}"
    assert config["query_db"] == str(small_db.resolve())
    assert config["query_db_checksum"] == QueryDatabase.load(small_db).checksum
    # a second run leaves it as it is, whatever it is asked
    assert demo(small_db, "--slug", "pilot-run", "--queries", "9") == 0
    assert "study 'pilot-run' exists (unchanged)" in capsys.readouterr().out
    assert studies_in(database)["pilot-run"].config == config


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--samples", "3"], "samples"),
        (["--acquisition", "best-guess"], "acquisition"),
        (["--ratings", "-1"], "n_ratings"),
        (["--redirect-url", "javascript:alert(1)"], "redirect_url"),
        (["--slug", "Not A Slug!"], "slug"),
    ],
)
def test_demo_refuses_a_bad_configuration_and_creates_nothing(
    database: Path,
    small_db: Path,
    capsys: pytest.CaptureFixture,
    extra: list[str],
    field: str,
) -> None:
    main(["db", "upgrade"])
    capsys.readouterr()
    assert demo(small_db, *extra) == 2
    out = capsys.readouterr().out
    assert "cannot create study" in out and field in out, out
    assert "participant link" not in out
    assert studies_in(database) == {}


def test_demo_on_a_database_not_migrated_fails_without_creating_it(
    database: Path, small_db: Path
) -> None:
    with pytest.raises(Exception, match="no such table"):
        demo(small_db)
    assert tables(database) == set()


def test_an_existing_query_database_is_used_as_it_is(small_db: Path, capsys) -> None:  # noqa: ANN001
    before = small_db.stat().st_mtime_ns
    checksum = web_cli.ensure_query_db(small_db)
    assert checksum == QueryDatabase.load(small_db).checksum
    assert small_db.stat().st_mtime_ns == before
    assert "building" not in capsys.readouterr().out


# --- the admin token and the app factory -----------------------------------------------------


def test_the_admin_token_is_the_configured_one_else_a_generated_file(
    database: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert web_cli.admin_token() == TOKEN
    monkeypatch.delenv("RDYN_ADMIN_TOKEN")
    token_file = tmp_path / "tokens" / "admin_token"
    monkeypatch.setenv("RDYN_ADMIN_TOKEN_FILE", str(token_file))
    generated = web_cli.admin_token()
    assert token_file.read_text().strip() == generated and len(generated) >= 40
    assert web_cli.admin_token() == generated  # read back, not drawn again
    assert web_cli.admin_token(Settings(admin_token="given")) == "given"


def test_the_uvicorn_factory_builds_the_app_of_the_environment(database: Path) -> None:
    main(["db", "upgrade"])
    app = web_cli.app_from_env()
    settings = app.state.settings
    assert settings.database_url == f"sqlite:///{database}"
    assert (settings.environment, settings.admin_token) == ("test", TOKEN)
    assert settings.selection_workers == 1 and settings.planner_workers == 0


def test_a_bad_setting_in_the_environment_stops_the_commands_early(
    database: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RDYN_ENVIRONMENT", "staging")
    with pytest.raises(ValueError, match="environment must be"):
        main(["db", "upgrade"])
    assert not database.exists()


# --- rdyn dry-run: bad input -----------------------------------------------------------------


def test_a_dry_run_of_an_unknown_study_is_a_clear_error(database: Path, capsys) -> None:  # noqa: ANN001
    main(["db", "upgrade"])
    capsys.readouterr()
    assert main(["dry-run", "--study", "no-such-study", "--n", "1"]) == 2
    out = capsys.readouterr().out
    assert "no study 'no-such-study'" in out and "Traceback" not in out
