"""Typed settings of the study server, read from ``RDYN_*`` environment variables."""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PLACEHOLDER_SECRET = "dev-insecure-change-me"
# monitoring's idle window (app.study.research.monitoring.IDLE_AFTER_S, 90 s) is 3 beats of this
PAGE_HEARTBEAT_MAX_SECONDS = 30.0


def _setting(default: object, help: str, env: str | None = None) -> object:  # noqa: A002
    return field(default=default, metadata={"help": help, "env": env})


@dataclass(frozen=True)
class Settings:
    """Every knob of the server; each has a default and a line of help (``Settings.describe``)."""

    environment: str = _setting(
        "development",
        "development, test or production; only development accepts the placeholder secret",
    )
    database_url: str = _setting(
        "sqlite:///data/rdyn.sqlite3", "SQLAlchemy URL of the study database", env="DATABASE_URL"
    )
    query_db: str = _setting(
        "data/queries-s2-n10000-seed0.npz", "query database file used by `rdyn demo` by default"
    )
    learning_workers: int = _setting(
        2,
        "processes doing answers' posterior updates and query selections (each one whole, "
        "several participants' at once, off the server's GIL); 0 = in the request's thread",
    )
    selection_workers: int = _setting(
        2,
        "with learning_workers = 0 only: processes sharing one query selection's scoring "
        "per (query db, acquisition); 1 = in-process",
    )
    planner_workers: int = _setting(
        1, "processes planning rating items (off the server's GIL); 0 = in the planning thread"
    )
    job_timeout: float = _setting(
        300.0,
        "seconds one job (an update and selection, or a rating item) may run in a learning or "
        "planner process before that process is killed and replaced; an update's request "
        "gets 503 and is resent, a rating item shows 'preparing' and is planned again at the "
        "next poll; a job that timed out twice is not run again (500, logged); 0 = no limit",
    )
    step_deadline: float = _setting(
        2.0,
        "seconds a request waits for its numerical step (an answer's update and selection, a "
        "rating item) before it answers 'preparing' (the page says so and polls; the step goes "
        "on and the poll stores it); 0 = wait until the step is done",
    )
    background_planning: bool = _setting(
        False,
        "also plan the next rating item ahead, in a per-process background queue, while the "
        "participant rates (the item they need now is always planned in the request); "
        "false = stateless: nothing is planned outside a request",
    )
    clip_speed: float = _setting(
        1.0, "playback-speed factor rendered into the participant page (tests use e.g. 20)"
    )
    page_heartbeat_seconds: float = _setting(
        20.0,
        "seconds between the participant page's heartbeats while it is open and visible "
        "(0 < s <= 30); monitoring shows a participant without a request for 90 s as idle",
    )
    secret_key: str = _setting(
        PLACEHOLDER_SECRET, "secret for signed data; set outside development"
    )
    admin_token: str = _setting(
        "", "admin API token; when empty, read from (or generated into) admin_token_file"
    )
    admin_token_file: str = _setting(
        "data/admin_token", "file holding the generated admin token when RDYN_ADMIN_TOKEN is unset"
    )
    cookie_secure: bool = _setting(False, "mark the participant cookie Secure (serve over HTTPS)")
    templates_dir: str = _setting(str(ROOT / "templates"), "folder of the Jinja templates")
    static_dir: str = _setting(str(ROOT / "static"), "folder served at /static")
    threads: int = _setting(
        256,
        "threads running the (sync) routes; most wait on a participant's lock, the database or "
        "the selector, so allow about one per concurrent participant",
    )
    max_body_bytes: int = _setting(262_144, "largest request body (bytes) of the API; 413 above")
    max_admin_body_bytes: int = _setting(
        1_048_576, "largest request body (bytes) of the dashboard and study configurations"
    )
    max_query_db_bytes: int = _setting(
        268_435_456, "largest query database file (bytes) a study may use"
    )
    query_db_dirs: str = _setting(
        "",
        "folders (os.pathsep-separated) a study's query database must be in; "
        "empty: `data` in production, anywhere in development and test",
    )
    forwarded_allow_ips: str = _setting(
        "",
        "comma-separated proxy addresses whose X-Forwarded-Proto/-For are trusted; empty: none",
    )
    public_index: bool = _setting(
        False,
        "list the open studies (by public title) on / and GET /api/v1/studies; off: / is a "
        "neutral page and the API list is 404 (participants come by their study link)",
    )
    login_max_failures: int = _setting(5, "failed admin logins per client address per window")
    login_window_seconds: int = _setting(300, "window (s) of the admin login rate limit")

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None, **overrides: object) -> Settings:
        """Settings from ``RDYN_<NAME>`` (and ``DATABASE_URL``) variables, then ``overrides``."""
        environ = dict(os.environ if environ is None else environ)
        values: dict[str, object] = {}
        for f in fields(cls):
            key = f.metadata["env"] or f"RDYN_{f.name.upper()}"
            if key in environ:
                values[f.name] = _parse(f.type, environ[key], key)
        values.update(overrides)
        return cls(**values).validated()

    def validated(self) -> Settings:
        """Return self, or raise ValueError on an unusable or unsafe value."""
        if self.environment not in ("development", "test", "production"):
            raise ValueError("environment must be development, test or production")
        if self.environment != "development" and self.secret_key == PLACEHOLDER_SECRET:
            raise ValueError(
                "set RDYN_SECRET_KEY: the placeholder secret is refused outside development"
            )
        if self.threads < 1:
            raise ValueError("threads must be >= 1")
        if self.planner_workers < 0 or self.learning_workers < 0:
            raise ValueError("planner_workers and learning_workers must be >= 0")
        if not self.job_timeout >= 0:  # NaN too
            raise ValueError("job_timeout must be >= 0 (0: no limit)")
        if not 0 <= self.step_deadline < float("inf"):  # NaN too
            raise ValueError("step_deadline must be a number of seconds >= 0 (0: no deadline)")
        if self.selection_workers < 1 or self.clip_speed <= 0:
            raise ValueError("selection_workers must be >= 1 and clip_speed > 0")
        if not 0 < self.page_heartbeat_seconds <= PAGE_HEARTBEAT_MAX_SECONDS:  # NaN too
            raise ValueError(
                f"page_heartbeat_seconds must be > 0 and <= {PAGE_HEARTBEAT_MAX_SECONDS:g}"
            )
        limits = (self.max_body_bytes, self.max_admin_body_bytes, self.max_query_db_bytes)
        if min(limits) < 1 or self.login_max_failures < 1 or self.login_window_seconds < 1:
            raise ValueError("size limits and the login rate limit must be positive")
        return self

    @classmethod
    def describe(cls) -> list[tuple[str, str, object, str]]:
        """(name, environment variable, default, help) of every setting."""
        return [
            (f.name, f.metadata["env"] or f"RDYN_{f.name.upper()}", f.default, f.metadata["help"])
            for f in fields(cls)
        ]


def _parse(kind: object, raw: str, key: str) -> object:
    kind = str(kind)
    try:
        if kind == "bool":
            return raw.strip().lower() in ("1", "true", "yes", "on")
        if kind == "int":
            return int(raw)
        if kind == "float":
            return float(raw)
    except ValueError as exc:
        raise ValueError(f"{key}={raw!r} is not a valid {kind}") from exc
    return raw
