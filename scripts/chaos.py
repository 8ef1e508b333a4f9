"""Resilience driver (not a test): participants answer while servers or PostgreSQL crash.

Starts ``--servers`` ``rdyn serve`` processes (each its own process group: uvicorn and its
learning processes) on one database (a temporary SQLite file, or a new database on the
PostgreSQL server of ``--database-url``), creates a study with `rdyn demo`, and drives
``--participants`` concurrent participants at a quick pace through the real HTTP flow (join,
consent, instructions, practice, every sub-query, every rating item), each one's requests
alternating between the servers and resent as the pages resend them (on 503 after its
``Retry-After``, on a dropped connection after a short backoff). Every finished participant is
then excluded through the admin API (an admin write). Meanwhile ``--count`` faults are injected
at random moments, one at a time, of the ``--fault`` kinds in turn:

  server-kill   SIGKILL a random server's whole process group, start it again on its port
  pg-immediate  scripts/pg_test_server.sh restart --immediate (RDYN_PG_STATE: that server)
  pg-kill       scripts/pg_test_server.sh restart --kill (SIGKILL of the postmaster)

At the end it checks (scripts/chaos_checks.py) that every acknowledged join, answer, rating
and exclusion is stored exactly once, every participant finished, every posterior replays bit
for bit from the stored answers, no advisory lock is held (PostgreSQL), no response was a 500
and every 503 carried Retry-After, and that no server died but the ones it killed (a
PostgreSQL restart is recovered without restarting `rdyn serve`: same PIDs). Prints a summary
(``--json FILE`` too) and exits 1 on any violation.

  python scripts/chaos.py --fault server-kill --count 100
  python scripts/chaos.py --database-url "$(scripts/pg_test_server.sh url)" \\
      --fault pg-immediate --fault pg-kill --count 20
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import bench_load  # scripts/bench_load.py: the server launcher, the query database
import httpx
import numpy as np
from chaos_checks import Ledger, check_database
from sqlalchemy import create_engine, make_url
from sqlalchemy.pool import NullPool

ROOT = bench_load.ROOT
PG_SCRIPT = ROOT / "scripts" / "pg_test_server.sh"
FAULTS = ("server-kill", "pg-immediate", "pg-kill")
PATIENCE_S = 300.0  # a request resent this long without an answer: the participant is stuck
OUTAGE_TAIL_S = 5.0  # 503s this soon after a database restart still count as its outage
MAX_STEPS = 200


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fault", action="append", choices=FAULTS, help="repeat for a mix")
    p.add_argument("--count", type=int, default=10, help="faults to inject")
    p.add_argument("--servers", type=int, default=2, help="rdyn serve processes")
    p.add_argument("--participants", type=int, default=6, help="concurrent participants")
    p.add_argument("--database-url", default=None, help="PostgreSQL server (a new database on it)")
    p.add_argument("--interval", type=float, nargs=2, default=(1.0, 4.0), metavar=("MIN", "MAX"))
    p.add_argument("--min-up", type=float, default=5.0, help="s a server serves before a kill")
    p.add_argument("--down", type=float, nargs=2, default=(0.5, 3.0), metavar=("MIN", "MAX"))
    p.add_argument("--pace", type=float, nargs=2, default=(0.05, 0.4), metavar=("MIN", "MAX"))
    p.add_argument("--queries", type=int, default=3, help="hierarchical queries per participant")
    p.add_argument("--ratings", type=int, default=1, help="rating items per participant")
    p.add_argument("--samples", type=int, default=200, help="posterior samples M")
    p.add_argument("--learning-workers", type=int, default=1, help="per server")
    p.add_argument("--query-db", type=Path, default=bench_load.QUERY_DB)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the summary here")
    p.add_argument("--logs", type=Path, default=None, help="keep the servers' logs here")
    args = p.parse_args(argv)
    args.fault = args.fault or ["server-kill"]
    if args.count < 0 or args.servers < 1 or args.participants < 1:
        p.error("--count must be >= 0, --servers and --participants >= 1")
    pg_faults = any(f.startswith("pg-") for f in args.fault)
    if pg_faults and not (args.database_url or "").startswith("postgresql"):
        p.error("--fault pg-*: give --database-url of the server of scripts/pg_test_server.sh")
    return args


# ---------------------------------------------------------------- servers and database


@dataclass
class Node:
    """One ``rdyn serve`` process group on a fixed port."""

    index: int
    port: int
    process: subprocess.Popen | None = None
    starts: int = 0
    ready: bool = False  # started and answering (not being killed or restarted)
    ready_at: float = 0.0  # monotonic time it last became ready

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"


class Cluster:
    """The servers of one run, started and killed as whole process groups."""

    def __init__(self, env: dict, slug: str, n: int, logs: Path) -> None:
        self.env, self.slug, self.logs = env, slug, logs
        self.nodes = [Node(i, bench_load.free_port()) for i in range(n)]

    def start(self, node: Node) -> None:
        log = self.logs / f"server{node.index}-{node.starts}.log"
        node.starts += 1
        node.process = bench_load.start_server(self.env, node.port, 1, log)
        bench_load.wait_ready(node.base, self.slug, node.process)
        node.ready, node.ready_at = True, time.monotonic()

    def kill(self, node: Node) -> None:
        """SIGKILL the node's process group and wait until every member is gone."""
        assert node.process is not None
        os.killpg(node.process.pid, signal.SIGKILL)
        node.process.wait(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                os.killpg(node.process.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.05)
        raise RuntimeError(f"server {node.index}'s process group outlived a SIGKILL")

    def pids(self) -> list[int | None]:
        return [n.process.pid if n.process and n.process.poll() is None else None for n in self]

    def stop(self) -> None:
        for node in self.nodes:
            if node.process is not None:
                bench_load.stop_server(node.process)

    def __iter__(self):  # noqa: ANN204
        return iter(self.nodes)


def new_pg_database(server_url: str) -> str:
    """A new, empty database on the PostgreSQL server of ``server_url``; its URL."""
    url = make_url(server_url)
    name = f"rdyn_chaos_{uuid.uuid4().hex[:10]}"
    admin = create_engine(url, isolation_level="AUTOCOMMIT", poolclass=NullPool)
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    admin.dispose()
    return url.set(database=name).render_as_string(hide_password=False)


def drop_pg_database(url: str) -> None:
    server = make_url(url).set(database="postgres")
    admin = create_engine(server, isolation_level="AUTOCOMMIT", poolclass=NullPool)
    with admin.connect() as conn:
        conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)')
    admin.dispose()


def restart_postgresql(how: str, down: float) -> None:
    """Crash and restart the PostgreSQL test server (``--immediate`` or ``--kill``)."""
    cmd = ["bash", str(PG_SCRIPT), "restart", how, "--down", f"{down:.2f}"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


# ---------------------------------------------------------------- the participants


@dataclass
class Run:
    """What the participants and the fault loop share."""

    args: argparse.Namespace
    cluster: Cluster
    admin_token: str
    ledger: Ledger = field(default_factory=Ledger)
    statuses: Counter = field(default_factory=Counter)  # "503 in outage", "500", ...
    violations: list[str] = field(default_factory=list)
    faults: Counter = field(default_factory=Counter)
    outage_until: float = 0.0  # monotonic time; 0 = no database outage
    in_outage: bool = False
    faults_over: asyncio.Event = field(default_factory=asyncio.Event)
    finished: int = 0
    resends: int = 0
    restart_s: list[float] = field(default_factory=list)  # a killed server's time to answer
    gave_up: list = field(default_factory=list)  # participants unanswered for PATIENCE_S

    def outage(self) -> bool:
        return self.in_outage or time.monotonic() < self.outage_until


class Participant:
    """One participant: its requests go to the servers in turn and are resent like the page's."""

    def __init__(self, run: Run, client: httpx.AsyncClient, n: int) -> None:
        self.run, self.client, self.n = run, client, n
        self.rng = np.random.default_rng([run.args.seed, n])
        self.sent = int(self.rng.integers(len(run.cluster.nodes)))
        self.headers: dict[str, str] = {}
        self.external = f"chaos-{n}"
        self.id = ""

    async def send(self, method: str, path: str, body: dict | None = None, **kw) -> httpx.Response:
        """The first non-5xx answer to the request, resent on 503 (after Retry-After), 5xx and
        dropped connections; raises TimeoutError after PATIENCE_S."""
        run, give_up = self.run, time.monotonic() + PATIENCE_S
        delay = 0.25
        headers = kw.pop("headers", self.headers)
        while True:
            node = run.cluster.nodes[self.sent % len(run.cluster.nodes)]
            self.sent += 1
            wait = delay
            try:
                r = await self.client.request(
                    method, node.base + path, json=body, headers=headers, **kw
                )
            except httpx.TransportError as exc:
                run.statuses[f"{type(exc).__name__}"] += 1
            else:
                if r.status_code < 500:
                    return r
                where = "in outage" if run.outage() else "otherwise"
                run.statuses[f"{r.status_code} {where}"] += 1
                retry_after = r.headers.get("retry-after")
                if r.status_code != 503 or retry_after is None:
                    run.violations.append(
                        f"{method} {path}: {r.status_code} (Retry-After {retry_after}) "
                        f"{r.text[:200]}"
                    )
                else:
                    wait = float(retry_after)
            if time.monotonic() + wait > give_up:
                raise TimeoutError(f"{method} {path}: no answer in {PATIENCE_S:.0f} s")
            run.resends += 1
            delay = min(4.0, delay * 2)
            await asyncio.sleep(wait)

    async def ok(self, method: str, path: str, body: dict | None = None, **kw) -> dict:
        """The JSON of a 2xx answer; a 4xx is a violation (raised as RuntimeError)."""
        r = await self.send(method, path, body, **kw)
        if r.status_code >= 300:
            raise RuntimeError(f"{method} {path}: {r.status_code} {r.text[:200]}")
        return r.json() if r.content else {}

    async def join(self) -> dict:
        slug = self.run.cluster.slug
        body = {"external_id": self.external, "params": {"PROLIFIC_PID": self.external}}
        joined = await self.ok("POST", f"/api/v1/studies/{slug}/participants", body, headers={})
        self.id, self.headers = (
            joined["participant_id"],
            {"authorization": f"Bearer {joined['token']}"},
        )
        self.run.ledger.joins[self.external] = self.id
        return await self.ok("GET", "/api/v1/participant/state")

    def action(self, step: dict) -> tuple[str, dict]:
        """The request answering ``step`` (random choices and ratings)."""
        kind = step["kind"]
        if kind == "consent":
            return "consent", {"agree": True}
        if kind == "instructions":
            return "advance", {}
        if kind == "practice":
            return "advance", {"choice": "A", "rt_ms": 900}
        if kind == "subquery":
            choice = str(self.rng.choice(["A", "B"]))
            body = {"query_index": step["query_index"], "subquery": step["subquery"]}
            return "answers", {**body, "choice": choice, "rt_ms": 1500}
        if kind == "rating":
            ratings = {c["id"]: int(self.rng.integers(1, 8)) for c in step["clips"]}
            return "ratings", {"item_index": step["item_index"], "ratings": ratings, "rt_ms": 8000}
        raise RuntimeError(f"no action for step {kind!r}")

    def acknowledged(self, path: str, body: dict) -> None:
        ledger = self.run.ledger
        if path == "answers":
            ledger.answers[(self.id, body["query_index"], body["subquery"])] = body["choice"]
        elif path == "ratings":
            ledger.ratings[(self.id, body["item_index"])] = body["ratings"]

    async def finish(self) -> None:
        """Take every step to the end, then exclude the participant through the admin API."""
        state = await self.join()
        pace = self.run.args.pace
        for _ in range(MAX_STEPS):
            if state["phase"] == "done":
                break
            step = state["step"]
            if step["kind"] == "preparing":
                await asyncio.sleep(0.5)
                state = await self.ok("GET", "/api/v1/participant/state")
                continue
            path, body = self.action(step)
            await asyncio.sleep(self.rng.uniform(*pace))
            r = await self.send("POST", f"/api/v1/participant/{path}", body)
            if r.status_code == 422 and path == "advance" and not body:
                # As the page does (static/js/participant.js): a 422 to leaving the
                # instructions is a resend whose first attempt left them; read the state.
                state = await self.ok("GET", "/api/v1/participant/state")
                continue
            if r.status_code >= 300:  # a violation; the page would reload and carry on
                self.run.violations.append(f"{self.external}: {path} {r.status_code} {r.text}")
                state = await self.ok("GET", "/api/v1/participant/state")
                continue
            state = r.json()
            self.acknowledged(path, body)
        else:
            raise RuntimeError(f"not done after {MAX_STEPS} steps: {state['step']}")
        self.run.finished += 1
        await self.exclude()

    async def exclude(self) -> None:
        slug, reason = self.run.cluster.slug, f"chaos run, participant {self.n}"
        headers = {"authorization": f"Bearer {self.run.admin_token}"}
        body = {"participant_id": self.id, "reason": reason}
        path = f"/api/v1/admin/studies/{slug}/exclusions"
        r = await self.send("POST", path, body, headers=headers)
        # 409: a resend after the first attempt was stored but its answer lost
        if r.status_code == 201 or (r.status_code == 409 and "already" in r.text):
            self.run.ledger.exclusions[self.id] = reason
        else:
            raise RuntimeError(f"exclusion: {r.status_code} {r.text[:200]}")


async def participant_slot(run: Run, client: httpx.AsyncClient, slot: int, counter: list) -> None:
    """Start one participant after another until the faults are over."""
    while not run.faults_over.is_set():
        n = counter[0]
        counter[0] += 1
        p = Participant(run, client, n)
        try:
            await p.finish()
        except TimeoutError:  # servers down for long: they come back later by the same link
            run.gave_up.append(p)
        except (RuntimeError, KeyError) as exc:
            run.violations.append(f"participant {p.external} ({p.id}) stuck: {exc}")


async def come_back(run: Run, p: Participant) -> None:
    """A participant who gave up during the faults opens the link again and finishes."""
    try:
        await p.finish()
    except (RuntimeError, TimeoutError, KeyError) as exc:
        run.violations.append(f"participant {p.external} ({p.id}) stuck after the faults: {exc}")


# ---------------------------------------------------------------- the faults


async def kill_a_server(run: Run, rng: np.random.Generator, restarts: list) -> None:
    """SIGKILL a random server that has served ``--min-up`` seconds (the other one may be
    restarting: both can be down) and start it again in the background."""

    def eligible() -> list[Node]:
        now = time.monotonic()
        return [n for n in run.cluster if n.ready and now - n.ready_at >= run.args.min_up]

    while not (up := eligible()):
        await asyncio.sleep(0.1)
    node = up[int(rng.integers(len(up)))]
    node.ready = False
    await asyncio.to_thread(run.cluster.kill, node)

    async def restart() -> None:
        t0 = time.monotonic()
        await asyncio.to_thread(run.cluster.start, node)
        run.restart_s.append(time.monotonic() - t0)

    restarts.append(asyncio.create_task(restart()))


async def restart_the_database(run: Run, kind: str, down: float) -> None:
    """Crash PostgreSQL and start it again; the servers must keep running (same PIDs)."""
    while not all(n.ready for n in run.cluster):
        await asyncio.sleep(0.1)
    before = run.cluster.pids()
    how = "--immediate" if kind == "pg-immediate" else "--kill"
    run.in_outage = True
    try:
        await asyncio.to_thread(restart_postgresql, how, down)
    finally:
        run.in_outage = False
        run.outage_until = time.monotonic() + OUTAGE_TAIL_S
    if run.cluster.pids() != before:
        run.violations.append(f"{kind}: servers {before} became {run.cluster.pids()}")


async def inject_faults(run: Run) -> None:
    """``--count`` faults at random moments, of the ``--fault`` kinds in turn (a killed server
    is restarted in the background; a database restart waits until every server is up)."""
    args = run.args
    rng = np.random.default_rng([args.seed, 10**6])
    restarts: list[asyncio.Task] = []
    try:
        for k in range(args.count):
            await asyncio.sleep(rng.uniform(*args.interval))
            kind = args.fault[k % len(args.fault)]
            if kind == "server-kill":
                await kill_a_server(run, rng, restarts)
            else:
                await restart_the_database(run, kind, rng.uniform(*args.down))
            run.faults[kind] += 1
            dead = [n.index for n in run.cluster if n.ready and n.process.poll() is not None]
            if dead:
                run.violations.append(f"after {kind}: servers {dead} died on their own")
            print(f"fault {sum(run.faults.values())}/{args.count}: {kind}", flush=True)
        await asyncio.gather(*restarts)
    finally:
        run.faults_over.set()


async def drive(run: Run) -> float:
    t0 = time.monotonic()
    limits = httpx.Limits(max_connections=run.args.participants * 2 + 10)
    async with httpx.AsyncClient(limits=limits, timeout=httpx.Timeout(60.0)) as client:
        counter = [0]
        slots = [participant_slot(run, client, i, counter) for i in range(run.args.participants)]
        await asyncio.gather(inject_faults(run), *slots)
        await asyncio.gather(*(come_back(run, p) for p in run.gave_up))
    return time.monotonic() - t0


# ---------------------------------------------------------------- the run


def summary(run: Run, wall: float, backend: str, figures: dict, tracebacks: int) -> dict:
    return {
        "backend": backend,
        "servers": run.args.servers,
        "faults": dict(run.faults),
        "seconds": round(wall, 1),
        "participants finished": run.finished,
        "gave up during the faults, finished after": len(run.gave_up),
        "responses and errors resent": dict(run.statuses),
        "resends": run.resends,
        "server restart s (median, max)": [
            round(float(np.median(run.restart_s)), 1) if run.restart_s else None,
            round(max(run.restart_s), 1) if run.restart_s else None,
        ],
        "tracebacks in server logs": tracebacks,
        **figures,
        "violations": run.violations,
    }


def environment(url: str, args: argparse.Namespace, admin_token: str) -> dict:
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
        "DATABASE_URL": url,
        "RDYN_ENVIRONMENT": "test",
        "RDYN_SECRET_KEY": secrets.token_urlsafe(32),
        "RDYN_ADMIN_TOKEN": admin_token,
        "RDYN_SELECTION_WORKERS": "1",
        "RDYN_LEARNING_WORKERS": str(args.learning_workers),
    }


def run_chaos(args: argparse.Namespace, tmp: Path) -> dict:
    """Set up, drive with faults, check; the summary."""
    slug = f"chaos-{secrets.token_hex(3)}"
    url = new_pg_database(args.database_url) if args.database_url else f"sqlite:///{tmp}/c.db"
    admin_token = secrets.token_urlsafe(32)
    env = environment(url, args, admin_token)
    cluster = Cluster(env, slug, args.servers, tmp)
    try:
        bench_load.ensure_query_db(args.query_db)
        bench_load.rdyn("db", "upgrade", env=env)
        demo = ["--slug", slug, "--queries", str(args.queries), "--ratings", str(args.ratings)]
        demo += ["--samples", str(args.samples), "--query-db", str(args.query_db)]
        bench_load.rdyn("demo", *demo, env=env)
        with ThreadPoolExecutor(len(cluster.nodes)) as pool:  # the first starts at once
            list(pool.map(cluster.start, cluster.nodes))
        print(f"{args.servers} servers up on {url.split(':', 1)[0]}, study {slug}", flush=True)
        run = Run(args, cluster, admin_token)
        wall = asyncio.run(drive(run))
        dead = [n.index for n in cluster if n.process.poll() is not None]
        if dead:
            run.violations.append(f"servers {dead} were not running at the end")
        cluster.stop()
        violations, figures = check_database(url, slug, run.ledger)
        run.violations += violations
        logs = [p.read_text(errors="replace") for p in tmp.glob("server*.log")]
        tracebacks = sum(log.count("Traceback") for log in logs)
        return summary(run, wall, url.split(":", 1)[0], figures, tracebacks)
    finally:
        cluster.stop()
        if args.database_url:
            drop_pg_database(url)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="rdyn-chaos-") as tmp:
        result = run_chaos(args, Path(tmp))
        if args.logs is not None:
            args.logs.mkdir(parents=True, exist_ok=True)
            for log in Path(tmp).glob("server*.log"):
                shutil.copy(log, args.logs / log.name)
        if result["violations"] or result["tracebacks in server logs"]:
            for log in sorted(Path(tmp).glob("server*.log")):
                text = log.read_text(errors="replace")
                if "Traceback" in text:
                    sys.stderr.write(f"--- {log.name} (last 3000 characters)\n{text[-3000:]}\n")
    for key, value in result.items():
        if key != "violations":
            print(f"{key}: {value}")
    for violation in result["violations"][:50]:
        print(f"VIOLATION: {violation}")
    ok = not result["violations"]
    print(f"violations: {len(result['violations'])} -> {'ok' if ok else 'FAILED'}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, default=str))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
