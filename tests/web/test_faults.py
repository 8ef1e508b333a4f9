"""SIGKILL at each point of an answer's handling, then restart: nothing lost, nothing doubled.

Each test serves a real ``rdyn serve`` (uvicorn, loopback, a SQLite file) with
``RDYN_FAULT_POINT`` set (``app/study/faults.py``), drives a participant with httpx until the
process kills itself, restarts the server on the same file without the fault and checks the
database (read with ``sqlite3``), the resumed state, resends, the posterior (bit for bit against
a recomputation from the stored answers) and the rest of the session (equal to that of an
uncrashed participant with the same seed and the same choices).
"""

from __future__ import annotations

import json
import shutil
import signal
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from app.study.config import StudyConfig
from app.study.learning import posterior as post
from app.study.learning import snapshots
from app.study.learning.runtime import LearningRuntime
from app.web.dryrun.client import ParticipantApi
from tests.web.conftest import Server, add_open_study
from tests.web.helpers import SLUG

N_QUERIES, SUBQUERIES, SAMPLES = 3, 2, 200
CHOICES = "ABBABA"  # the participant's choice at sub-query (q, s): CHOICES[q * 2 + s - 1]
MAX_STEPS = 40
SUBQUERY_TABLE_COLUMNS = "query_index, subquery, db_query, context_node, left, choice"


def make_config(query_db: Path, n_ratings: int) -> StudyConfig:
    """The fault study's configuration (N = 3, s = 2, M = 200, one planner restart)."""
    return StudyConfig(
        query_db=str(query_db),
        n_queries=N_QUERIES,
        subqueries=SUBQUERIES,
        n_ratings=n_ratings,
        samples=SAMPLES,
        planner_restarts=1,
    )


def make_study_db(path: Path, template: Path, query_db: Path, n_ratings: int) -> StudyConfig:
    """A migrated SQLite file with the study ``test`` (N = 3, s = 2, M = 200); its config."""
    shutil.copy(template, path)
    config = make_config(query_db, n_ratings)
    add_open_study(f"sqlite:///{path}", name="Fault study", config=config)
    return config


class Client(ParticipantApi):
    """A participant of one study, talking to whichever server is up (its token survives)."""

    def __init__(self, server: Server) -> None:
        super().__init__(httpx.Client(base_url=server.url, timeout=120), SLUG)

    def connect(self, server: Server) -> None:
        self.client.close()
        self.client = httpx.Client(base_url=server.url, timeout=120)

    def close(self) -> None:
        self.client.close()

    def state(self) -> dict:
        """The state, read again (as the page does) while a rating item is being prepared."""
        return super().state(timeout=120)

    def do(self, action: tuple[str, dict]) -> dict:
        """Send ``action`` (path, body); the new state."""
        return self.act(*action)

    def drive(self) -> tuple[str, dict] | None:
        """Take the next step until the study is done; on a dropped connection return the
        action whose request failed (None if the study finished without one)."""
        state = self.state()
        for _ in range(MAX_STEPS):
            if state["phase"] == "done":
                return None
            action = next_action(state)
            try:
                state = self.do(action)
            except httpx.TransportError:
                return action
            if state["step"]["kind"] == "preparing":
                state = self.state()
        raise AssertionError(f"the participant did not finish in {MAX_STEPS} steps: {state}")


def next_action(state: dict) -> tuple[str, dict]:
    """The request that answers the pending step (fixed choices)."""
    step = state["step"]
    kind = step["kind"]
    if kind == "consent":
        return "consent", {"agree": True}
    if kind == "instructions":
        return "advance", {}
    if kind == "practice":
        return "advance", {"choice": "A", "rt_ms": 900}
    if kind == "subquery":
        q, s = step["query_index"], step["subquery"]
        body = {"query_index": q, "subquery": s, "choice": CHOICES[q * SUBQUERIES + s - 1]}
        return "answers", {**body, "rt_ms": 1500, "replays": 1, "events": []}
    if kind == "rating":
        ratings = {clip["id"]: 4 for clip in step["clips"]}
        return "ratings", {"item_index": step["item_index"], "ratings": ratings, "rt_ms": 8000}
    raise AssertionError(f"no action for step {step}")


# --- the database, read with sqlite3 (the server is dead or running; WAL readers never block)


def query(db_path: Path, sql: str, *args: object) -> list[tuple]:
    conn = sqlite3.connect(db_path, timeout=30)
    try:
        return conn.execute(sql, args).fetchall()
    finally:
        conn.close()


def subquery_rows(db_path: Path, pid: str) -> list[tuple]:
    return query(
        db_path,
        f"SELECT {SUBQUERY_TABLE_COLUMNS}, answered_at FROM shown_subqueries"
        " WHERE participant_id = ? ORDER BY query_index, subquery",
        pid,
    )


def iterations(db_path: Path, pid: str) -> list[int]:
    sql = "SELECT iteration FROM posterior_snapshots WHERE participant_id = ? ORDER BY 1"
    return [r[0] for r in query(db_path, sql, pid)]


def selection_indexes(db_path: Path, pid: str) -> list[int]:
    sql = "SELECT query_index FROM query_selections WHERE participant_id = ? ORDER BY 1"
    return [r[0] for r in query(db_path, sql, pid)]


def check_consistent(db_path: Path, pid: str) -> None:
    """Nothing half-written: the invariants every committed transaction keeps."""
    assert query(db_path, "PRAGMA integrity_check") == [("ok",)]
    assert query(db_path, "PRAGMA foreign_key_check") == []
    rows = subquery_rows(db_path, pid)
    selections = dict(
        query(
            db_path,
            "SELECT query_index, db_query FROM query_selections WHERE participant_id = ?",
            pid,
        )
    )
    snaps = iterations(db_path, pid)
    answered = [r for r in rows if r[5] is not None]
    complete = sum(1 for r in answered if r[1] == SUBQUERIES)
    assert len(rows) - len(answered) <= 1  # at most one pending sub-query ...
    assert rows[: len(answered)] == answered  # ... and it is the last one shown
    assert all(r[6] is not None for r in answered)
    by_key = {(r[0], r[1]): r for r in rows}
    for q, s, db_query, context, *_ in rows:
        assert selections.get(q) == db_query  # a sub-query only of a stored selection
        if s == 1:
            assert context == 0
        else:  # sub-query s continues the node chosen at s - 1
            prev = by_key[(q, s - 1)]
            assert prev[5] is not None and context == 2 * prev[3] + (1 if prev[5] == "A" else 2)
    for q in selections:  # a selection always comes with its first sub-query and its posterior
        assert (q, 1) in by_key and q in snaps
    assert snaps == list(range(len(snaps))) and len(snaps) <= complete + 1


def check_posterior(db_path: Path, pid: str, config: StudyConfig) -> None:
    """Every stored snapshot equals the one rebuilt from the stored answers and seed, bit for
    bit (computed here, from the raw rows, in this process)."""
    (seed,) = query(db_path, "SELECT seed FROM participants WHERE id = ?", pid)[0]
    rows = subquery_rows(db_path, pid)
    answered = [
        post.AnsweredQuery(rows[i][2], [rows[i + k][5] for k in range(SUBQUERIES)])
        for i in range(0, len(rows) - SUBQUERIES + 1, SUBQUERIES)
        if all(rows[i + k][5] is not None for k in range(SUBQUERIES))
    ]
    stored = query(
        db_path,
        "SELECT iteration, samples, weights, state_arrays, state FROM posterior_snapshots"
        " WHERE participant_id = ? ORDER BY iteration",
        pid,
    )
    assert stored, "no posterior stored"
    db, spec = LearningRuntime().query_db(config), config.model_spec()
    prior = post.study_prior(spec, config.prior, config.prior_bound)
    for n, samples, weights, state_arrays, state in stored:
        jumps = config.mode_jumps == "yes"
        rebuilt = post.recompute(spec, db, seed, SAMPLES, answered[:n], prior, mode_jumps=jumps)
        again = snapshots.encode(*rebuilt, n)
        assert samples == again.samples and weights == again.weights, n
        assert state_arrays == again.state_arrays and json.loads(state) == again.state, n


def session_of(db_path: Path, pid: str) -> dict:
    """What a participant saw and stored, minus times: comparable across participants."""

    def rows(sql: str) -> list[tuple]:
        return query(db_path, sql, pid)

    return {
        "subqueries": rows(
            f"SELECT {SUBQUERY_TABLE_COLUMNS} FROM shown_subqueries WHERE participant_id = ?"
            " ORDER BY query_index, subquery"
        ),
        "selections": rows(
            "SELECT query_index, db_query FROM query_selections WHERE participant_id = ?"
            " ORDER BY query_index"
        ),
        "snapshots": rows(
            "SELECT iteration, samples, weights, state_arrays FROM posterior_snapshots"
            " WHERE participant_id = ? ORDER BY iteration"
        ),
        "rating_items": rows(
            "SELECT item_index, db_query, clips, variants, answered_at IS NOT NULL"
            " FROM rating_items WHERE participant_id = ? ORDER BY item_index"
        ),
        "ratings": rows(
            "SELECT i.item_index, r.clip_id, r.variant, r.value FROM ratings r"
            " JOIN rating_items i ON i.id = r.item_id WHERE i.participant_id = ?"
            " ORDER BY i.item_index, r.clip_id"
        ),
        "phase": rows("SELECT phase, completion_code IS NOT NULL FROM participants WHERE id = ?"),
    }


@dataclass(frozen=True)
class Case:
    point: str
    after: int  # RDYN_FAULT_AFTER
    killed: tuple  # the request that dies: ("answers", q, s) or ("ratings", item)
    committed: bool  # whether that request's own transaction was committed before the kill
    snapshots: list[int]  # posterior iterations stored when the process died
    resume: tuple  # the step after the restart: ("subquery", q, s), ("rating", i), ("done",)
    n_ratings: int = 0


CASES = [
    # the answer to 1/1 is flushed (and 1/2 shown), then the kill: both vanish
    Case("answer:before_commit", 3, ("answers", 1, 1), False, [0, 1], ("subquery", 1, 1)),
    # the answer completing query 0 is committed; no posterior 1, no selection 1 yet
    Case("answer:after_commit", 2, ("answers", 0, 2), True, [0], ("subquery", 1, 1)),
    # the last answer is committed; the final posterior and the rating item are not
    Case("answer:after_commit", 4, ("answers", 2, 2), True, [0, 1, 2], ("rating", 0), 1),
    # posterior 1 is flushed, the kill comes before selection 1: the transaction is lost
    Case("posterior:after_store", 2, ("answers", 0, 2), True, [0], ("subquery", 1, 1)),
    # selection 2 is being computed (no transaction open)
    Case("select:during", 3, ("answers", 1, 2), True, [0, 1], ("subquery", 2, 1)),
    # the ratings of the only item are flushed, then the kill: none is kept
    Case("rating:before_commit", 1, ("ratings", 0), False, [0, 1, 2, 3], ("rating", 0), 1),
]


def killed_request(action: tuple[str, dict]) -> tuple:
    path, body = action
    if path == "answers":
        return path, body["query_index"], body["subquery"]
    if path == "ratings":
        return path, body["item_index"]
    return (path,)


def resumed_step(state: dict) -> tuple:
    step = state["step"]
    if step["kind"] == "subquery":
        return "subquery", step["query_index"], step["subquery"]
    if step["kind"] == "rating":
        return "rating", step["item_index"]
    return (step["kind"],)


def answered_count(db_path: Path, pid: str) -> int:
    sql = "SELECT count(*) FROM shown_subqueries WHERE participant_id = ? AND choice IS NOT NULL"
    return query(db_path, sql, pid)[0][0]


def rating_count(db_path: Path, pid: str) -> int:
    sql = (
        "SELECT count(*) FROM ratings r JOIN rating_items i ON i.id = r.item_id"
        " WHERE i.participant_id = ?"
    )
    return query(db_path, sql, pid)[0][0]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c.point}-{c.after}")
def test_a_sigkill_loses_no_committed_answer_and_the_session_resumes(
    case: Case,
    serve: Callable[..., Server],
    tmp_path: Path,
    migrated_template: Path,
    query_db_path: Path,
) -> None:
    db_path = tmp_path / "faults.sqlite3"
    config = make_study_db(db_path, migrated_template, query_db_path, case.n_ratings)

    # 1. drive until the server kills itself at the fault point
    server = serve(db_path, fault=case.point, after=case.after)
    p = Client(server)
    try:
        action = p.drive()
        assert action is not None, "the fault point was never reached"
        assert server.process.wait(timeout=30) == -signal.SIGKILL
        assert killed_request(action) == case.killed

        # 2. the database after the crash: committed work kept, nothing half-written
        pid = p.id
        check_consistent(db_path, pid)
        if case.killed[0] == "answers":
            _, q, s = case.killed
            answers_before = q * SUBQUERIES + s - (0 if case.committed else 1)
        else:
            answers_before = N_QUERIES * SUBQUERIES
        assert answered_count(db_path, pid) == answers_before
        assert rating_count(db_path, pid) == 0
        assert iterations(db_path, pid) == case.snapshots
        killed_row = [r for r in subquery_rows(db_path, pid) if (r[0], r[1]) == case.killed[1:]]
        if case.killed[0] == "answers":  # the killed sub-query: answered iff committed
            assert len(killed_row) == 1 and (killed_row[0][5] is not None) == case.committed

        # 3. restart without the fault: the participant resumes at the right step
        server = serve(db_path)
        p.connect(server)
        state = p.state()
        assert resumed_step(state) == case.resume
        check_consistent(db_path, pid)
        assert answered_count(db_path, pid) == answers_before
        missing = [n for n in iterations(db_path, pid) if n not in case.snapshots]
        lost_posterior = case.committed and case.killed[0] == "answers"
        assert missing == ([case.snapshots[-1] + 1] if lost_posterior else [])  # recomputed
        check_posterior(db_path, pid, config)

        # 4. the browser retries the killed request, twice: applied once
        before = subquery_rows(db_path, pid)
        first = p.do(action)
        assert p.do(action) == first == p.state()
        after = subquery_rows(db_path, pid)
        if case.killed[0] == "answers":
            assert answered_count(db_path, pid) == q * SUBQUERIES + s
            if case.committed:
                assert after == before  # not even answered_at changed
        else:
            item_clips = query(
                db_path, "SELECT clips FROM rating_items WHERE participant_id = ?", pid
            )
            assert rating_count(db_path, pid) == len(json.loads(item_clips[0][0]))
        check_consistent(db_path, pid)

        # 5. the participant finishes; the session equals an uncrashed one with the same seed
        assert p.drive() is None
        assert p.state()["phase"] == "done"
        check_consistent(db_path, pid)
        check_posterior(db_path, pid, config)
        assert iterations(db_path, pid) == list(range(N_QUERIES + 1))
        assert answered_count(db_path, pid) == N_QUERIES * SUBQUERIES

        assert_same_as_an_uncrashed_twin(db_path, server, pid)
    finally:
        p.close()


def assert_same_as_an_uncrashed_twin(db_path: Path, server: Server, pid: str) -> None:
    """A new participant given ``pid``'s seed, driven to the end on ``server``, stores the same
    session as ``pid`` (sub-queries, selections, posteriors, rating items, ratings)."""
    ref = Client(server)
    try:
        (seed,) = query(db_path, "SELECT seed FROM participants WHERE id = ?", pid)[0]
        conn = sqlite3.connect(db_path, timeout=30)
        with conn:  # before the first draw of the seed (the practice side)
            conn.execute("UPDATE participants SET seed = ? WHERE id = ?", (seed, ref.id))
        conn.close()
        assert ref.drive() is None
        assert session_of(db_path, ref.id) == session_of(db_path, pid)
    finally:
        ref.close()


def test_a_sigkill_while_an_item_is_planned_ahead_loses_nothing(
    serve: Callable[..., Server],
    tmp_path: Path,
    migrated_template: Path,
    query_db_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The server dies in the background planning of rating item 1 (planned, not stored) while
    the participant looks at item 0: after a restart they rate both, and the session equals
    an uncrashed one. (Item 0 is planned in the request; planning ahead is opt-in.)"""
    monkeypatch.setenv("RDYN_BACKGROUND_PLANNING", "true")
    db_path = tmp_path / "planner.sqlite3"
    make_study_db(db_path, migrated_template, query_db_path, n_ratings=2)
    server = serve(db_path, fault="planner:before_store", after=2)  # item 0 is stored first
    p = Client(server)
    try:
        state = p.state()
        while state["step"]["kind"] != "rating":
            try:
                state = p.do(next_action(state))
                if state["step"]["kind"] == "preparing":
                    state = p.state()  # (only if planning item 0 in the request failed)
            except httpx.TransportError:  # the kill came first
                break
        assert server.process.wait(timeout=60) == -signal.SIGKILL
        pid = p.id
        check_consistent(db_path, pid)
        assert answered_count(db_path, pid) == N_QUERIES * SUBQUERIES
        items = query(db_path, "SELECT item_index FROM rating_items WHERE participant_id = ?", pid)
        assert items == [(0,)] and rating_count(db_path, pid) == 0

        server = serve(db_path)
        p.connect(server)
        assert resumed_step(p.state()) == ("rating", 0)
        assert p.drive() is None
        assert p.state()["phase"] == "done" and rating_count(db_path, pid) == 2 * 5
        check_posterior(db_path, pid, make_config(query_db_path, n_ratings=2))
        assert_same_as_an_uncrashed_twin(db_path, server, pid)
    finally:
        p.close()
