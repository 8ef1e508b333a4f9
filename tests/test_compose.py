"""docker-compose.yml and the Dockerfile: the structure is right and every command they run exists.

No Docker engine is needed: the compose file is parsed as YAML and the `rdyn` command lines are
parsed by the real `rdyn` argument parser.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import yaml

from app.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
SECRET_VARS = ("POSTGRES_PASSWORD", "RDYN_ADMIN_TOKEN", "RDYN_SECRET_KEY")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def rdyn_argv(shell: str) -> list[list[str]]:
    """The argument lists of every `rdyn …` in a shell command line (split on && ; |)."""
    commands = []
    for part in re.split(r"&&|;|\|\|?", shell):
        words = shlex.split(part)
        if words[:1] == ["exec"]:
            words = words[1:]
        if words[:1] == ["rdyn"]:
            commands.append(words[1:])
    return commands


def assert_rdyn_commands_parse(shell: str) -> list[str]:
    """Parse each `rdyn` command with the real parser (unknown subcommands/options exit 2)."""
    parser = build_parser()
    names = []
    for argv in rdyn_argv(shell):
        args = parser.parse_args(argv)
        names.append(" ".join(argv[:2]) if argv[0] == "db" else argv[0])
        assert callable(args.func)
    return names


def test_services_volume_and_start_order(compose: dict) -> None:
    services = compose["services"]
    assert set(services) == {"postgres", "app"}
    assert services["postgres"]["image"].startswith("postgres:")
    assert "pgdata" in compose["volumes"]
    mounts = [v.split(":") for v in services["postgres"]["volumes"]]
    assert ["pgdata", "/var/lib/postgresql/data"] in mounts
    assert services["app"]["build"]["dockerfile"] == "Dockerfile"
    assert (ROOT / services["app"]["build"]["dockerfile"]).is_file()
    assert services["app"]["depends_on"] == {"postgres": {"condition": "service_healthy"}}


def test_both_services_have_healthchecks(compose: dict) -> None:
    pg_check = compose["services"]["postgres"]["healthcheck"]
    assert "pg_isready" in " ".join(pg_check["test"])
    app_check = compose["services"]["app"]["healthcheck"]
    assert re.search(r"http://127\.0\.0\.1:8000/healthz", " ".join(app_check["test"]))
    for check in (pg_check, app_check):
        assert check["test"][0] in ("CMD", "CMD-SHELL")
        assert {"interval", "timeout", "retries"} <= set(check)


def test_the_app_reads_postgresql_and_secrets_from_the_environment(compose: dict) -> None:
    env = compose["services"]["app"]["environment"]
    assert env["DATABASE_URL"].startswith("postgresql+psycopg://")
    assert "@postgres:5432/" in env["DATABASE_URL"]
    assert env["RDYN_ENVIRONMENT"] == "production"  # refuses the placeholder secret
    for name in ("RDYN_ADMIN_TOKEN", "RDYN_SECRET_KEY"):
        assert env[name] == f"${{{name}:?set {name}}}"
    pg_env = compose["services"]["postgres"]["environment"]
    assert pg_env["POSTGRES_PASSWORD"] == "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}"
    assert "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@" in env["DATABASE_URL"]


def test_no_secret_is_hard_coded() -> None:
    text = (ROOT / "docker-compose.yml").read_text() + (ROOT / "Dockerfile").read_text()
    for name in SECRET_VARS:
        for value in re.findall(rf"(?<![{{\w]){name}\s*[:=]\s*(\S+)", text):
            assert value.startswith("${"), f"{name} is given a literal value: {value}"
    assert "dev-insecure-change-me" not in text


def test_the_compose_command_runs_registered_rdyn_subcommands(compose: dict) -> None:
    command = compose["services"]["app"]["command"]
    assert command[:2] == ["sh", "-c"]
    names = assert_rdyn_commands_parse(command[2])
    assert names == ["db upgrade", "demo", "serve"]
    assert "--host 0.0.0.0" in command[2] and "--workers 2" in command[2]


def test_the_dockerfile_installs_the_package_and_runs_registered_commands() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11", text, re.M)
    assert "pip install -e ." in text  # migrations and templates are read from the tree
    runs = " && ".join(re.findall(r"^\s*(?:RUN|&&) (rdyn [^\\\n]+?)\s*\\?$", text, re.M))
    assert assert_rdyn_commands_parse(runs) == ["build-queries"]
    cmd = re.search(r"^CMD (\[.*\])$", text, re.M)
    assert cmd is not None
    exec_form = yaml.safe_load(cmd.group(1))  # a JSON list is YAML too
    assert assert_rdyn_commands_parse(exec_form[2]) == ["db upgrade", "demo", "serve"]
    for folder in ("app", "migrations", "templates", "static"):
        assert re.search(rf"^COPY {folder} \./{folder}$", text, re.M), folder


def test_the_dockerignore_keeps_local_data_out() -> None:
    ignored = (ROOT / ".dockerignore").read_text().split()
    for entry in (".git", ".venv", "data", "*.sqlite3", ".env"):
        assert entry in ignored
