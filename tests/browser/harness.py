"""Start the real study server and Chromium for the browser tests and the screenshot script.

The server runs as a subprocess (`rdyn serve`) on a temporary SQLite file with a small query
database and a ready study "test" (2 hierarchical queries, 1 rating item), and any further open
studies asked for (``studies``: slug → configuration, e.g. k = 3 modes). Chromium is Debian's
(`/usr/bin/chromium`), driven by Playwright with `executable_path`.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"
SCREENSHOTS = ROOT / "docs" / "screenshots"
CHROMIUM = Path(os.environ.get("RDYN_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
STUDY = "test"
LAPTOP = {"width": 1280, "height": 800}
PHONE = {"width": 390, "height": 844}
# The wait ends as soon as the server answers or exits; the limit only catches a hung start
# (a busy machine can take a minute or more to import, migrate and start the workers).
SERVER_START_TIMEOUT_S = float(os.environ.get("RDYN_SERVER_START_TIMEOUT_S", "300"))
# Create an open study through the API's checks (as `rdyn demo` does) with any configuration:
# argv = slug, the configuration as JSON (its query_db filled in by study_server).
CREATE_STUDY = """
import json, sys
from app.study.research import admin
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.learning.runtime import LearningRuntime
from app.web.security import query_db_policy
from app.web.settings import Settings

settings = Settings.from_env()
engine = make_engine(settings.database_url)
resources = LearningRuntime(query_db_policy=query_db_policy(settings))
with transaction(make_sessionmaker(engine)) as session:
    admin.create_study(session=session, slug=sys.argv[1], name=sys.argv[1],
                       config=json.loads(sys.argv[2]), resources=resources, open_now=True)
resources.close()
engine.dispose()
"""


def rdyn(*args: str) -> list[str]:
    """The command line of `rdyn ARGS` with this interpreter (no reliance on PATH)."""
    return [sys.executable, "-m", "app.cli", *args]


def free_port() -> int:
    """A loopback TCP port that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _run(command: list[str], env: dict[str, str], log: Path) -> None:
    """Run a setup command; on failure raise with its output."""
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    with log.open("a") as out:
        out.write(f"$ {' '.join(command)}\n{done.stdout}{done.stderr}\n")
    if done.returncode != 0:
        raise RuntimeError(
            f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-3000:]}"
        )


def _wait_until_up(url: str, process: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(
                f"rdyn serve exited ({process.returncode}):\n{log.read_text()[-3000:]}"
            )
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.2)
    raise RuntimeError(f"rdyn serve did not answer {url} in {SERVER_START_TIMEOUT_S:.0f} s")


@contextlib.contextmanager
def study_server(
    tmp: Path, clip_speed: float = 20, studies: dict[str, dict] | None = None
) -> Iterator[str]:
    """Build a query database, migrate a temp SQLite file, create the study "test" (and
    ``studies``: slug → configuration overrides), serve; yield the URL."""
    tmp.mkdir(parents=True, exist_ok=True)
    log = tmp / "server.log"
    query_db = tmp / "q.npz"
    env = dict(os.environ, DATABASE_URL=f"sqlite:///{tmp / 't.sqlite3'}")
    template = _template()
    shutil.copyfile(template / "q.npz", query_db)
    with (
        contextlib.closing(sqlite3.connect(template / "t.sqlite3")) as source,
        contextlib.closing(sqlite3.connect(tmp / "t.sqlite3")) as target,
    ):
        source.backup(target)
    for slug, config in (studies or {}).items():
        config = {"query_db": str(query_db.resolve()), **config}
        _run([sys.executable, "-c", CREATE_STUDY, slug, json.dumps(config)], env, log)
    # in the request's thread: the learning processes are tested by the fault, twin and
    # scale-out tests; here they would only add a process start per server to CI's time
    serve_env = dict(
        env, RDYN_CLIP_SPEED=str(clip_speed), RDYN_SELECTION_WORKERS="1", RDYN_LEARNING_WORKERS="0"
    )
    process, base_url = launch(serve_env, log, f"/s/{STUDY}")
    try:
        yield base_url
    finally:
        stop(process, grace=10)


_TEMPLATE: list[Path] = []


def _template() -> Path:
    """A folder with the small query database ``q.npz`` and a migrated SQLite file
    ``t.sqlite3`` holding the study "test", built once per test process (three CLI runs of
    about 13 s on a quiet machine, which every browser server used to repeat) and removed at
    exit. Each server gets its own copies; the study's configuration names this folder's
    ``q.npz``, a byte-equal copy of the server's."""
    if not _TEMPLATE:
        folder = Path(tempfile.mkdtemp(prefix="rdyn-browser-template-"))
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
        log, query_db = folder / "setup.log", folder / "q.npz"
        env = dict(os.environ, DATABASE_URL=f"sqlite:///{folder / 't.sqlite3'}")
        _run(rdyn("build-queries", "--n", "300", "--out", str(query_db)), env, log)
        _run(rdyn("db", "upgrade"), env, log)
        demo = ["demo", "--slug", STUDY, "--queries", "2", "--ratings", "1", "--samples", "200"]
        _run(rdyn(*demo, "--query-db", str(query_db)), env, log)
        _TEMPLATE.append(folder)
    return _TEMPLATE[0]


def launch(env: dict[str, str], log: Path, ready: str) -> tuple[subprocess.Popen, str]:
    """Start ``rdyn serve`` with ``env`` on a free loopback port (its output appended to
    ``log``) and wait until ``GET ready`` answers 200; (the process, its URL). The one server
    launcher of the browser and the API tests."""
    port = free_port()
    with log.open("a") as out:
        process = subprocess.Popen(
            rdyn("serve", "--host", "127.0.0.1", "--port", str(port)),
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_until_up(f"{url}{ready}", process, log)
    except BaseException:
        stop(process)
        raise
    return process, url


def stop(process: subprocess.Popen, grace: float = 0.0) -> None:
    """Stop a server: SIGTERM and ``grace`` seconds to exit, then SIGKILL (at once when 0)."""
    if process.poll() is None and grace > 0:
        process.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=grace)
    if process.poll() is None:
        process.kill()
    process.wait(timeout=30)


@contextlib.contextmanager
def admin_study_server(tmp: Path, admin_token: str) -> Iterator[tuple[str, Path]]:
    """``study_server`` with RDYN_ADMIN_TOKEN set to ``admin_token`` (restored afterwards);
    yields (url, query db path)."""
    previous = os.environ.get("RDYN_ADMIN_TOKEN")
    os.environ["RDYN_ADMIN_TOKEN"] = admin_token
    try:
        with study_server(tmp) as url:
            yield url, tmp / "q.npz"
    finally:
        if previous is None:
            os.environ.pop("RDYN_ADMIN_TOKEN", None)
        else:
            os.environ["RDYN_ADMIN_TOKEN"] = previous


def launch_chromium(playwright):
    """Headless Debian Chromium through Playwright."""
    return playwright.chromium.launch(
        executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
    )
