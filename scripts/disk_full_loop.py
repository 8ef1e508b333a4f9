"""Disk-full episodes under participant load (issue 32, item 2; a script, not a test).

Serves `rdyn serve` on a SQLite file and drives ``--participants`` participants through the
whole flow (join, consent, instructions, practice, ``--queries`` hierarchical queries of two
sub-queries, ``--ratings`` rating items), each starting a new session when one is done, and
resending a refused request (503) after a short pause, as the page does. Meanwhile it fills the
disk ``--episodes`` times: until the server has refused a write for lack of space (or
``--full-max`` seconds), then ``--hold`` seconds more, then the space is given back.

The disk (``--mode``):

- ``tmpfs`` (default when this process may mount): the database lives on a tmpfs of
  ``--size`` MB, filled by a file written until ``ENOSPC`` and deleted to give space back: a
  real full file system (the WAL, its index and the checkpoints all meet it);
- ``pages``: the test-only hook ``RDYN_FAULT_DISK_FULL`` (``app/study/faults.py``): while its
  file exists the server's transactions may not grow the database (``PRAGMA max_page_count``).

At the end every participant finishes their session (space is back), the server stops, and
the database (read with ``sqlite3``) must hold every acknowledged answer exactly once with its
choice, every acknowledged rating, every acknowledged join; a participant who did not reach
the end within ``--finish-seconds`` is stuck. ``PRAGMA integrity_check`` must say ok, and the
storage 503s the participants saw must equal what the monitoring page counted and, once space
was back, the server errors stored. Exits 1 if any of that fails.

    sudo-less root in a container:  python scripts/disk_full_loop.py --episodes 20
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_load import stop_server  # noqa: E402  (scripts/, beside this one)

from app.driving.querydb import build_query_database  # noqa: E402
from app.web.errors import STORAGE_MESSAGE  # noqa: E402

SLUG = "full"
TOKEN = "disk-full-loop-admin-token"
STORAGE_PREFIX = STORAGE_MESSAGE.split("(")[0]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--participants", type=int, default=6)
    p.add_argument("--mode", choices=("auto", "tmpfs", "pages"), default="auto")
    p.add_argument("--size", type=int, default=128, help="tmpfs size (MB)")
    p.add_argument("--between", type=float, default=4.0, help="seconds of free disk between")
    p.add_argument("--full-max", type=float, default=20.0, help="most seconds to wait for a 503")
    p.add_argument("--hold", type=float, default=1.0, help="seconds full after the first 503")
    p.add_argument("--queries", type=int, default=3)
    p.add_argument("--ratings", type=int, default=1)
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--pause", type=float, nargs=2, default=(0.1, 0.4), help="think time (s)")
    p.add_argument("--finish-seconds", type=float, default=180.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", action="store_true", help="keep the work folder (logs, database)")
    return p.parse_args(argv)


# ---------------------------------------------------------------- the disk


class Disk:
    """Fill and free the database's disk: a file on a tmpfs, or the test-only page limit."""

    def __init__(self, mode: str, folder: Path, size_mb: int) -> None:
        self.mode, self.folder = mode, folder
        self.flag = folder.parent / "disk-full.flag"
        self.filler = folder / "filler"
        if mode != "pages":
            folder.mkdir(parents=True, exist_ok=True)
            cmd = ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(folder)]
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                if mode == "tmpfs":
                    raise SystemExit(f"cannot mount a tmpfs: {done.stderr.strip()}")
                print(f"no tmpfs ({done.stderr.strip()}): using --mode pages")
                self.mode = "pages"
            else:
                self.mode = "tmpfs"
        folder.mkdir(parents=True, exist_ok=True)

    def server_env(self) -> dict[str, str]:
        return {"RDYN_FAULT_DISK_FULL": str(self.flag)} if self.mode == "pages" else {}

    def fill(self) -> None:
        if self.mode == "pages":
            self.flag.touch()
            return
        fd = os.open(self.filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        try:
            for chunk in (1 << 20, 1 << 12, 1 << 9):  # unbuffered: every byte that fits
                try:
                    while True:
                        os.write(fd, b"\0" * chunk)
                except OSError:
                    continue
        finally:
            os.close(fd)

    def free(self) -> None:
        (self.flag if self.mode == "pages" else self.filler).unlink(missing_ok=True)

    def close(self) -> None:
        self.free()
        if self.mode == "tmpfs":
            subprocess.run(["umount", str(self.folder)], check=False)


# ---------------------------------------------------------------- the participants


@dataclass
class Ledger:
    """What the server acknowledged and refused, shared by the participant threads."""

    answers: dict = field(default_factory=dict)  # (pid, query, subquery) -> choice
    ratings: dict = field(default_factory=dict)  # (pid, item) -> number of clips rated
    joined: set = field(default_factory=set)
    done: set = field(default_factory=set)
    statuses: Counter = field(default_factory=Counter)
    storage_503: int = 0
    last_storage_503: float = 0.0
    last_ok_write: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def saw(self, response: httpx.Response | None, write: bool) -> None:
        with self.lock:
            if response is None:
                self.statuses["transport error"] += 1
                return
            status = response.status_code
            storage = status == 503 and response.json().get("detail", "").startswith(STORAGE_PREFIX)
            self.statuses[f"{status}{' storage' if storage else ''}"] += 1
            if storage:
                self.storage_503 += 1
                self.last_storage_503 = time.monotonic()
            elif write and status < 300:
                self.last_ok_write = time.monotonic()


class Participant(threading.Thread):
    """Sessions one after another until told to finish; every refused request resent."""

    def __init__(self, i: int, base: str, ledger: Ledger, args: argparse.Namespace) -> None:
        super().__init__(name=f"participant-{i}", daemon=True)
        self.rng = random.Random(args.seed * 1000 + i)
        self.client = httpx.Client(base_url=f"{base}/api/v1", timeout=60)
        self.ledger, self.args = ledger, args
        self.finishing = threading.Event()
        self.headers: dict[str, str] = {}
        self.pid = ""
        self.unfinished: str | None = None  # a session that did not reach the end

    def request(self, method: str, path: str, body: dict | None = None) -> dict:
        """The JSON answer, resending after 503s and dropped connections (as the page does)."""
        deadline = time.monotonic() + self.args.finish_seconds + 120
        while time.monotonic() < deadline:
            try:
                response = self.client.request(method, path, json=body, headers=self.headers)
            except httpx.HTTPError:
                response = None
            self.ledger.saw(response, method == "POST")
            if response is not None and response.status_code < 300:
                return response.json()
            if response is not None and response.status_code not in (502, 503, 504):
                raise RuntimeError(f"{method} {path}: {response.status_code} {response.text}")
            time.sleep(0.3)
        raise RuntimeError(f"{method} {path}: still refused after {deadline:.0f} s")

    def run(self) -> None:
        try:
            while not self.finishing.is_set():
                self.session()
        except Exception as exc:  # noqa: BLE001 - reported as a stuck participant
            self.unfinished = f"{self.pid}: {exc}"

    def session(self) -> None:
        self.headers = {}
        self.client.cookies.clear()  # a new participant, not the resumed cookie's
        joined = self.request("POST", f"/studies/{SLUG}/participants", {"params": {}})
        self.pid, self.headers = (
            joined["participant_id"],
            {"authorization": f"Bearer {joined['token']}"},
        )
        with self.ledger.lock:
            self.ledger.joined.add(self.pid)
        self.unfinished = self.pid
        state = self.request("GET", "/participant/state")
        for _ in range(200):
            if state["phase"] == "done":
                with self.ledger.lock:
                    self.ledger.done.add(self.pid)
                self.unfinished = None
                return
            time.sleep(self.rng.uniform(*self.args.pause))
            state = self.step(state)
        raise RuntimeError("200 steps and not done")

    def step(self, state: dict) -> dict:
        step = state["step"]
        kind = step["kind"]
        if kind == "preparing":
            return self.request("GET", "/participant/state")
        if kind == "consent":
            return self.request("POST", "/participant/consent", {"agree": True})
        if kind == "instructions":
            return self.request("POST", "/participant/advance", {})
        if kind == "practice":
            return self.request("POST", "/participant/advance", {"choice": "A", "rt_ms": 900})
        if kind == "subquery":
            key = (self.pid, step["query_index"], step["subquery"])
            choice = self.rng.choice("AB")
            body = {"query_index": key[1], "subquery": key[2], "choice": choice, "rt_ms": 1500}
            state = self.request("POST", "/participant/answers", body)
            with self.ledger.lock:
                self.ledger.answers[key] = choice
            return state
        if kind == "rating":
            ratings = {clip["id"]: self.rng.randint(1, 7) for clip in step["clips"]}
            body = {"item_index": step["item_index"], "ratings": ratings, "rt_ms": 5000}
            state = self.request("POST", "/participant/ratings", body)
            with self.ledger.lock:
                self.ledger.ratings[(self.pid, step["item_index"])] = len(ratings)
            return state
        raise RuntimeError(f"no action for step {step}")


# ---------------------------------------------------------------- the server


def run(cmd: list[str], env: dict[str, str]) -> None:
    subprocess.run(cmd, env=env, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def rdyn(*args: str) -> list[str]:
    return [sys.executable, "-m", "app.cli", *args]


def start_server(env: dict[str, str], log: Path) -> tuple[subprocess.Popen, str]:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with log.open("wb") as out:
        server = subprocess.Popen(
            rdyn("serve", "--host", "127.0.0.1", "--port", str(port)),
            env=env,
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SystemExit(f"the server exited ({server.returncode}); see {log}")
        try:
            if httpx.get(f"{base}/api/v1/studies/{SLUG}", timeout=2).status_code == 200:
                return server, base
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise SystemExit("the server did not start")


# ---------------------------------------------------------------- the run


def episode(disk: Disk, ledger: Ledger, args: argparse.Namespace) -> dict:
    """Fill the disk until a write is refused for lack of space, hold, free it; the figures."""
    before = ledger.storage_503
    t0 = time.monotonic()
    disk.fill()
    while ledger.storage_503 == before and time.monotonic() - t0 < args.full_max:
        time.sleep(0.05)
    first = time.monotonic() - t0 if ledger.storage_503 > before else None
    time.sleep(args.hold)
    freed = time.monotonic()
    disk.free()
    while ledger.last_ok_write < freed and time.monotonic() - freed < args.full_max:
        time.sleep(0.05)
    back = ledger.last_ok_write - freed if ledger.last_ok_write >= freed else None
    return {"refused": ledger.storage_503 - before, "first_503_s": first, "write_ok_after_s": back}


def check(db: Path, ledger: Ledger) -> dict[str, int]:
    """The database against what was acknowledged (read with sqlite3, the server stopped)."""
    conn = sqlite3.connect(db)
    try:
        rows = conn.execute(
            "SELECT participant_id, query_index, subquery, choice FROM shown_subqueries"
            " WHERE choice IS NOT NULL"
        ).fetchall()
        rated = dict(
            conn.execute(
                "SELECT i.participant_id || ':' || i.item_index, count(r.id) FROM rating_items i"
                " JOIN ratings r ON r.item_id = i.id GROUP BY i.id"
            ).fetchall()
        )
        people = {r[0] for r in conn.execute("SELECT id FROM participants").fetchall()}
        integrity = conn.execute("PRAGMA integrity_check").fetchall()
        foreign = conn.execute("PRAGMA foreign_key_check").fetchall()
        errors = conn.execute("SELECT count(*) FROM server_errors WHERE status = 503").fetchone()
    finally:
        conn.close()
    stored = Counter((p, q, s) for p, q, s, _ in rows)
    choice = {(p, q, s): c for p, q, s, c in rows}
    return {
        "answers acknowledged": len(ledger.answers),
        "answers lost": sum(1 for k in ledger.answers if stored[k] == 0),
        "answers stored twice": sum(1 for n in stored.values() if n > 1),
        "answers with another choice": sum(
            1 for k, c in ledger.answers.items() if choice.get(k, c) != c
        ),
        "ratings acknowledged": len(ledger.ratings),
        "ratings lost": sum(
            1 for (p, i), n in ledger.ratings.items() if rated.get(f"{p}:{i}", 0) != n
        ),
        "joins acknowledged": len(ledger.joined),
        "joins lost": len(ledger.joined - people),
        "participants stored, not acknowledged": len(people - ledger.joined),
        "integrity not ok": int(integrity != [("ok",)]) + len(foreign),
        "server errors stored (503)": int(errors[0]),
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="rdyn-disk-full-"))
    disk = Disk(args.mode, work / "disk", args.size)
    try:
        return loop(args, work, disk)
    finally:
        disk.close()
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


def monitoring_errors(base: str) -> dict:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    url = f"{base}/api/v1/admin/studies/{SLUG}/monitoring"
    return httpx.get(url, headers=headers, timeout=60).json()["errors"]


def loop(args: argparse.Namespace, work: Path, disk: Disk) -> int:
    db = disk.folder / "rdyn.sqlite3"
    query_db = work / "q300.npz"
    build_query_database(300, 2, 0).save(query_db)
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        DATABASE_URL=f"sqlite:///{db}",
        RDYN_ENVIRONMENT="test",
        RDYN_SECRET_KEY="not-a-placeholder",
        RDYN_ADMIN_TOKEN=TOKEN,
        RDYN_SELECTION_WORKERS="1",
        RDYN_LEARNING_WORKERS="1",
        RDYN_STEP_DEADLINE="0",
        **disk.server_env(),
    )
    run(rdyn("db", "upgrade"), env)
    demo = ["demo", "--slug", SLUG, "--queries", str(args.queries), "--ratings"]
    demo += [str(args.ratings), "--samples", str(args.samples), "--query-db", str(query_db)]
    run(rdyn(*demo), env)
    server, base = start_server(env, work / "server.log")
    ledger = Ledger()
    people = [Participant(i, base, ledger, args) for i in range(args.participants)]
    print(f"disk: {disk.mode}; {args.participants} participants; work folder {work}", flush=True)
    episodes = []
    try:
        for person in people:
            person.start()
        for k in range(args.episodes):
            time.sleep(args.between)
            episodes.append(episode(disk, ledger, args))
            print(f"episode {k + 1}: {json.dumps(episodes[-1])}", flush=True)
        for person in people:
            person.finishing.set()
        for person in people:
            person.join(timeout=args.finish_seconds)
        stuck = [p.unfinished or p.name for p in people if p.is_alive() or p.unfinished]
        errors = monitoring_errors(base)
        deadline = time.monotonic() + 60  # the heartbeat stores the waiting errors
        while errors["this_process"]["waiting"] and time.monotonic() < deadline:
            time.sleep(1)
            errors = monitoring_errors(base)
    finally:
        stop_server(server)
    figures = check(db, ledger)
    figures["stuck participants"] = len(stuck)
    figures["sessions finished"] = len(ledger.done)
    figures["storage 503 seen"] = ledger.storage_503
    figures["storage 503 counted by the server"] = errors["this_process"]["storage_failures"]
    report(episodes, ledger, figures, stuck)
    refused = [e for e in episodes if e["refused"]]
    bad = [
        figures["answers lost"],
        figures["answers stored twice"],
        figures["answers with another choice"],
        figures["ratings lost"],
        figures["joins lost"],
        figures["integrity not ok"],
        figures["stuck participants"],
        len(episodes) - len(refused),
        figures["storage 503 seen"] != figures["storage 503 counted by the server"],
        figures["server errors stored (503)"] != figures["storage 503 counted by the server"],
    ]
    print("FAILED" if any(bad) else "OK: nothing acknowledged lost, nobody stuck")
    return 1 if any(bad) else 0


def report(episodes: list[dict], ledger: Ledger, figures: dict, stuck: list[str]) -> None:
    refused = [e for e in episodes if e["refused"]]
    firsts = sorted(e["first_503_s"] for e in refused)
    backs = sorted(e["write_ok_after_s"] for e in episodes if e["write_ok_after_s"] is not None)
    print(f"episodes: {len(episodes)}, with a write refused for lack of space: {len(refused)}")
    if firsts:
        print(f"first 503 after filling: median {firsts[len(firsts) // 2]:.2f} s")
    if backs:
        print(f"a write stored after freeing: median {backs[len(backs) // 2]:.2f} s")
    print("responses:", dict(sorted(ledger.statuses.items())))
    for name, value in figures.items():
        print(f"{name}: {value}")
    if stuck:
        print("stuck:", stuck)


if __name__ == "__main__":
    sys.exit(main())
