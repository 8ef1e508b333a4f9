"""Load benchmark (`make bench-load`, not a test): many participants at once at a human pace.

Starts `rdyn serve` (uvicorn) on 127.0.0.1 against a temporary SQLite file (or
``--database-url``, e.g. the PostgreSQL server of scripts/pg_test_server.sh), creates a study
with `rdyn demo` on the default 10 000-query database (built if missing), then drives
``--participants`` simulated participants concurrently with async httpx through the real flow:
join, consent, instructions, practice, then each sub-query of ``--queries`` hierarchical
queries, answered A/B at random after a randomised pause of a few seconds, then ``--ratings``
rating items (rated at random after ``--rating-pause`` seconds each). Every participant GETs
its state once per sub-query (as a reload would). The run stops after ``--max-seconds``.

Prints p50/p95/p99 latency of answer and rating POSTs and state GETs, errors by status, the
server process tree's CPU and the load generator's own, and checks in the database that
every acknowledged answer is stored exactly once (and as many rated items as acknowledged).
Everything stays on loopback.
Timings are of this machine at this moment.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import func, select

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.study.db import make_engine, make_sessionmaker  # noqa: E402
from app.study.models import Participant, RatingItem, ShownSubquery, Study  # noqa: E402
from app.web.cli import ensure_query_db  # noqa: E402

QUERY_DB = ROOT / "data" / "queries-s2-n10000-seed0.npz"
RETRIES = 3  # the page's JavaScript resends an unanswered action with backoff, so do we


def build_parser(description: str = __doc__.splitlines()[0]) -> argparse.ArgumentParser:
    """The options of the load benchmark (scripts/soak.py adds its own)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--participants", type=int, default=200, help="concurrent participants")
    p.add_argument("--queries", type=int, default=3, help="hierarchical queries per participant")
    p.add_argument("--ratings", type=int, default=0, help="rating items after learning")
    p.add_argument(
        "--rating-pause",
        type=float,
        nargs=2,
        default=(20.0, 40.0),
        metavar=("MIN", "MAX"),
        help="seconds spent on a rating item (a demo and five clips to watch and rate)",
    )
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    p.add_argument("--database-url", default=None, help="default: a temporary SQLite file")
    p.add_argument("--max-seconds", type=float, default=600.0, help="stop driving after this")
    p.add_argument("--pause", type=float, nargs=2, default=(2.0, 6.0), metavar=("MIN", "MAX"))
    p.add_argument("--ramp-seconds", type=float, default=10.0, help="arrivals spread over this")
    p.add_argument("--samples", type=int, default=1000, help="posterior samples M")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--query-db", type=Path, default=QUERY_DB, help="built if missing")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


# ---------------------------------------------------------------- the server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rdyn(*args: str, env: dict) -> None:
    """Run an `rdyn` subcommand of this environment (the venv's console script)."""
    exe = Path(sys.executable).with_name("rdyn")
    subprocess.run([str(exe), *args], env=env, check=True, stdout=subprocess.DEVNULL)


def start_server(env: dict, port: int, workers: int, log: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("rdyn")
    cmd = [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port)]
    with log.open("wb") as out:
        return subprocess.Popen(
            [*cmd, "--workers", str(workers)],
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: stopped as one below
        )


def wait_ready(base: str, slug: str, server: subprocess.Popen, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the server exited with {server.returncode}")
        try:
            if httpx.get(f"{base}/api/v1/studies/{slug}", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"the server was not ready after {timeout:.0f} s")


def stop_server(server: subprocess.Popen) -> None:
    if server.poll() is None:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=10)


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def tree_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of ``pid`` and its descendants (psutil, else /proc)."""
    try:
        import psutil

        procs = [psutil.Process(pid)]
        procs += procs[0].children(recursive=True)
        total = 0.0
        for proc in procs:
            try:
                times = proc.cpu_times()
                total += times.user + times.system
            except psutil.Error:
                continue
        return total
    except ImportError:
        pass
    ticks, total, todo = os.sysconf("SC_CLK_TCK"), 0.0, [pid]
    while todo:
        current = todo.pop()
        try:
            fields = Path(f"/proc/{current}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / ticks
        todo += _children(current)
    return total


# ---------------------------------------------------------------- the participants


@dataclass
class Tally:
    """What every participant measured."""

    answer_ms: list[float] = field(default_factory=list)
    rating_ms: list[float] = field(default_factory=list)
    wait_ms: list[float] = field(default_factory=list)  # "preparing" shown until the item
    state_ms: list[float] = field(default_factory=list)
    other_ms: list[float] = field(default_factory=list)
    errors: Counter = field(default_factory=Counter)
    acknowledged: dict = field(default_factory=dict)  # (pid, query, subquery) -> choice
    stamps: dict = field(default_factory=dict)  # kind -> monotonic end of each timed request
    finished: int = 0
    rated: int = 0
    retries: int = 0


async def call(client: httpx.AsyncClient, tally: Tally, kind: str, method: str, url: str, **kw):
    """One request, timed into ``kind``; resent on errors; the JSON body, or None."""
    for attempt in range(RETRIES + 1):
        t0 = time.perf_counter()
        try:
            response = await client.request(method, url, **kw)
            status = response.status_code
        except httpx.HTTPError as exc:
            status = f"{type(exc).__name__}"
        ms = 1000 * (time.perf_counter() - t0)
        if status in (200, 201):
            getattr(tally, f"{kind}_ms").append(ms)
            tally.stamps.setdefault(kind, []).append(time.monotonic())
            return response.json()
        tally.errors[f"{kind} {status}"] += 1
        if isinstance(status, int) and 400 <= status < 500:
            return None  # a client error does not go away by resending
        if attempt < RETRIES:
            tally.retries += 1
            await asyncio.sleep(0.5 * 2**attempt)
    return None


async def participant(
    i: int, client: httpx.AsyncClient, args: argparse.Namespace, tally: Tally, deadline: float
) -> None:
    rng = np.random.default_rng([args.seed, i])
    await asyncio.sleep(rng.uniform(0, args.ramp_seconds))
    body = {"external_id": f"bench-{i}", "params": {"PROLIFIC_PID": f"bench-{i}"}}
    joined = await call(
        client, tally, "other", "POST", f"/studies/{args.slug}/participants", json=body
    )
    if joined is None:
        return
    pid, headers = joined["participant_id"], {"authorization": f"Bearer {joined['token']}"}

    kw = {"headers": headers}

    async def post(kind: str, path: str, payload: dict):
        return await call(client, tally, kind, "POST", f"/participant/{path}", json=payload, **kw)

    state = await call(client, tally, "state", "GET", "/participant/state", **kw)
    if state is None or (state := await post("other", "consent", {"agree": True})) is None:
        return
    if (state := await post("other", "advance", {})) is None:
        return
    rt = int(rng.uniform(*args.pause) * 1000)
    choice = str(rng.choice(["A", "B"]))
    state = await post("other", "advance", {"choice": choice, "rt_ms": rt})
    max_steps = 2 * args.queries * 4 + args.ratings + 60  # sub-queries, items, polls
    for _ in range(max_steps):
        if state is None or time.monotonic() > deadline:
            return
        step = state["step"]
        if step["kind"] == "preparing":  # as the page does: read again after 1 s, 1.5 s, … 5 s
            waited, delay = time.perf_counter(), 1.0
            while state is not None and state["step"]["kind"] == "preparing":
                if time.monotonic() > deadline:
                    return
                await asyncio.sleep(delay)
                delay = min(5.0, delay * 1.5)
                state = await call(client, tally, "state", "GET", "/participant/state", **kw)
            tally.wait_ms.append(1000 * (time.perf_counter() - waited))
            continue
        if step["kind"] == "rating":
            tally.finished += step["item_index"] == 0
            pause = rng.uniform(*args.rating_pause)
            await asyncio.sleep(min(pause, max(0.0, deadline - time.monotonic())))
            ratings = {clip["id"]: int(rng.integers(1, 8)) for clip in step["clips"]}
            body = {"item_index": step["item_index"], "ratings": ratings, "rt_ms": int(pause * 1e3)}
            state = await post("rating", "ratings", body)
            if state is not None:
                tally.rated += 1
            continue
        if step["kind"] != "subquery":
            tally.finished += state["phase"] == "done" and not args.ratings
            return
        pause = rng.uniform(*args.pause)
        await asyncio.sleep(min(pause, max(0.0, deadline - time.monotonic())))
        if await call(client, tally, "state", "GET", "/participant/state", **kw) is None:
            return
        choice = str(rng.choice(["A", "B"]))
        key = (pid, step["query_index"], step["subquery"])
        answer = {
            "query_index": key[1],
            "subquery": key[2],
            "choice": choice,
            "rt_ms": int(pause * 1000),
        }
        state = await post("answer", "answers", answer)
        if state is not None:
            tally.acknowledged[key] = choice


async def drive(base: str, args: argparse.Namespace) -> tuple[Tally, float]:
    tally = Tally()
    limits = httpx.Limits(max_connections=args.participants + 10)
    timeout = httpx.Timeout(60.0)
    async with httpx.AsyncClient(base_url=f"{base}/api/v1", limits=limits, timeout=timeout) as c:
        t0 = time.monotonic()
        deadline = t0 + args.max_seconds
        tasks = [participant(i, c, args, tally, deadline) for i in range(args.participants)]
        await asyncio.gather(*tasks)
        return tally, time.monotonic() - t0


# ---------------------------------------------------------------- checks and report


def check_answers(url: str, slug: str, acknowledged: dict) -> dict[str, int]:
    """Compare the acknowledged answers with the stored ones (each once, same choice)."""
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            stmt = (
                select(
                    ShownSubquery.participant_id,
                    ShownSubquery.query_index,
                    ShownSubquery.subquery,
                    ShownSubquery.choice,
                )
                .join(Participant, Participant.id == ShownSubquery.participant_id)
                .join(Study, Study.id == Participant.study_id)
                .where(Study.slug == slug, ShownSubquery.choice.is_not(None))
            )
            rows = session.execute(stmt).all()
            rated = session.scalar(
                select(func.count(RatingItem.id))
                .join(Participant, Participant.id == RatingItem.participant_id)
                .join(Study, Study.id == Participant.study_id)
                .where(Study.slug == slug, RatingItem.answered_at.is_not(None))
            )
    finally:
        engine.dispose()
    stored = Counter((r[0], r[1], r[2]) for r in rows)
    choice = {(r[0], r[1], r[2]): r[3] for r in rows}
    return {
        "acknowledged": len(acknowledged),
        "stored": sum(stored.values()),
        "missing": sum(1 for k in acknowledged if stored[k] == 0),
        "stored more than once": sum(1 for n in stored.values() if n > 1),
        "choice differs": sum(1 for k, c in acknowledged.items() if choice.get(k, c) != c),
        "stored, not acknowledged": sum(1 for k in stored if k not in acknowledged),
        "rated items stored": int(rated or 0),
    }


def latency_rows(tally: Tally) -> list[str]:
    rows = [f"{'requests':<22}{'n':>7}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}{'max ms':>9}"]
    for name, values in (
        ("answer POST", tally.answer_ms),
        ("rating POST", tally.rating_ms),
        ("'preparing' shown", tally.wait_ms),
        ("state GET", tally.state_ms),
        ("join/consent/advance", tally.other_ms),
    ):
        if values:
            p50, p95, p99 = np.percentile(values, [50, 95, 99])
            rows.append(
                f"{name:<22}{len(values):>7}{p50:>9.0f}{p95:>9.0f}{p99:>9.0f}{max(values):>9.0f}"
            )
        else:
            rows.append(f"{name:<22}{0:>7}")
    return rows


def report(args, tally: Tally, wall: float, cpu: float, checks: dict, url: str) -> None:
    backend = url.split(":", 1)[0]
    print(
        f"\nload benchmark: {args.participants} participants x {args.queries} queries"
        f" + {args.ratings} rating items, "
        f"{args.workers} worker(s), {backend}, M={args.samples}, pause {args.pause[0]:g}-"
        f"{args.pause[1]:g} s, {wall:.0f} s of driving"
    )
    print("\n".join(latency_rows(tally)))
    errors = ", ".join(f"{k}: {n}" for k, n in sorted(tally.errors.items())) or "none"
    print(f"errors by status: {errors} (resends: {tally.retries})")
    print(f"participants reaching the end of learning: {tally.finished} / {args.participants}")
    if args.ratings:
        print(f"rating items answered: {tally.rated} / {args.participants * args.ratings}")
    print(f"server CPU: {cpu:.1f} s over {wall:.0f} s = {100 * cpu / wall:.0f}% of one core")
    gen = getattr(args, "generator_cpu", None)
    if gen is not None:  # on the same cores: what the machine had left for the server
        print(
            f"load generator CPU (this process): {gen:.1f} s = {100 * gen / wall:.0f}% of one core"
        )
    print("answers: " + ", ".join(f"{k} {v}" for k, v in checks.items()))
    ok = checks["missing"] == checks["stored more than once"] == checks["choice differs"] == 0
    ok = ok and checks["rated items stored"] >= tally.rated
    print("every acknowledged answer stored exactly once: " + ("yes" if ok else "NO"))


def prepare_study(args: argparse.Namespace, url: str) -> dict[str, str]:
    """Migrate ``url`` and create the study ``args.slug`` on it; the server's environment."""
    env = {
        **os.environ,
        "DATABASE_URL": url,
        "RDYN_ENVIRONMENT": "test",
        "RDYN_SECRET_KEY": secrets.token_urlsafe(32),
        "RDYN_ADMIN_TOKEN": secrets.token_urlsafe(32),
    }
    rdyn("db", "upgrade", env=env)
    demo = ["--slug", args.slug, "--queries", str(args.queries), "--ratings", str(args.ratings)]
    rdyn("demo", *demo, "--samples", str(args.samples), "--query-db", str(args.query_db), env=env)
    return env


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.slug = f"bench-{secrets.token_hex(3)}"  # a new study each run, also on a kept database
    ensure_query_db(args.query_db)
    with tempfile.TemporaryDirectory(prefix="rdyn-bench-") as tmp:
        url = args.database_url or f"sqlite:///{tmp}/bench.sqlite3"
        env = prepare_study(args, url)
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        log = Path(tmp) / "server.log"
        server = start_server(env, port, args.workers, log)
        try:
            wait_ready(base, args.slug, server)
            cpu0, own0 = tree_cpu_seconds(server.pid), time.process_time()
            tally, wall = asyncio.run(drive(base, args))
            cpu = tree_cpu_seconds(server.pid) - cpu0
            args.generator_cpu = time.process_time() - own0  # this process: the participants
        except BaseException:
            sys.stderr.write(log.read_text(errors="replace")[-4000:])
            raise
        finally:
            stop_server(server)
        checks = check_answers(url, args.slug, tally.acknowledged)
    report(args, tally, wall, cpu, checks, url)
    return 0 if checks["missing"] == checks["stored more than once"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
