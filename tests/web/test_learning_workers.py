"""Learning processes (``RDYN_LEARNING_WORKERS``): an answer's posterior update and query
selection run in a worker process, off the server's GIL. Served that way, a participant's
session (sub-queries, sides, selections, posteriors bit for bit, rating items, ratings) equals
a twin's with the same seed and choices served by a server that computes in the request's
thread, both on one SQLite file."""

from __future__ import annotations

from pathlib import Path

from tests.web.conftest import server_env
from tests.web.test_faults import make_study_db
from tests.web.test_scale_out import RoundRobin, copy_seed, session_of

N_RATINGS = 1


def _env(db_path: Path, learning_workers: int) -> dict[str, str]:
    env = server_env(f"sqlite:///{db_path}", learning_workers=learning_workers)
    env.pop("RDYN_BACKGROUND_PLANNING", None)
    return env


def spawned_children(pid: int) -> list[int]:
    """The multiprocessing-spawned child processes of ``pid`` (from /proc)."""
    children = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
        if ppid == pid and b"spawn_main" in cmdline:
            children.append(int(stat.parent.name))
    return children


def test_a_session_served_by_learning_processes_equals_one_computed_in_the_request_thread(
    tmp_path: Path, migrated_template: Path, query_db_path: Path, servers
) -> None:  # noqa: ANN001
    db_path = tmp_path / "study.sqlite3"
    make_study_db(db_path, migrated_template, query_db_path, N_RATINGS)
    running = [
        servers(_env(db_path, 2), grace=60),  # its output in server0.log
        servers(_env(db_path, 0), grace=60),
    ]
    # the learning processes and the planner process started with the server (warmed up for
    # the open study, issue 27); the other server computes updates in its request threads
    # and has only its planner process
    assert len(spawned_children(running[0].process.pid)) == 2 + 1
    assert len(spawned_children(running[1].process.pid)) == 1
    p, twin = RoundRobin(running[:1]), RoundRobin(running[1:])
    try:
        url = f"sqlite:///{db_path}"
        copy_seed(url, p.id, twin.id)  # the twin: the same seed, before its first draw
        p.drive()
        twin.drive()
        mine, theirs = session_of(url, p.id), session_of(url, twin.id)
        assert len(mine["snapshots"]) >= 3 and len(mine["selections"]) >= 3
        assert len(mine["rating_items"]) == N_RATINGS
        assert mine == theirs
        log = (tmp_path / "server0.log").read_text()
        assert all(s.process.poll() is None for s in running), log
    finally:
        p.close()
        twin.close()
