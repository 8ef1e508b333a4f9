"""Dry runs: simulated participants through the real HTTP flow, r per query count, marked
simulated and left out of the default exports; the API job; the CLI."""

from __future__ import annotations

import csv
import io
import time

import numpy as np
import pytest

from app.core.metrics import alignment
from app.core.model import ModelSpec, transition_prior
from app.core.naming import reported_naming
from app.core.users import SimulatedUser
from app.study.config import StudyConfig
from app.study.models import Participant as ParticipantRow
from app.web.dryrun.client import ApiError, in_process_client
from app.web.dryrun.jobs import SERVER_RESTARTED, STALE_AFTER_S, jobs_of
from app.web.dryrun.simulate import StepUser, run_dry_run
from tests.web.helpers import ADMIN, ADMIN_TOKEN, SLUG, Participant, dry_run


def test_step_user_answers_as_the_tree_user() -> None:
    spec = ModelSpec.create(2, 5, 2, transition_prior("uniform", 2))
    rng = np.random.default_rng(3)
    theta = rng.standard_normal(spec.n_params)
    for _ in range(20):
        tree = rng.standard_normal((7, 5))
        whole = SimulatedUser(theta, spec, "oracle", np.random.default_rng(1)).answer(tree)
        step = StepUser(theta, spec, "oracle", np.random.default_rng(1))
        step.start_query()
        node, answers = 0, []
        for _ in range(2):
            choice = step.choose(tree[node], tree[2 * node + 1], tree[2 * node + 2])
            answers.append("AB".index(choice))
            node = 2 * node + 1 + answers[-1]
        assert answers == whole.tolist()


def test_dry_run_reports_r_and_marks_data_simulated(make_env) -> None:  # noqa: ANN001
    env = make_env(n_queries=3, n_ratings=1)
    report = dry_run(env, n=2)
    assert sorted({(r["participant"], r["iteration"]) for r in report.rows}) == [
        (p, i) for p in range(2) for i in range(4)
    ]
    assert all(-1 <= r["r_w1"] <= 1 for r in report.rows)
    assert [row["iteration"] for row in report.mean_r()] == [0, 1, 2, 3]
    assert len(report.answer_seconds) == 2 * 3 * 2
    assert "| 3 | 2 |" in report.table() and "time per answer" in report.table()
    assert env.count(ParticipantRow) == 2
    client = env.client()
    people = client.get(f"/api/v1/admin/studies/{SLUG}/export/participants.csv", headers=ADMIN).text
    assert list(csv.DictReader(io.StringIO(people))) == []
    sims = client.get(
        f"/api/v1/admin/studies/{SLUG}/export/participants.json?simulated=true", headers=ADMIN
    )
    states = [(p["simulated"], p["phase"]) for p in sims.json()]
    assert states == [(True, "done"), (True, "done")]


def test_given_truths_and_early_stop(env) -> None:  # noqa: ANN001
    truth = [0.5] * 15
    report = dry_run(env, queries=1, truths=[truth])
    assert [r["iteration"] for r in report.rows] == [0, 1]
    with pytest.raises(ValueError, match="ground truths"):
        dry_run(env, n=2, truths=[truth])
    with pytest.raises(ApiError, match="403"):
        run_dry_run(env.client(), slug=SLUG, admin_token="wrong", n=1, rng=np.random.default_rng(0))


def test_dry_run_r_is_of_the_modes_in_the_reported_naming(env) -> None:  # noqa: ANN001
    """r of every row is eq. 12 of the server's posterior with its modes in the one naming the
    study reports, and the row's naming certainty the server's own (the posterior API's)."""
    truth = np.random.default_rng(3).uniform(-0.5, 0.5, 15)
    truth[10] = 0.3  # α1[0] > 0: the truth in the label order the names follow
    report = dry_run(env, queries=2, truths=[truth], user="noisy")
    spec = StudyConfig.from_json(
        env.client().get(f"/api/v1/admin/studies/{SLUG}", headers=ADMIN).json()["config"]
    ).model_spec()
    pid = report.participant_ids[0]
    for row in report.rows:
        url = f"/api/v1/admin/participants/{pid}/posterior"
        data = env.client().get(url, params={"iteration": row["iteration"]}, headers=ADMIN).json()
        named = reported_naming(np.asarray(data["samples"]), np.asarray(data["weights"]), spec)
        r = alignment(named.samples, truth, spec, named.weights)
        assert {k: row[f"r_{k}"] for k in r} == pytest.approx(r)
        assert row["naming_certainty"] == pytest.approx(data["naming_certainty"], abs=1e-12)
    last = report.mean_r()[-1]
    assert last["naming_certainty"] == report.rows[-1]["naming_certainty"]
    assert "naming certainty" in report.table().splitlines()[0]


def test_dry_run_job_through_the_api(env) -> None:  # noqa: ANN001
    client = env.client()
    bad = client.post(f"/api/v1/admin/studies/{SLUG}/dry-run", json={"n": 0}, headers=ADMIN)
    assert bad.status_code == 422
    missing = client.post("/api/v1/admin/studies/nope/dry-run", json={"n": 1}, headers=ADMIN)
    assert missing.status_code == 404
    job = client.post(
        f"/api/v1/admin/studies/{SLUG}/dry-run", json={"n": 1, "queries": 1}, headers=ADMIN
    )
    assert job.status_code == 202, job.text
    job_id = job.json()["id"]
    for _ in range(600):  # wait for the background thread (bounded; no timing assert)
        status = client.get(f"/api/v1/admin/dry-runs/{job_id}", headers=ADMIN).json()
        if status["status"] != "running":
            break
        time.sleep(0.1)
    assert status["status"] == "done", status
    assert [row["iteration"] for row in status["result"]["mean_r"]] == [0, 1]
    assert client.get("/api/v1/admin/dry-runs/nope", headers=ADMIN).status_code == 404


def test_cli_dry_run_in_process(env, monkeypatch, capsys, tmp_path) -> None:  # noqa: ANN001
    from app.cli import main

    monkeypatch.setenv("DATABASE_URL", env.url)
    monkeypatch.setenv("RDYN_ADMIN_TOKEN", ADMIN_TOKEN)
    monkeypatch.setenv("RDYN_SELECTION_WORKERS", "1")
    plot = tmp_path / "r.png"
    code = main(["dry-run", "--study", SLUG, "--n", "1", "--queries", "1", "--plot", str(plot)])
    assert code == 0
    out = capsys.readouterr().out
    assert "| queries | n | r w1 | r w2 | r alpha1 |" in out and "| 1 | 1 |" in out
    assert plot.stat().st_size > 1000


def _wait_for_job(client, job_id: str) -> dict:  # noqa: ANN001
    for _ in range(1200):  # bounded only against a hang; the job itself decides when it ends
        status = client.get(f"/api/v1/admin/dry-runs/{job_id}", headers=ADMIN).json()
        if status["status"] != "running":
            return status
        time.sleep(0.1)
    raise AssertionError(f"dry run {job_id} still running: {status}")


def test_dry_runs_leave_the_serving_app_running(make_env) -> None:  # noqa: ANN001
    """Issue 11 item 1: a dry run (done or failed) must not run the app's lifespan shutdown,
    which closed the background planner: a participant then waited for a rating item forever."""
    env = make_env(n_queries=1, n_ratings=1)
    client = env.client()  # enters the app's lifespan once, as `rdyn serve` does
    job = client.post(
        f"/api/v1/admin/studies/{SLUG}/dry-run", json={"n": 1, "queries": 1}, headers=ADMIN
    )
    assert job.status_code == 202, job.text
    assert _wait_for_job(client, job.json()["id"])["status"] == "done"
    with env.app.state.sessions() as session:
        jobs = jobs_of(env.app)
        failing = jobs.start(
            session=session, app=env.app, slug="nope", n=1, user="oracle", queries=1
        )
        session.commit()
    assert _wait_for_job(client, failing.id)["status"] == "failed"
    participant = Participant(client)
    participant.to_learning()
    participant.answer_current()
    participant.answer_current()
    assert participant.state(timeout=300)["step"]["kind"] == "rating"


def test_dry_run_on_a_study_that_is_not_open_is_refused_at_once(env) -> None:  # noqa: ANN001
    client = env.client()
    assert client.post(f"/api/v1/admin/studies/{SLUG}/close", headers=ADMIN).status_code == 200
    refused = client.post(f"/api/v1/admin/studies/{SLUG}/dry-run", json={"n": 1}, headers=ADMIN)
    assert refused.status_code == 409, refused.text
    assert "closed" in refused.json()["detail"]
    assert env.count(ParticipantRow) == 0


def test_a_real_server_still_plans_rating_items_after_dry_runs(serve, study_db) -> None:  # noqa: ANN001
    """Issue 11 item 1 against `rdyn serve` (its planner thread and planner process)."""
    import httpx

    from tests.web.test_faults import Client

    server = serve(study_db("dry.sqlite3", n_ratings=1))
    with httpx.Client(base_url=server.url, timeout=120) as http:
        job = http.post(
            f"/api/v1/admin/studies/{SLUG}/dry-run", json={"n": 1, "queries": 1}, headers=ADMIN
        )
        assert job.status_code == 202, job.text
        assert _wait_for_job(http, job.json()["id"])["status"] == "done"
        # the same client code over HTTP (rdyn dry-run --base-url)
        report = run_dry_run(
            http, slug=SLUG, admin_token=ADMIN_TOKEN, n=1, queries=1, rng=np.random.default_rng(0)
        )
        assert [row["iteration"] for row in report.rows] == [0, 1]
    person = Client(server)
    try:
        assert person.drive() is None  # consent to done, through the rating item
        assert person.state()["phase"] == "done"
    finally:
        person.close()


def test_dry_run_jobs_are_stored_and_a_dead_servers_job_reads_as_failed(make_env) -> None:  # noqa: ANN001
    """Jobs live in the database: another app on the same database (another server process)
    reports a finished job, and a running job whose heartbeat stopped (its server died or
    restarted) reads as ``failed: the server restarted``."""
    from datetime import timedelta

    from app.study.db import make_sessionmaker
    from app.study.models import DryRunJob, utcnow
    from app.web.app import create_app

    env = make_env()
    client = env.client()
    job = client.post(
        f"/api/v1/admin/studies/{SLUG}/dry-run", json={"n": 1, "queries": 1}, headers=ADMIN
    )
    job_id = job.json()["id"]
    for _ in range(600):
        if (
            client.get(f"/api/v1/admin/dry-runs/{job_id}", headers=ADMIN).json()["status"]
            != "running"
        ):
            break
        time.sleep(0.1)
    other = create_app(env.app.state.settings)  # a second process on the same database
    with in_process_client(other) as second:
        status = second.get(f"/api/v1/admin/dry-runs/{job_id}", headers=ADMIN).json()
        assert status["status"] == "done" and status["result"]["mean_r"], status
        with make_sessionmaker(env.engine)() as session:
            stale = utcnow() - timedelta(seconds=STALE_AFTER_S + 1)
            session.add(
                DryRunJob(
                    id="deadbeef",
                    slug=SLUG,
                    n=3,
                    user="oracle",
                    queries=None,
                    status="running",
                    done=1,
                    server="gone:1",
                    started_at=stale,
                    heartbeat_at=stale,
                )  # fmt: skip
            )
            session.commit()
        dead = second.get("/api/v1/admin/dry-runs/deadbeef", headers=ADMIN).json()
        assert dead["status"] == "failed" and dead["error"] == SERVER_RESTARTED, dead
        assert dead["done"] == 1 and dead["finished"] is not None
        again = client.get("/api/v1/admin/dry-runs/deadbeef", headers=ADMIN).json()
        assert again["status"] == "failed"  # stored, not just shown
