"""Dry-run jobs stored in the study database (``models.DryRunJob``): started in a thread of the
serving process, read by any process; a job whose process died reads as failed."""

from __future__ import annotations

import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.study import models
from app.study.errors import NotFoundError
from app.study.models import utcnow
from app.web.dryrun.client import in_process_client
from app.web.dryrun.simulate import run_dry_run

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
        finished = None if row.finished_at is None else row.finished_at.timestamp()
        return cls(
            row.id, row.slug, row.n, row.user, row.queries, row.status, row.done, row.result,
            row.error, row.started_at.timestamp(), finished,
        )  # fmt: skip

    def as_dict(self) -> dict:
        """JSON view of the job."""
        keys = ("id", "slug", "n", "user", "queries", "status", "done", "result", "error")
        out = {k: getattr(self, k) for k in keys}
        return {**out, "started": self.started, "finished": self.finished}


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
        age = (utcnow() - row.heartbeat_at).total_seconds()
        if row.status == "running" and age > STALE_AFTER_S:
            row.status, row.error, row.finished_at = "failed", SERVER_RESTARTED, utcnow()
            session.flush()
        return DryRunJob.of(row)


_JOBS_LOCK = threading.Lock()


def jobs_of(app) -> DryRunJobs:  # noqa: ANN001
    """The dry-run registry of ``app`` (created on first use)."""
    with _JOBS_LOCK:
        if getattr(app.state, "dry_runs", None) is None:
            app.state.dry_runs = DryRunJobs(app.state.sessions)
        return app.state.dry_runs
