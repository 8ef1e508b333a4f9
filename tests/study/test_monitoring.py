"""The monitoring services (``app.study.research.monitoring``) called directly: the funnel's
levels per phase and progress, time in step and the stuck rule, worker health by heartbeat age, the
heartbeat writer on a real database with real ``LearningRuntime`` and ``BackgroundPlanner``, the
activity counters, best-effort error records, the cohort query of the export links and the
dry run's per-condition results."""

from __future__ import annotations

import logging
import threading
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import create_engine, func, select

from app.study.cohort import Cohort
from app.study.config import StudyConfig
from app.study.db import make_engine, make_sessionmaker
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant, RatingItem, Study, WorkerHeartbeat
from app.study.research import dashboard, monitoring
from app.study.session import background
from app.web.dryrun.report import DryRunReport
from app.web.settings import PAGE_HEARTBEAT_MAX_SECONDS

NOW = datetime(2026, 12, 17, 12, 0, tzinfo=UTC)
N = 3  # queries in these examples


def person(phase: str, **values: object) -> Participant:
    base = dict(created_at=NOW - timedelta(minutes=30), last_seen_at=NOW, consented_at=None)
    return Participant(phase=phase, **{**base, **values})


def progress(**values: object) -> monitoring.Progress:
    out = monitoring.Progress()
    for key, value in values.items():
        setattr(out, key, value)
    return out


def test_funnel_steps_name_every_query_and_rating() -> None:
    steps = monitoring.funnel_steps(2, 1)
    assert steps == [
        "joined", "consented", "instructions", "practice", "query 1", "query 2", "rating 1", "done",
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("phase", "consented", "made", "level"),
    [
        ("consent", False, {}, 1),
        ("declined", False, {}, 1),
        ("instructions", True, {}, 3),
        ("practice", True, {}, 4),
        ("learning", True, {"practice": True, "queries_shown": 1}, 5),
        ("learning", True, {"practice": True, "queries_shown": 3}, 7),
        ("rating", True, {"queries_shown": 3}, 8),
        ("rating", True, {"queries_shown": 3, "items_answered": 1, "items_stored": 2}, 9),
        ("timed_out", True, {"practice": True, "queries_shown": 2}, 6),
        ("screened_out", True, {}, 3),
        ("done", True, {}, 10**6),
    ],
)
def test_how_far_a_participant_reached(phase, consented, made, level) -> None:  # noqa: ANN001
    p = person(phase, consented_at=NOW if consented else None)
    assert monitoring.reached(p, progress(**made), N) == level


def test_current_step_in_words() -> None:
    assert monitoring.current_step(person("learning"), progress(current_query=(1, 2))) == (
        "query 2.2"
    )
    assert monitoring.current_step(person("learning"), progress(queries_shown=2)) == "query 3"
    assert monitoring.current_step(person("rating"), progress(items_answered=1)) == "rating 2"
    assert monitoring.current_step(person("timed_out"), progress()) == "timed out"


def row_of(p: Participant, made: monitoring.Progress, minutes: float = 10) -> dict:
    return monitoring.participant_monitoring(
        p, made, now=NOW, stuck_after=timedelta(minutes=minutes)
    )


def test_a_page_that_made_no_request_for_the_idle_window_is_idle() -> None:
    # watching a clip: the last request was the one that showed it, 80 s ago (no polling)
    watching = person("learning", last_seen_at=NOW - timedelta(seconds=80))
    row = row_of(watching, progress(last_progress=NOW - timedelta(seconds=80)))
    assert row["alive"] and not row["idle"] and not row["stuck"]
    gone = person("learning", last_seen_at=NOW - timedelta(seconds=91))
    row = row_of(gone, progress(last_progress=NOW - timedelta(seconds=91)))
    assert row["idle"] and not row["alive"] and not row["stuck"]
    assert monitoring.IDLE_AFTER_S >= 3 * PAGE_HEARTBEAT_MAX_SECONDS  # 3 beats of the slowest


@pytest.mark.parametrize(
    ("phase", "made", "step"),
    [
        ("consent", {}, "consent"),
        ("instructions", {}, "instructions"),
        ("practice", {}, "practice"),
        ("learning", {"queries_shown": 1, "current_query": (0, 1)}, "query 1.1"),
        ("learning", {"queries_shown": 2, "queries_answered": 1, "pending_check": 0},
         "attention check 1"),
        ("rating", {"queries_shown": 2, "queries_answered": 2, "items_stored": 1}, "rating 1"),
    ],
)  # fmt: skip
def test_stuck_is_an_open_page_without_progress_in_any_step(phase, made, step) -> None:  # noqa: ANN001
    stalled = progress(last_progress=NOW - timedelta(minutes=11), **made)
    beating = person(phase, last_seen_at=NOW - timedelta(seconds=20))  # its heartbeat
    row = row_of(beating, stalled)
    assert row["step"] == step
    assert row["stuck"] and row["alive"] and row["seconds_in_step"] == 660
    # the same stall with the page gone for 5 minutes (within stuck_minutes): idle, not stuck
    gone = person(phase, last_seen_at=NOW - timedelta(minutes=5))
    row = row_of(gone, stalled)
    assert row["idle"] and not row["stuck"]
    # progress 9 minutes ago: alive, not stuck yet
    row = row_of(beating, progress(last_progress=NOW - timedelta(minutes=9), **made))
    assert row["alive"] and not row["stuck"]


def test_time_in_step_without_progress_rows_counts_from_joining() -> None:
    fresh = person("consent", created_at=NOW - timedelta(seconds=30))
    row = row_of(fresh, progress())
    assert row["seconds_in_step"] == 30 and row["step"] == "consent" and row["alive"]


def test_a_screened_out_participant_never_reached_the_query_after_the_check() -> None:
    # the check after query 2 was failed; query 3 had been stored (selected) before the check
    made = {"practice": True, "queries_shown": 3, "queries_answered": 2, "current_query": (2, 1)}
    out = person("screened_out", consented_at=NOW)
    assert monitoring.reached(out, progress(**made), N) == 4 + 2  # query 2, not query 3
    # on the check now: the same
    on_check = person("learning", consented_at=NOW)
    assert monitoring.reached(on_check, progress(pending_check=0, **made), N) == 4 + 2
    # the check passed: query 3 is on screen
    assert monitoring.reached(on_check, progress(**made), N) == 4 + 3
    # screened out by the comprehension check before any query (the first one stored)
    early = person("screened_out", consented_at=NOW)
    assert monitoring.reached(early, progress(queries_shown=1), N) == 3


@pytest.fixture
def sessions(env):  # noqa: ANN001, ANN201
    return make_sessionmaker(env.engine)


def test_a_server_unseen_for_more_than_three_beats_is_not_alive(sessions) -> None:  # noqa: ANN001
    now = datetime.now(UTC)
    interval = monitoring.HEARTBEAT_SECONDS
    with sessions() as session:
        for name, age in (
            ("fresh:1", 1.0),
            ("edge:2", 3 * interval - 1),
            ("gone:3", 3 * interval + 1),
        ):
            session.add(
                WorkerHeartbeat(
                    server=name, role="selection", alive_at=now - timedelta(seconds=age)
                )
            )
        session.commit()
        health = {w["server"]: w for w in monitoring.worker_health(session, now=now)}
    assert health["fresh:1"]["alive"] and health["edge:2"]["alive"]
    assert not health["gone:3"]["alive"]
    assert health["gone:3"]["alive_at"].endswith("+00:00")


def test_rating_items_planned_in_more_than_two_seconds_are_listed_as_slow(sessions) -> None:  # noqa: ANN001
    with sessions() as session:
        study = session.scalars(select(Study)).one()
        rows = {}
        for name, phase in (("P-slow", "rating"), ("P-fast", "rating"), ("P-done", "done")):
            rows[name] = Participant(study_id=study.id, seed=1, phase=phase, external_id=name)
            session.add(rows[name])
        session.flush()
        for name, index, seconds in (
            ("P-slow", 0, 34.3),
            ("P-slow", 1, 2.5),
            ("P-fast", 0, 0.73),
            ("P-fast", 1, 2.0),  # at the limit: not slow
            ("P-done", 0, 4.9),
        ):
            session.add(
                RatingItem(
                    participant_id=rows[name].id,
                    item_index=index,
                    db_query=0,
                    demo_clip={},
                    clips=[],
                    variants={},
                    seconds=seconds,
                )
            )
        session.commit()
        data = monitoring.study_monitoring(session=session, study=study)
    assert data["slow_item_seconds"] == 2.0 and data["n_slow_items"] == 3
    assert [(r["external_id"], r["item_index"], r["seconds"]) for r in data["slow_items"]] == [
        ("P-slow", 0, 34.3),
        ("P-done", 0, 4.9),
        ("P-slow", 1, 2.5),
    ]
    active = {row["external_id"]: row for row in data["active"]}
    assert active["P-slow"]["slow_items"] == 2 and active["P-fast"]["slow_items"] == 0


def test_the_heartbeat_writer_upserts_one_row_per_role(sessions) -> None:  # noqa: ANN001
    resources = LearningRuntime(planner_workers=0)
    background.start(resources, sessions, threads=1)
    try:
        writer = monitoring.HeartbeatWriter(
            sessions, lambda: monitoring.process_report(resources), server="test:1"
        )
        writer.beat()
        writer.beat()
        with sessions() as session:
            rows = session.scalars(select(WorkerHeartbeat)).all()
            assert sorted(r.role for r in rows) == ["planner", "selection", "server"]
            planner_row = next(r for r in rows if r.role == "planner")
            assert planner_row.detail["background"] is True
            assert planner_row.detail["prepared"] == {"urgent": 0, "ahead": 0}
            assert planner_row.queue_length == 0 and planner_row.last_item_at is None
        writer.start()  # the thread beats at once, then every interval; close stops it
        writer.close()
        assert writer.beats >= 3
    finally:
        resources.close()  # its background planner too


def test_a_heartbeat_on_an_unreachable_database_logs_one_line(tmp_path, caplog) -> None:  # noqa: ANN001
    """A beat missed because the database is down is one warning line, not a traceback per
    beat (a PostgreSQL restart filled the servers' logs with them: scripts/chaos.py)."""
    down = create_engine(f"sqlite:///{tmp_path / 'no-such-folder' / 'db.sqlite3'}")
    writer = monitoring.HeartbeatWriter(
        make_sessionmaker(down), lambda: {"server": {}}, server="test:1", interval=60
    )
    try:
        with caplog.at_level(logging.WARNING, logger=monitoring.log.name):
            writer.start()  # the first beat runs in the caller
    finally:
        writer.close()
        down.dispose()
    (record,) = [r for r in caplog.records if r.name == monitoring.log.name]
    assert record.exc_info is None
    assert "heartbeat failed" in record.message and "unable to open" in record.message
    assert writer.beats == 0


def _inside(work: tuple, resources: LearningRuntime) -> dict:
    """Planned "work": what the counters say while it runs (module level: picklable)."""
    if work == "fail":
        raise RuntimeError("planning failed")
    return resources.activity()


def test_the_activity_counters_count_work_in_flight() -> None:
    resources = LearningRuntime(planner_workers=0)
    try:
        before = resources.activity()
        assert before["plans_in_flight"] == 0 and before["last_plan_at"] is None
        during = resources.plan(_inside, "ok")
        assert during["plans_in_flight"] == 1
        after = resources.activity()
        assert after["plans_in_flight"] == 0 and after["last_plan_at"] is not None
        stamp = after["last_plan_at"]
        with pytest.raises(RuntimeError):
            resources.plan(_inside, "fail")
        failed = resources.activity()
        assert failed["plans_in_flight"] == 0 and failed["last_plan_at"] == stamp
    finally:
        resources.close()


def test_recording_an_error_is_best_effort(sessions, tmp_path) -> None:  # noqa: ANN001
    assert monitoring.record_error(sessions, path="/x", status=500, detail="boom", slug="test")
    with sessions() as session:
        counts = monitoring.error_counts(session, slug="test", now=datetime.now(UTC))
    assert counts["study_total"] == 1 and counts["latest"][0]["detail"] == "boom"
    empty = make_engine(f"sqlite:///{tmp_path / 'empty.sqlite3'}")  # no tables: it fails
    try:
        failing = make_sessionmaker(empty)
        assert (
            monitoring.record_error(failing, path="/x", status=500, detail="", slug=None) is False
        )
    finally:
        empty.dispose()


def test_the_export_links_carry_the_cohort() -> None:
    assert dashboard.cohort_query(None) == ""
    assert dashboard.cohort_query(Cohort()) == ""
    assert dashboard.cohort_query(Cohort(kinds=("pilot",))) == "?pilot=true"
    assert dashboard.cohort_query(Cohort(kinds=("real", "simulated"), include_excluded=True)) == (
        "?simulated=all&excluded=true"
    )
    for query in ("?simulated=true&pilot=true", "?simulated=all&pilot=all"):
        params = dict(part.split("=") for part in query[1:].split("&"))
        assert dashboard.cohort_query(Cohort.parse(**params)) == query
    links = dashboard.more_export_links("s1", Cohort(kinds=("pilot",)))
    assert links[-1] == {
        "name": "psychds.zip",
        "url": "/api/v1/admin/studies/s1/export/psychds.zip?pilot=true",
    }


def test_the_dry_run_splits_r_and_time_by_condition() -> None:
    report = DryRunReport("s", "oracle", ["w1"])
    for i, r in enumerate((0.2, 0.4, 0.9)):
        report.rows.append({"participant": i, "iteration": 1, "r_w1": r})
    report.answer_seconds = [0.1, 0.3, 0.5]
    report.answer_participants = [0, 1, 2]
    report.conditions = ["a", "a", "b"]
    groups = {g["condition"]: g for g in report.as_dict()["by_condition"]}
    assert groups["a"]["participants"] == 2 and groups["b"]["participants"] == 1
    assert groups["a"]["mean_r"][0]["r_w1"] == pytest.approx(0.3)
    assert groups["b"]["mean_r"][0]["r_w1"] == pytest.approx(0.9)
    assert groups["a"]["timing"]["median"] == pytest.approx(0.2)
    assert groups["b"]["timing"]["n"] == 1
    assert "condition a: 2 participants" in report.table()
    report.conditions = [None, None, None]
    assert [g["condition"] for g in report.by_condition()] == ["(none)"]


def test_threads_never_duplicate_a_heartbeat_row(sessions) -> None:  # noqa: ANN001
    writers = [
        monitoring.HeartbeatWriter(sessions, lambda: {"server": {}}, server="same:1")
        for _ in range(4)
    ]
    threads = [threading.Thread(target=w.beat) for w in writers]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    with sessions() as session:
        n = session.scalar(select(func.count()).select_from(WorkerHeartbeat))
    assert n == 1


def test_the_funnel_runs_to_the_longest_condition_and_counts_outcomes() -> None:
    config = StudyConfig(n_queries=2, n_ratings=1, conditions=[{"name": "a", "n_queries": 4}])
    people = [
        person("done", id="d", consented_at=NOW),
        person("learning", id="l", consented_at=NOW),
        person("screened_out", id="s", consented_at=NOW),
        person("timed_out", id="t", consented_at=NOW),
        person("declined", id="x"),
    ]
    made = {
        "d": progress(),
        "l": progress(practice=True, queries_shown=3),
        "s": progress(),
        "t": progress(practice=True, queries_shown=1),
        "x": progress(),
    }
    result = monitoring.funnel(people, made, config)
    reached = {s["step"]: s["reached"] for s in result["steps"]}
    assert list(reached)[4:] == ["query 1", "query 2", "query 3", "query 4", "rating 1", "done"]
    assert reached["joined"] == 5 and reached["consented"] == 4
    assert reached["practice"] == 3 and reached["query 1"] == 3 and reached["query 3"] == 2
    assert reached["query 4"] == 1 and reached["done"] == 1
    assert result["outcomes"] == {"declined": 1, "screened_out": 1, "timed_out": 1}
    assert result["steps"][0]["fraction"] == 1.0 and result["total"] == 5
    empty = monitoring.funnel([], {}, config)
    assert all(s["reached"] == 0 and s["fraction"] == 0.0 for s in empty["steps"])
