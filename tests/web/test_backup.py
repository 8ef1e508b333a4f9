"""Backups that restore: ``rdyn backup`` while participants answer, ``rdyn restore``, a new server.

A real ``rdyn serve`` on a SQLite file; three threads drive participants through the HTTP API
(a new one as soon as one finishes) while ``rdyn backup`` copies the database. The backup must
be a consistent prefix of the live history (every answer acknowledged before the backup began
is in it; nothing in it differs from the live rows; no half transaction), pass ``rdyn backup
--check`` (every latest posterior replayed bit for bit) and this file's own replay of every
snapshot. Restored into a fresh file and served by a fresh server, every participant of the
backup resumes at the step its stored rows imply and finishes with exactly the session it had
on the live server (same seed, same choices). Bad input: a clear error, nothing changed.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from app.study import migrate
from app.web.dryrun.client import ParticipantApi
from tests.browser.harness import ROOT, rdyn, stop
from tests.web.conftest import (
    PG_SERVER_ENV,
    PG_URL_ENV,
    PgDatabases,
    Server,
    add_open_study,
    launch_server,
    server_env,
    skip_without_postgresql,
)
from tests.web.helpers import SLUG
from tests.web.test_faults import (
    N_QUERIES,
    Client,
    check_consistent,
    check_posterior,
    make_config,
    make_study_db,
    next_action,
    query,
    session_of,
    subquery_rows,
)

DRIVERS = 3  # threads answering at once
CLI_TIMEOUT_S = 600  # a limit for a hung command only; each returns in seconds


def cli(*args: str, url: str) -> subprocess.CompletedProcess:
    """Run ``rdyn ARGS`` with DATABASE_URL ``url``; its exit code and output."""
    env = server_env(url, learning_workers=0)
    return subprocess.run(
        rdyn(*args), cwd=ROOT, env=env, capture_output=True, text=True, timeout=CLI_TIMEOUT_S
    )


@dataclass
class Done:
    """What a command printed and its exit code."""

    returncode: int
    stdout: str


@pytest.fixture
def run(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> Callable[..., Done]:
    """``run(*args, url=...)``: ``rdyn ARGS`` in this process (quicker than ``cli``) with
    DATABASE_URL ``url``."""
    from app.cli import main

    def call(*args: str, url: str) -> Done:
        monkeypatch.setenv("DATABASE_URL", url)
        capsys.readouterr()
        code = main(list(args))
        return Done(code, capsys.readouterr().out)

    return call


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@dataclass
class Joined:
    """A participant a driver joined: its token and the answers the server acknowledged."""

    id: str
    token: str
    at: float  # when the join was sent (its commit came later)
    acked: list[tuple[float, int, int]] = field(default_factory=list)  # (time, q, s)


class Load:
    """``DRIVERS`` threads driving participants on ``server`` until ``stop`` (each then
    finishes the participant it is driving)."""

    def __init__(self, server: Server) -> None:
        self.server, self.stop = server, threading.Event()
        self.joined: list[Joined] = []
        self.done = 0
        self.errors: list[BaseException] = []
        self.guard = threading.Lock()
        self.threads = [threading.Thread(target=self.drive, daemon=True) for _ in range(DRIVERS)]
        for thread in self.threads:
            thread.start()

    def answers(self) -> int:
        with self.guard:
            return sum(len(j.acked) for j in self.joined)

    def drive(self) -> None:
        try:
            while not self.stop.is_set():
                self.drive_one()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.errors.append(exc)

    def drive_one(self) -> None:
        sent = time.monotonic()
        p = Client(self.server)
        joined = Joined(p.id, p.token, sent)
        with self.guard:
            self.joined.append(joined)
        try:
            state = p.state()
            while state["phase"] != "done":
                path, body = next_action(state)
                state = p.do((path, body))
                if path == "answers":
                    with self.guard:
                        joined.acked.append(
                            (time.monotonic(), body["query_index"], body["subquery"])
                        )
                if state["step"]["kind"] == "preparing":
                    state = p.state()
            with self.guard:
                self.done += 1
        finally:
            p.close()

    def finish(self) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=600)
        assert not any(t.is_alive() for t in self.threads), "a driver did not finish"
        assert not self.errors, self.errors


def wait_for(condition: Callable[[], bool], what: str, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


class Resumed(ParticipantApi):
    """A participant of the backup, back on the restored server with its old token."""

    def __init__(self, server: Server, joined: Joined) -> None:
        self.client, self.slug = httpx.Client(base_url=server.url, timeout=120), SLUG
        self.id, self.token = joined.id, joined.token
        self.headers = {"Authorization": f"Bearer {joined.token}"}


def expected_step(db: Path, pid: str) -> tuple:
    """The step a participant resumes at, from their stored rows alone."""
    (phase,) = query(db, "SELECT phase FROM participants WHERE id = ?", pid)[0]
    if phase in ("consent", "instructions", "practice", "done"):
        return (phase,)
    if phase == "rating":
        sql = (
            "SELECT count(*) FROM rating_items WHERE participant_id = ? AND answered_at IS NOT NULL"
        )
        return ("rating", query(db, sql, pid)[0][0])
    rows = subquery_rows(db, pid)
    pending = [(r[0], r[1]) for r in rows if r[5] is None]
    if pending:
        return ("subquery", *pending[0])
    complete = len({r[0] for r in rows})  # every shown one is answered
    return ("subquery", complete, 1) if complete < N_QUERIES else ("rating", 0)


def step_of(state: dict) -> tuple:
    step = state["step"]
    if step["kind"] == "subquery":
        return "subquery", step["query_index"], step["subquery"]
    if step["kind"] == "rating":
        return "rating", step["item_index"]
    return (step["kind"],)


def in_backup(db: Path) -> set[str]:
    return {r[0] for r in query(db, "SELECT id FROM participants")}


def assert_prefix_of_live(backup: Path, live: Path, pid: str) -> None:
    """What the backup holds of ``pid`` is what the live database held at one moment."""
    ours, theirs = session_of(backup, pid), session_of(live, pid)
    for key in ("subqueries", "selections", "snapshots", "rating_items", "ratings"):
        n = len(ours[key])
        if key == "subqueries" and n and ours[key][-1][5] is None:  # shown, answered later
            assert (
                ours[key][:-1] == theirs[key][: n - 1]
                and ours[key][-1][:5] == theirs[key][n - 1][:5]
            )
        elif key == "rating_items" and n and not ours[key][-1][4]:
            assert (
                ours[key][:-1] == theirs[key][: n - 1]
                and ours[key][-1][:4] == theirs[key][n - 1][:4]
            )
        else:
            assert ours[key] == theirs[key][:n], key


def take_backup_under_load(
    load: Load, run: Callable[..., Done], live_url: str, dest: Path
) -> tuple[float, float]:
    """``rdyn backup`` (in this process, so that it starts copying at once) while the drivers
    answer, again (--force) until an answer was acknowledged while it ran; when it began and
    ended. Each try takes a fraction of a second; answers come several a second."""
    for attempt in range(200):
        began, before = time.monotonic(), load.answers()
        done = run("backup", str(dest), *(["--force"] if attempt else []), url=live_url)
        assert done.returncode == 0, done.stdout
        assert "integrity ok" in done.stdout
        if load.answers() > before:
            return began, time.monotonic()
    raise AssertionError("no answer was acknowledged during any of 200 backups")


# SQLite backups need no second run in the PostgreSQL pass of the suite (.ci/run)
sqlite_pass_only = pytest.mark.skipif(
    bool(os.environ.get(PG_URL_ENV)), reason="SQLite backups: run in the SQLite pass"
)


@sqlite_pass_only
def test_a_backup_taken_under_load_restores_and_every_participant_resumes(
    serve: Callable[..., Server],
    study_db: Callable[..., Path],
    tmp_path: Path,
    query_db_path: Path,
    run: Callable[..., Done],
) -> None:
    live = study_db("live.sqlite3", n_ratings=1)
    config = make_config(query_db_path, n_ratings=1)
    server = serve(live)
    load = Load(server)
    try:
        wait_for(lambda: load.done >= 1 and load.answers() >= 8, "the first finished participant")
        dest = tmp_path / "backup.sqlite3"
        began, ended = take_backup_under_load(load, run, f"sqlite:///{live}", dest)
        wait_for(lambda: load.joined[-1].at > ended, "a participant joined after the backup")
    finally:
        load.finish()
    stop(server.process)

    # the backup: consistent, a prefix of the live history, every posterior replayed
    pids = in_backup(dest)
    before = {j.id for j in load.joined if any(t < began for t, *_ in j.acked)}
    after = {j.id for j in load.joined if j.at > ended}
    assert before <= pids and after and not after & pids
    by_id = {j.id: j for j in load.joined}
    with_posterior = {r[0] for r in query(dest, "SELECT participant_id FROM posterior_snapshots")}
    mid_session = 0
    for pid in pids:
        check_consistent(dest, pid)
        if pid in with_posterior:
            check_posterior(dest, pid, config)
        assert_prefix_of_live(dest, live, pid)
        stored = {(r[0], r[1]) for r in subquery_rows(dest, pid) if r[5] is not None}
        assert {(q, s) for t, q, s in by_id[pid].acked if t < began} <= stored
        mid_session += expected_step(dest, pid) != ("done",)
    assert mid_session >= 1, "the backup caught nobody mid-session"
    checked = run("backup", "--check", str(dest), url="sqlite:///unused.sqlite3")
    assert checked.returncode == 0, checked.stdout
    n, none = len(pids), len(pids) - len(with_posterior)
    assert (
        f"backup good: {n - none} of {n} participants' latest posteriors replay" in checked.stdout
    )
    assert (f"{none} without one yet" in checked.stdout) == (none > 0)

    # restore into a fresh file; a fresh server; everyone resumes and finishes as on the live one
    restored = tmp_path / "restored.sqlite3"
    done = run("restore", str(dest), url=f"sqlite:///{restored}")
    assert done.returncode == 0, done.stdout
    assert "ready for `rdyn serve`" in done.stdout
    for pid in pids:
        assert session_of(restored, pid) == session_of(dest, pid)
    server = serve(restored)
    for pid in pids:
        p = Resumed(server, by_id[pid])
        try:
            assert step_of(p.state()) == expected_step(dest, pid), pid
            state = p.state()
            while state["phase"] != "done":
                state = p.act(*next_action(state))
                if state["step"]["kind"] == "preparing":
                    state = p.state()
        finally:
            p.client.close()
        assert session_of(restored, pid) == session_of(live, pid)
        check_posterior(restored, pid, config)
    later = next(j for j in load.joined if j.id in after)
    with httpx.Client(base_url=server.url, timeout=120) as client:
        response = client.get(
            "/api/v1/participant/state", headers={"Authorization": f"Bearer {later.token}"}
        )
    assert response.status_code == 401  # joined after the backup: not in it


@pytest.fixture(scope="module")
def source_and_backup(
    tmp_path_factory: pytest.TempPathFactory, migrated_template: Path, query_db_path: Path
) -> tuple[Path, Path]:
    """A study database with one participant mid-session (a query answered, posterior 1
    stored), served once, and its backup by ``rdyn backup``."""

    folder = tmp_path_factory.mktemp("backups")
    db, dest = folder / "source.sqlite3", folder / "backup.sqlite3"
    make_study_db(db, migrated_template, query_db_path, n_ratings=0)
    env = server_env(f"sqlite:///{db}", learning_workers=0)
    server = launch_server(env, folder / "server.log")
    try:
        p = Client(server)
        state = p.state()
        for _ in range(5):  # consent, instructions, practice, two answers
            state = p.do(next_action(state))
        p.close()
    finally:
        stop(server.process)
    done = cli("backup", str(dest), url=f"sqlite:///{db}")
    assert done.returncode == 0, done.stdout + done.stderr
    return db, dest


@pytest.fixture
def backups(source_and_backup: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    """This test's copy of ``source_and_backup`` (the database, the backup)."""
    copies = tmp_path / "source.sqlite3", tmp_path / "backup.sqlite3"
    for original, copy in zip(source_and_backup, copies, strict=True):
        shutil.copy(original, copy)
    return copies


@sqlite_pass_only
def test_bad_input_is_refused_with_a_clear_error_and_changes_nothing(
    backups: tuple[Path, Path], tmp_path: Path, run: Callable[..., Done]
) -> None:
    db, dest = backups
    url = f"sqlite:///{db}"
    kept = digest(dest)

    done = run("backup", str(dest), url=url)  # DEST exists
    assert done.returncode == 2 and "exists" in done.stdout and "--force" in done.stdout
    assert digest(dest) == kept
    done = run("backup", str(tmp_path / "no-such-folder" / "b.sqlite3"), url=url)
    assert done.returncode == 2 and "does not exist" in done.stdout
    done = run("backup", "--force", str(db), url=url)  # over the live database itself
    assert done.returncode == 2 and "the database itself" in done.stdout

    target = tmp_path / "target.sqlite3"
    done = run("restore", str(tmp_path / "missing.sqlite3"), url=f"sqlite:///{target}")
    assert done.returncode == 2 and "no backup file" in done.stdout and not target.exists()
    junk = tmp_path / "junk.sqlite3"
    junk.write_text("not a database\n" * 10)
    done = run("restore", str(junk), url=f"sqlite:///{target}")
    assert done.returncode == 2 and "neither a SQLite backup" in done.stdout
    assert not target.exists()
    done = run("backup", "--check", str(junk), url=url)
    assert done.returncode == 2 and "not a SQLite database" in done.stdout

    before = digest(db)  # restore over a database that holds a study
    done = run("restore", str(dest), url=url)
    assert done.returncode == 2 and "is not empty" in done.stdout and "--force" in done.stdout
    assert digest(db) == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # no leftovers


@sqlite_pass_only
def test_the_check_finds_a_backup_whose_answer_was_changed(
    backups: tuple[Path, Path], run: Callable[..., Done]
) -> None:
    """A backup's answer edited after the fact no longer replays: ``--check`` says so."""
    _, dest = backups
    done = run("backup", "--check", str(dest), url="sqlite:///unused.sqlite3")
    assert done.returncode == 0 and "backup good: 1 of 1" in done.stdout, done.stdout
    conn = sqlite3.connect(dest)
    with conn:
        conn.execute(
            "UPDATE shown_subqueries SET choice = CASE choice WHEN 'A' THEN 'B' ELSE 'A' END"
            " WHERE query_index = 0 AND subquery = 1"
        )
    conn.close()
    done = run("backup", "--check", str(dest), url="sqlite:///unused.sqlite3")
    assert done.returncode == 1, done.stdout
    assert "posterior 1 does not replay" in done.stdout and "NOT good" in done.stdout


@sqlite_pass_only
def test_restore_with_force_replaces_and_an_older_schema_is_pointed_at_db_upgrade(
    backups: tuple[Path, Path], tmp_path: Path, run: Callable[..., Done]
) -> None:
    db, dest = backups
    done = run("restore", "--force", str(dest), url=f"sqlite:///{db}")
    assert done.returncode == 0, done.stdout
    assert session_of(db, query(db, "SELECT id FROM participants")[0][0])["subqueries"]
    old = tmp_path / "old.sqlite3"
    migrate.upgrade(f"sqlite:///{old}", "0008")
    old_backup = tmp_path / "old-backup.sqlite3"
    assert run("backup", str(old_backup), url=f"sqlite:///{old}").returncode == 0
    done = run("restore", str(old_backup), url=f"sqlite:///{tmp_path / 'new.sqlite3'}")
    assert done.returncode == 0 and "run `rdyn db upgrade`" in done.stdout, done.stdout


# --- PostgreSQL: pg_dump / pg_restore -----------------------------------------------------


@pytest.fixture
def pg_source(query_db_path: Path) -> Iterator[tuple[PgDatabases, str]]:
    """A migrated PostgreSQL database with the study ``test``; skip without a server."""
    url = os.environ.get(PG_URL_ENV) or os.environ.get(PG_SERVER_ENV)
    if not url:
        skip_without_postgresql()
    databases = PgDatabases(url)
    source = databases.create(migrated=True)
    add_open_study(source, name="Backup study", config=make_config(query_db_path, n_ratings=0))
    try:
        yield databases, source
    finally:
        databases.drop(source)
        databases.close()


def test_a_postgresql_backup_restores_into_an_empty_database(
    pg_source: tuple[PgDatabases, str],
    servers: Callable[..., Server],
    tmp_path: Path,
    run: Callable[..., Done],
) -> None:
    databases, source = pg_source
    server = servers(server_env(source, learning_workers=0))
    p = Client(server)
    state = p.state()
    for _ in range(6):  # consent, instructions, practice, three answers
        state = p.do(next_action(state))
    p.close()
    dump = tmp_path / "backup.dump"
    done = run("backup", str(dump), url=source)
    assert done.returncode == 0, done.stdout
    assert "1 participants, 3 answers" in done.stdout
    target = databases.create(migrated=False)
    try:
        done = run("restore", str(dump), url=target)
        assert done.returncode == 0, done.stdout
        assert "1 participants, 3 answers" in done.stdout
        checked = run("backup", "--check", target, url=target)
        assert checked.returncode == 0 and "backup good: 1 of 1" in checked.stdout, checked.stdout
        again = run("restore", str(dump), url=target)  # now it is not empty
        assert again.returncode == 2 and "is not empty" in again.stdout
        checked = run("backup", "--check", str(dump), url=target)
        assert checked.returncode == 2 and "pg_dump archive" in checked.stdout
    finally:
        databases.drop(target)
