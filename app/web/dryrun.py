"""Dry runs: simulated participants with known reward dynamics through a study's real HTTP flow.

Each simulated participant joins with the admin token (so it is marked ``simulated``), consents,
passes the instructions and practice, answers every sub-query as ``app.core.users``'s user
model would on the scaled features of the clips the API returns, and rates at random. After
each query its posterior is read back from the admin API and compared with the ground truth by
r (eq. 12). ``client`` is any httpx-style client: a real server or the app in-process.
"""

from __future__ import annotations

import itertools
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.core.metrics import alignment, parameter_labels
from app.core.model import ModelSpec, choice_probabilities, transition_matrices
from app.core.users import SimulatedUser, draw_ground_truth
from app.study import models
from app.study.config import StudyConfig
from app.study.errors import NotFoundError
from app.study.models import utcnow
from app.study.session import checks

API = "/api/v1"
# Simulated participants per dry run, in the API and the dashboard form alike (they used to
# drift: 1-50 in the form, 1-200 in the API). 50: a dry run runs in the serving process, on
# the cores real participants use, and 50 runs already show r per query with a usable spread.
DRY_RUN_SIZE = (1, 50)


CHECK_ACCURACY = 0.97  # the noisy user's chance of answering a check question right


class DryRunError(RuntimeError):
    """The server answered a dry-run request with an unexpected status."""


class StepUser(SimulatedUser):
    """A SimulatedUser answering one sub-query at a time from the clips' features.

    Equivalent to ``SimulatedUser.answer`` on the query's tree: at each sub-query the mode
    moves by eq. 3 given the context (parent) clip, then options A/B are compared by eq. 2.
    """

    def start_query(self) -> None:
        """Draw the initial mode of a new hierarchical query."""
        self.mode = self._pick(self.spec.initial)

    def choose(self, context: np.ndarray, a: np.ndarray, b: np.ndarray) -> str:
        """Answer one sub-query given the scaled features (d,) of its context and options."""
        T = transition_matrices(context, self.beta, self.spec.G)[0]
        self.mode = self._pick(T[self.mode])
        pA = choice_probabilities(a, b, self.w)[0, self.mode]
        return "A" if self._pick(np.array([pA, 1.0 - pA])) == 0 else "B"


@dataclass
class DryRunReport:
    """r per participant and query count, and response times of answers (seconds)."""

    slug: str
    user: str
    labels: list[str]
    rows: list[dict] = field(default_factory=list)  # participant, iteration, r_<label>...
    answer_seconds: list[float] = field(default_factory=list)
    participant_ids: list[str] = field(default_factory=list)
    answer_participants: list[int] = field(default_factory=list)  # whose answer each time is
    conditions: list[str | None] = field(default_factory=list)  # each participant's condition

    def mean_r(self, participants: set[int] | None = None) -> list[dict]:
        """Mean r across participants (all, or those in ``participants``) per query count."""
        rows = [r for r in self.rows if participants is None or r["participant"] in participants]
        out = []
        for it in sorted({row["iteration"] for row in rows}):
            group = [row for row in rows if row["iteration"] == it]
            means = {f"r_{v}": float(np.mean([g[f"r_{v}"] for g in group])) for v in self.labels}
            out.append({"iteration": it, "participants": len(group), **means})
        return out

    def timing(self, participants: set[int] | None = None) -> dict[str, float | None]:
        """Median and 90th percentile of the time per answer (s), of all participants or of
        those in ``participants``."""
        xs = np.asarray(
            [
                t
                for t, i in itertools.zip_longest(self.answer_seconds, self.answer_participants)
                if participants is None or i in participants
            ]
        )
        if not xs.size:
            return {"median": None, "p90": None, "n": 0}
        return {"median": float(np.median(xs)), "p90": float(np.quantile(xs, 0.9)), "n": xs.size}

    def by_condition(self) -> list[dict]:
        """Mean r per query count and the time per answer of each condition's participants
        (one group "(none)" when the study has no conditions)."""
        names = sorted({c or "" for c in self.conditions})
        out = []
        for name in names:
            mine = {i for i, c in enumerate(self.conditions) if (c or "") == name}
            out.append(
                {
                    "condition": name or "(none)",
                    "participants": len(mine),
                    "mean_r": self.mean_r(mine),
                    "timing": self.timing(mine),
                }
            )
        return out

    def table(self) -> str:
        """A Markdown table of mean r per query count, and the answer times."""
        head = "| queries | n | " + " | ".join(f"r {v}" for v in self.labels) + " |"
        lines = [head, "|" + "---|" * (len(self.labels) + 2)]
        for row in self.mean_r():
            cells = " | ".join(f"{row[f'r_{v}']:.3f}" for v in self.labels)
            lines.append(f"| {row['iteration']} | {row['participants']} | {cells} |")
        t = self.timing()
        if t["n"]:
            lines.append(
                f"\ntime per answer: median {t['median'] * 1000:.0f} ms, "
                f"p90 {t['p90'] * 1000:.0f} ms ({t['n']} answers)"
            )
        groups = self.by_condition()
        if len(groups) > 1:
            for group in groups:
                last = group["mean_r"][-1] if group["mean_r"] else None
                cells = (
                    ", ".join(f"r {v} {last[f'r_{v}']:.3f}" for v in self.labels) if last else ""
                )
                lines.append(
                    f"condition {group['condition']}: {group['participants']} participants"
                    + (f", after {last['iteration']} queries {cells}" if last else "")
                )
        return "\n".join(lines)

    def as_dict(self) -> dict:
        """JSON view: mean r table, per-participant rows, timing, participant ids."""
        return {
            "slug": self.slug,
            "user": self.user,
            "labels": self.labels,
            "mean_r": self.mean_r(),
            "rows": self.rows,
            "timing": self.timing(),
            "participant_ids": self.participant_ids,
            "conditions": self.conditions,
            "by_condition": self.by_condition(),
        }


def _ok(response, what: str) -> dict:  # noqa: ANN001
    if response.status_code >= 400:
        raise DryRunError(f"{what}: HTTP {response.status_code}: {response.text[:300]}")
    return response.json()


class SimulatedSession:
    """One simulated participant driving the participant API through ``client``."""

    def __init__(self, client, slug: str, admin_headers: dict, user: StepUser) -> None:  # noqa: ANN001
        self.client, self.slug, self.admin, self.user = client, slug, admin_headers, user
        body = {"external_id": f"dry-run-{uuid.uuid4()}", "params": {"dry_run": "1"}}
        joined = _ok(
            client.post(
                f"{API}/studies/{slug}/participants",
                json={**body, "simulated": True},
                headers={**admin_headers, "X-Rdyn-Simulated": "1"},
            ),
            "join",
        )
        self.id = joined["participant_id"]
        self.headers = {"Authorization": f"Bearer {joined['token']}"}
        client.cookies.clear()  # each simulated participant is its own browser

    def post(self, path: str, body: dict) -> dict:
        """POST a participant action and return the new state."""
        return _ok(
            self.client.post(f"{API}/participant/{path}", json=body, headers=self.headers), path
        )

    def state(self) -> dict:
        """The participant's current state."""
        return _ok(self.client.get(f"{API}/participant/state", headers=self.headers), "state")

    def start(self) -> dict:
        """Consent, leave the instructions (answering any comprehension questions), answer the
        practice at random; the learning state (or the screened-out one)."""
        state = self.post("consent", {"agree": True})
        while state["phase"] == "instructions" and "comprehension" in state["step"]:
            state = self.comprehend(state["step"]["comprehension"])
        if state["phase"] == "instructions":
            state = self.post("advance", {})
        if state["phase"] != "practice":
            return state
        choice = "A" if self.user.rng.random() < 0.5 else "B"
        return self.post("advance", {"choice": choice, "rt_ms": 1000})

    def right(self) -> bool:
        """Whether this answer to a check is right: always for the oracle, with probability
        ``CHECK_ACCURACY`` for the noisy user."""
        return self.user.kind == "oracle" or self.user.rng.random() < CHECK_ACCURACY

    def comprehend(self, comprehension: dict) -> dict:
        """Answer one attempt at the comprehension questions (``checks.COMPREHENSION``)."""
        correct = {q.id: q.correct for q in checks.COMPREHENSION}
        answers = {}
        for q in comprehension["questions"]:
            wrong = [o["id"] for o in q["options"] if o["id"] != correct[q["id"]]]
            answers[q["id"]] = correct[q["id"]] if self.right() else wrong[0]
        body = {"attempt": comprehension["attempt"], "answers": answers, "rt_ms": 5000}
        return self.post("comprehension", body)

    def check(self, step: dict) -> dict:
        """Answer an attention check: the option whose car leaves the road (or collides)."""

        def odd(clip: dict) -> bool:
            return clip.get("manoeuvre") == "drift_shoulder" or clip["collision"]["any"]

        expected = "A" if odd(step["options"]["A"]) else "B"
        choice = expected if self.right() else ("B" if expected == "A" else "A")
        body = {"check_index": step["check_index"], "choice": choice, "rt_ms": 1500}
        return self.post("checks", body)

    def answer(self, step: dict) -> tuple[dict, float]:
        """Answer the shown sub-query as the user model would; (new state, seconds)."""
        if step["subquery"] == 1:
            self.user.start_query()
        feats = [
            np.asarray(clip["features"]["scaled"], dtype=float)
            for clip in (step["context"], step["options"]["A"], step["options"]["B"])
        ]
        body = {
            "query_index": step["query_index"],
            "subquery": step["subquery"],
            "choice": self.user.choose(*feats),
            "rt_ms": 1200,
            "replays": 0,
        }
        t0 = time.perf_counter()
        state = self.post("answers", body)
        return state, time.perf_counter() - t0

    def rate(self, step: dict) -> dict:
        """Rate every clip of a rating item at random (1..7)."""
        ratings = {clip["id"]: int(self.user.rng.integers(1, 8)) for clip in step["clips"]}
        return self.post(
            "ratings", {"item_index": step["item_index"], "ratings": ratings, "rt_ms": 4000}
        )

    def posterior(self, iteration: int) -> np.ndarray:
        """The stored posterior samples (M, P) and weights after ``iteration`` queries."""
        url = f"{API}/participants/{self.id}/posterior"
        data = _ok(self.client.get(url, params={"iteration": iteration}, headers=self.admin), url)
        return np.asarray(data["samples"]), np.asarray(data["weights"])


def study_spec(client, slug: str, admin_headers: dict) -> ModelSpec:  # noqa: ANN001
    """The model of a study, read from the admin API."""
    data = _ok(client.get(f"{API}/admin/studies/{slug}", headers=admin_headers), "study")
    return StudyConfig.from_json(data["config"]).model_spec()


def run_dry_run(
    client,  # noqa: ANN001 - httpx.Client or starlette TestClient
    *,
    slug: str,
    admin_token: str,
    n: int,
    user: str = "oracle",
    queries: int | None = None,
    truths: Sequence[Sequence[float]] | None = None,
    rng: np.random.Generator,
    progress: Callable[[int], None] | None = None,
) -> DryRunReport:
    """Run ``n`` simulated participants through study ``slug``; r per query count (eq. 12)."""
    if user not in ("oracle", "noisy"):
        raise ValueError("user must be oracle or noisy")
    admin_headers = {"Authorization": f"Bearer {admin_token}"}
    spec = study_spec(client, slug, admin_headers)
    if truths is not None and len(truths) < n:
        raise ValueError(f"{len(truths)} ground truths given for {n} participants")
    report = DryRunReport(slug, user, parameter_labels(spec))
    for i in range(n):
        truth = np.asarray(truths[i], float) if truths is not None else draw_ground_truth(spec, rng)
        if truth.shape != (spec.n_params,):
            raise ValueError(f"a ground truth needs {spec.n_params} values")
        sim = SimulatedSession(client, slug, admin_headers, StepUser(truth, spec, user, rng))
        report.participant_ids.append(sim.id)
        _run_one(sim, truth, spec, queries, report, i)
        if progress is not None:
            progress(i + 1)
    report.conditions = participant_conditions(client, slug, admin_headers, report.participant_ids)
    return report


def participant_conditions(
    client,  # noqa: ANN001
    slug: str,
    admin_headers: dict,
    ids: list[str],
) -> list[str | None]:
    """The condition of each of the simulated participants ``ids`` (the participants export)."""
    url = f"{API}/studies/{slug}/export/participants.json"
    params = {"simulated": "true", "excluded": "true"}
    rows = _ok(client.get(url, params=params, headers=admin_headers), url)
    by_id = {row["participant_id"]: row["condition"] for row in rows}
    return [by_id.get(pid) for pid in ids]


def _record_r(
    sim: SimulatedSession, truth: np.ndarray, spec: ModelSpec, it: int, report, i: int
) -> None:  # noqa: ANN001
    samples, weights = sim.posterior(it)
    r = alignment(samples, truth, spec, weights)
    report.rows.append({"participant": i, "iteration": it, **{f"r_{k}": v for k, v in r.items()}})


def _run_one(
    sim: SimulatedSession,
    truth: np.ndarray,
    spec: ModelSpec,
    queries: int | None,
    report: DryRunReport,
    i: int,
) -> None:
    state = sim.start()
    if state["phase"] != "learning":
        return  # screened out by the comprehension check
    total = state["progress"]["total"]
    limit = total if queries is None else min(queries, total)
    _record_r(sim, truth, spec, 0, report, i)
    while state["phase"] == "learning" and state["step"]["kind"] in ("subquery", "check"):
        step = state["step"]
        if step["kind"] == "check":  # an attention check: never part of the learning
            state = sim.check(step)
            continue
        if step["query_index"] >= limit:
            return  # stopped early on purpose (--queries below the study's N)
        state, seconds = sim.answer(step)
        report.answer_seconds.append(seconds)
        report.answer_participants.append(i)
        if step["subquery"] == spec.subqueries:
            _record_r(sim, truth, spec, step["query_index"] + 1, report, i)
    deadline = time.monotonic() + 600
    while state["phase"] == "rating":
        if state["step"]["kind"] == "preparing":  # a rating item being planned: read again
            if time.monotonic() > deadline:
                raise RuntimeError("a rating item was not ready after 10 minutes")
            time.sleep(0.05)
            state = sim.state()
            continue
        state = sim.rate(state["step"])


# A running job's thread stamps ``heartbeat_at`` this often; a running job whose heartbeat is
# older than STALE_AFTER_S belongs to a server that died (or restarted): reading it says so.
HEARTBEAT_S = 5.0
STALE_AFTER_S = 60.0
SERVER_RESTARTED = "failed: the server restarted"


@dataclass
class DryRunJob:
    """The JSON view of a stored dry-run job (``models.DryRunJob``)."""

    id: str
    slug: str
    n: int
    user: str
    queries: int | None
    status: str = "running"  # running, done, failed
    done: int = 0
    result: dict | None = None
    error: str | None = None
    started: float = field(default_factory=time.time)
    finished: float | None = None

    @classmethod
    def of(cls, row: models.DryRunJob) -> DryRunJob:
        """The view of a stored row."""
        finished = None if row.finished_at is None else _aware(row.finished_at).timestamp()
        return cls(
            row.id, row.slug, row.n, row.user, row.queries, row.status, row.done, row.result,
            row.error, _aware(row.started_at).timestamp(), finished,
        )  # fmt: skip

    def as_dict(self) -> dict:
        """JSON view of the job."""
        keys = ("id", "slug", "n", "user", "queries", "status", "done", "result", "error")
        out = {k: getattr(self, k) for k in keys}
        return {**out, "started": self.started, "finished": self.finished}


def _aware(moment: datetime) -> datetime:
    """SQLite returns naive datetimes (stored as UTC)."""
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def server_name() -> str:
    """The process running a job: host and pid (shown, and used to tell servers apart)."""
    return f"{socket.gethostname()}:{os.getpid()}"[:120]


class DryRunJobs:
    """Dry runs stored in the study database: started in a thread of the serving process,
    reported by any process; a job whose process died reads as failed."""

    def __init__(self, sessions: sessionmaker[Session]) -> None:
        self._sessions = sessions

    def start(
        self,
        *,
        session: Session,
        app,
        slug: str,
        n: int,
        user: str,
        queries: int | None,  # noqa: ANN001
    ) -> DryRunJob:
        """Add a new job to the request's ``session`` (committed with the request) and run it
        against ``app`` in-process, in a daemon thread that starts once the job is stored."""
        row = models.DryRunJob(
            id=uuid.uuid4().hex[:12], slug=slug, n=n, user=user, queries=queries,
            status="running", done=0, server=server_name(), started_at=utcnow(),
            heartbeat_at=utcnow(),
        )  # fmt: skip
        session.add(row)
        session.flush()
        job = DryRunJob.of(row)
        threading.Thread(target=self._run, args=(app, job), daemon=True).start()
        return job

    def _stored(self, job_id: str, timeout: float = 60.0) -> bool:
        """Wait until the request that added the job has committed (False: it never did)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._sessions() as session:
                if session.get(models.DryRunJob, job_id) is not None:
                    return True
            time.sleep(0.05)
        return False

    def _update(self, job_id: str, **values: object) -> None:
        with self._sessions() as session:
            row = session.get(models.DryRunJob, job_id)
            if row is not None:
                for key, value in values.items():
                    setattr(row, key, value)
                row.heartbeat_at = utcnow()
                session.commit()

    def _run(self, app, job: DryRunJob) -> None:  # noqa: ANN001
        if not self._stored(job.id):
            return  # the request was rolled back: no job was acknowledged
        stop = threading.Event()
        beat = threading.Thread(target=self._beat, args=(job.id, stop), daemon=True)
        beat.start()
        try:
            with in_process_client(app) as client:
                report = run_dry_run(
                    client,
                    slug=job.slug,
                    admin_token=app.state.settings.admin_token,
                    n=job.n,
                    user=job.user,
                    queries=job.queries,
                    rng=np.random.default_rng(),
                    progress=lambda k: self._update(job.id, done=k),
                )
            values = {"result": report.as_dict(), "status": "done"}
        except Exception as exc:  # noqa: BLE001 - reported to the researcher through the job
            values = {"error": f"{type(exc).__name__}: {exc}", "status": "failed"}
        finally:
            stop.set()
        self._update(job.id, finished_at=utcnow(), **values)

    def _beat(self, job_id: str, stop: threading.Event) -> None:
        while not stop.wait(HEARTBEAT_S):
            try:
                self._update(job_id)
            except Exception:  # noqa: BLE001 - a missed beat; the next one may succeed
                continue

    def get_or_raise(self, job_id: str, *, session: Session | None = None) -> DryRunJob:
        """The job with ``job_id`` or NotFoundError; a running job whose server stopped beating
        is marked ``failed: the server restarted`` (in ``session``, the request's, flushed;
        without one in a session of its own, committed)."""
        if session is None:
            with self._sessions() as own:
                job = self.get_or_raise(job_id, session=own)
                own.commit()
                return job
        row = session.get(models.DryRunJob, job_id)
        if row is None:
            raise NotFoundError(f"no dry run {job_id!r}")
        age = (utcnow() - _aware(row.heartbeat_at)).total_seconds()
        if row.status == "running" and age > STALE_AFTER_S:
            row.status, row.error, row.finished_at = "failed", SERVER_RESTARTED, utcnow()
            session.flush()
        return DryRunJob.of(row)


_JOBS_LOCK = threading.Lock()


class WithoutLifespan:
    """An ASGI wrapper of a running app that answers lifespan events itself.

    A ``TestClient`` used as a context manager sends ``lifespan.startup`` and, on exit,
    ``lifespan.shutdown``; the serving app's shutdown closes its background planner and
    resources (issue 11, item 1), so those events must never reach it.
    """

    def __init__(self, app) -> None:  # noqa: ANN001
        self.app = app

    async def __call__(self, scope, receive, send) -> None:  # noqa: ANN001
        if scope["type"] != "lifespan":
            await self.app(scope, receive, send)
            return
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await send({"type": "lifespan.shutdown.complete"})
                return


def in_process_client(app, *, lifespan: bool = False):  # noqa: ANN001, ANN201
    """An httpx-style client calling ``app`` in this process; use it as a context manager.

    By default the app's lifespan is never entered or left (the app is already serving: a dry
    run started from the API). ``lifespan=True`` runs it, for an app made for this client alone
    (``rdyn dry-run`` without ``--base-url``).
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # starlette prefers httpx2; httpx works
        from fastapi.testclient import TestClient
    return TestClient(app if lifespan else WithoutLifespan(app))


def jobs_of(app) -> DryRunJobs:  # noqa: ANN001
    """The dry-run registry of ``app`` (created on first use)."""
    with _JOBS_LOCK:
        if getattr(app.state, "dry_runs", None) is None:
            app.state.dry_runs = DryRunJobs(app.state.sessions)
        return app.state.dry_runs


def summary(report: DryRunReport) -> str:
    """The printed summary of a dry run."""
    return f"dry run of {report.slug!r}: {len(report.participant_ids)} {report.user} " + (
        f"participants\n\n{report.table()}"
    )
