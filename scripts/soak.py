"""Soak run (not a test): ``--participants`` participants at a human pace for ``--duration`` s.

The participants of scripts/bench_load.py (same flow, pauses, ratings, resends and checks),
kept at ``--participants`` concurrent sessions for the whole ``--duration``: when one finishes
its session (or gives up), a new participant joins ``--join-seconds`` later at most. Every
``--sample-seconds`` the server's process tree (uvicorn and its learning/planner workers, read
from /proc) is sampled: total and main-process RSS, open file descriptors, processes, threads,
CPU, the machine's CPU and load average (the machine may be shared: what else ran).

Writes to ``--out``: samples.csv (one row per sample), processes.csv (RSS, FDs and threads of
each process of the tree per sample), windows.csv (p50/p95/p99 of answer POSTs, rating POSTs
and state GETs per ``--window-seconds``, with the window's median RSS and FDs), soak.png (RSS
and FDs over time with the windows' p95), summary.txt (printed) and summary.json. After the
server is stopped, every PID its tree ever had must be gone. The exit status is 1 when an
acknowledged answer is missing or duplicated, or a process is left.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import itertools
import json
import os
import secrets
import signal
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_load import (  # noqa: E402
    Tally,
    build_parser,
    check_answers,
    ensure_query_db,
    free_port,
    latency_rows,
    participant,
    prepare_study,
    start_server,
    stop_server,
    wait_ready,
)

KINDS = ("answer", "rating", "state")
PAGE = os.sysconf("SC_PAGE_SIZE")
TICKS = os.sysconf("SC_CLK_TCK")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = build_parser(__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=3600.0, help="seconds of driving")
    p.add_argument("--out", type=Path, required=True, help="folder for the CSVs, plot, summary")
    p.add_argument("--sample-seconds", type=float, default=10.0, help="process tree sampling")
    p.add_argument("--window-seconds", type=float, default=600.0, help="latency windows")
    p.add_argument(
        "--warmup-seconds", type=float, default=600.0, help="RSS growth is measured after this"
    )
    p.add_argument(
        "--join-seconds", type=float, default=10.0, help="a new participant joins within this"
    )
    p.add_argument(
        "--priority",
        type=int,
        metavar="NICE",
        help="the autogroup nice of the server and the load generator (-20..19; below 0 as "
        "root): on a shared machine, so that the latencies are the server's",
    )
    p.set_defaults(participants=50, queries=40, ratings=2)
    args = p.parse_args(argv)
    for name in ("duration", "sample_seconds", "window_seconds", "join_seconds"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be positive")
    if args.priority is not None and not -20 <= args.priority <= 19:
        p.error("--priority must be from -20 to 19")
    if not 0 <= args.warmup_seconds < args.duration:
        p.error("--warmup-seconds must be at least 0 and less than --duration")
    if args.participants < 1:
        p.error("--participants must be at least 1")
    args.max_seconds = args.duration
    return args


# ---------------------------------------------------------------- the process tree


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (field 3 is index 0), or None."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def tree(root: int) -> dict[int, list[str]]:
    """``root`` and its descendants: pid -> stat fields (one pass over /proc)."""
    stats, kids = {}, {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (fields := _stat(int(entry))) is not None:
            stats[int(entry)] = fields
            kids.setdefault(int(fields[1]), []).append(int(entry))
    out, todo = {}, [root]
    while todo:
        pid = todo.pop()
        if pid in stats:
            out[pid] = stats[pid]
            todo += kids.get(pid, [])
    return out


def _fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


def _machine_ticks() -> tuple[int, int]:
    """(busy, total) jiffies of all cores since boot."""
    values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = values[3] + values[4]  # idle + iowait
    return sum(values) - idle, sum(values)


class Sampler:
    """Samples of the tree of ``root``, each appended to ``live`` (a CSV) as it is taken;
    remembers every (pid, start time) it saw."""

    def __init__(self, root: int, live: Path) -> None:
        self.root, self.live = root, live
        self.rows: list[dict] = []
        self.per_process: list[dict] = []  # one row per process and sample: which one grows
        self.seen: dict[tuple[int, str], str] = {}  # (pid, start time) -> command line
        self.start()

    def start(self) -> None:
        """Time 0 of the samples; the CPU so far, so the first sample's CPU is of its interval."""
        self.t0 = time.monotonic()
        self._cpu = {
            (pid, f[19]): (int(f[11]) + int(f[12])) / TICKS for pid, f in self.see().items()
        }
        self._last = (self.t0, time.process_time(), _machine_ticks())

    def see(self) -> dict[int, list[str]]:
        """The tree now; its processes are remembered (to be checked for after stop)."""
        procs = tree(self.root)
        for pid, fields in procs.items():
            if (key := (pid, fields[19])) not in self.seen:
                try:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
                    self.seen[key] = cmd.decode(errors="replace").strip()[:200]
                except OSError:
                    self.seen[key] = "?"
        return procs

    def sample(self, tally: Tally, sessions: int) -> dict:
        procs = self.see()
        now, own, machine = time.monotonic(), time.process_time(), _machine_ticks()
        cpu, rss, fds, threads = {}, 0, 0, 0
        for pid, fields in procs.items():
            key = (pid, fields[19])
            cpu[key] = (int(fields[11]) + int(fields[12])) / TICKS
            rss += int(fields[21]) * PAGE
            fds += (n_fds := _fds(pid))
            self.per_process.append(
                {
                    "t_s": round(now - self.t0, 1),
                    "pid": pid,
                    "rss_mb": round(int(fields[21]) * PAGE / 2**20, 2),
                    "fds": n_fds,
                    "threads": int(fields[17]),
                    "command": self.seen[key][:80],
                }
            )
            threads += int(fields[17])
        main = procs.get(self.root)
        wall = max(now - self._last[0], 1e-9)
        tree_cpu = sum(c - self._cpu.get(k, 0.0) for k, c in cpu.items())
        busy, total = machine[0] - self._last[2][0], machine[1] - self._last[2][1]
        row = {
            "t_s": round(now - self.t0, 1),
            "rss_mb": round(rss / 2**20, 2),
            "rss_main_mb": round(int(main[21]) * PAGE / 2**20, 2) if main else 0.0,
            "fds": fds,
            "fds_main": _fds(self.root) if main else 0,
            "processes": len(procs),
            "threads": threads,
            # % of one core since the previous sample (none at the first, too short an interval)
            "tree_cpu_pct": round(100 * tree_cpu / wall, 1) if wall > 1 else "",
            "generator_cpu_pct": round(100 * (own - self._last[1]) / wall, 1) if wall > 1 else "",
            "machine_cpu_pct": (
                round(100 * (os.cpu_count() or 1) * busy / max(total, 1), 1) if wall > 1 else ""
            ),
            "load1": round(os.getloadavg()[0], 2),
            "answers_acknowledged": len(tally.acknowledged),
            "sessions_started": sessions,
        }
        self._cpu, self._last = cpu, (now, own, machine)
        self.rows.append(row)
        with self.live.open("a", newline="") as fh:  # readable while the soak runs
            writer = csv.DictWriter(fh, fieldnames=list(row))
            if len(self.rows) == 1:
                writer.writeheader()
            writer.writerow(row)
        return row

    def left(self, timeout: float = 30.0) -> list[str]:
        """The processes seen that still exist (zombies included) after ``timeout`` s at most."""
        deadline = time.monotonic() + timeout
        while True:
            alive = [
                f"{pid} {cmd}"
                for (pid, start), cmd in self.seen.items()
                if (fields := _stat(pid)) is not None and fields[19] == start
            ]
            if not alive or time.monotonic() > deadline:
                return alive
            time.sleep(0.5)


# ---------------------------------------------------------------- the participants


def interrupt_on_sigterm() -> None:
    """SIGTERM and SIGINT (ignored in a background job) raise KeyboardInterrupt: cleanup runs."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)


async def drive(base: str, args: argparse.Namespace, sampler: Sampler) -> tuple[Tally, dict]:
    """Keep ``args.participants`` sessions going for ``args.duration`` s, sampling the server.

    SIGTERM or SIGINT stops the participants early; the run is then reported as it went."""
    tally, counter = Tally(), itertools.count()
    started: dict = {"sessions": 0, "stopped by": None}
    joining = argparse.Namespace(**{**vars(args), "ramp_seconds": args.join_seconds})
    limits = httpx.Limits(max_connections=args.participants + 10)
    async with httpx.AsyncClient(
        base_url=f"{base}/api/v1", limits=limits, timeout=httpx.Timeout(60.0)
    ) as client:
        sampler.start()
        t0 = sampler.t0
        deadline = t0 + args.duration

        async def slot() -> None:
            first = True
            while time.monotonic() < deadline:
                started["sessions"] += 1
                await participant(
                    next(counter), client, args if first else joining, tally, deadline
                )
                first = False

        async def sample() -> None:
            while True:
                sampler.sample(tally, started["sessions"])
                await asyncio.sleep(args.sample_seconds)

        sampling = asyncio.create_task(sample())
        slots = [asyncio.create_task(slot()) for _ in range(args.participants)]

        def stop(signum: int) -> None:
            started["stopped by"] = signal.Signals(signum).name
            for task in slots:
                task.cancel()

        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, stop, signum)
        for result in await asyncio.gather(*slots, return_exceptions=True):
            if isinstance(result, Exception):  # a bug, not a stop (CancelledError is not one)
                raise result
        sampling.cancel()
        sampler.sample(tally, started["sessions"])
    return tally, {**started, "wall": time.monotonic() - t0}


# ---------------------------------------------------------------- windows, plot, summary


def windows(tally: Tally, sampler: Sampler, args: argparse.Namespace, driven: float) -> list[dict]:
    """Latency percentiles and the tree's median RSS/FDs per window of ``--window-seconds``
    over the ``driven`` seconds (``--duration``, unless stopped early)."""
    width, driven = args.window_seconds, min(driven, args.duration)
    count = max(1, int(np.ceil(driven / width - 1e-6)))
    rows = []
    for w in range(count):
        lo, hi = w * width, min((w + 1) * width, driven)
        row: dict = {"window": w, "start_min": round(lo / 60, 2), "end_min": round(hi / 60, 2)}
        for kind in KINDS:
            stamps = np.asarray(tally.stamps.get(kind, [])) - sampler.t0
            values = np.asarray(getattr(tally, f"{kind}_ms"))
            inside = values[(stamps >= lo) & ((stamps < hi) | (w == count - 1))]
            row[f"{kind}_n"] = len(inside)
            for q in (50, 95, 99):
                row[f"{kind}_p{q}_ms"] = (
                    round(float(np.percentile(inside, q)), 1) if len(inside) else ""
                )
        samples = [
            s for s in sampler.rows if lo <= s["t_s"] < hi or (w == count - 1 and s["t_s"] >= hi)
        ]
        for name in ("rss_mb", "fds", "processes", "load1"):
            row[f"{name}_median"] = float(np.median([s[name] for s in samples])) if samples else ""
        rows.append(row)
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def plot(path: Path, samples: list[dict], rows: list[dict], args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [s["t_s"] / 60 for s in samples]
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True, dpi=80)
    axes[0].plot(t, [s["rss_mb"] for s in samples], label="server tree")
    axes[0].plot(t, [s["rss_main_mb"] for s in samples], label="uvicorn process")
    axes[0].set_ylabel("RSS (MiB)")
    axes[0].set_ylim(bottom=0)
    axes[1].plot(t, [s["fds"] for s in samples], label="open FDs (tree)")
    axes[1].plot(t, [s["processes"] for s in samples], label="processes")
    axes[1].set_ylabel("count")
    axes[1].set_ylim(bottom=0)
    for kind in KINDS:
        edges = [r["start_min"] for r in rows] + [rows[-1]["end_min"]]
        p95 = [r[f"{kind}_p95_ms"] or np.nan for r in rows]
        axes[2].stairs(p95, edges, label=f"{kind} p95", baseline=None)
    axes[2].set_ylabel("p95 per window (ms)")
    axes[2].set_yscale("log")
    axes[2].set_xlabel("minutes")
    for ax in axes:
        ax.axvline(args.warmup_seconds / 60, color="grey", lw=0.8, ls=":")
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"soak: {args.participants} participants, {rows[-1]['end_min']:g} min, "
        f"{args.workers} worker(s)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summarize(args, tally: Tally, sampler: Sampler, run: dict, checks: dict, left: list) -> dict:
    after = [s for s in sampler.rows if s["t_s"] >= args.warmup_seconds] or sampler.rows
    n = max(1, min(6, len(after) // 3))  # medians of the first and last few samples
    base = float(np.median([s["rss_mb"] for s in after[:n]]))
    end = float(np.median([s["rss_mb"] for s in after[-n:]]))
    fds = [s["fds"] for s in after]
    exactly_once = checks["missing"] == checks["stored more than once"] == 0
    exactly_once = exactly_once and checks["choice differs"] == 0
    exactly_once = exactly_once and checks["rated items stored"] >= tally.rated
    return {
        "command": " ".join(sys.argv),
        "participants": args.participants,
        "duration_s": args.duration,
        "driven_s": round(run["wall"], 1),
        "stopped_early_by": run["stopped by"],
        "tree_cpu_pct_median": float(
            np.median([s["tree_cpu_pct"] for s in sampler.rows if s["tree_cpu_pct"] != ""] or [0])
        ),
        "sessions_started": run["sessions"],
        "reached_end_of_learning": tally.finished,
        "rating_items_answered": tally.rated,
        "errors": dict(sorted(tally.errors.items())),
        "resends": tally.retries,
        "samples": len(sampler.rows),
        "rss_mb_after_warmup": round(base, 1),
        "rss_mb_end": round(end, 1),
        "rss_mb_max_after_warmup": max(s["rss_mb"] for s in after),
        "rss_growth_pct": round(100 * (end / base - 1), 1) if base else None,
        "fds_after_warmup": fds[0],
        "fds_min_max_after_warmup": [min(fds), max(fds)],
        "fds_end": fds[-1],
        "processes_min_max": [
            min(s["processes"] for s in sampler.rows),
            max(s["processes"] for s in sampler.rows),
        ],
        "processes_seen": len(sampler.seen),
        "processes_left": left,
        "load1_median": float(np.median([s["load1"] for s in sampler.rows])),
        "checks": checks,
        "exactly_once": exactly_once,
    }


def summary_text(summary: dict, tally: Tally, rows: list[dict]) -> str:
    s = summary
    lines = [
        f"soak: {s['participants']} participants for {s['driven_s']:.0f} s, "
        f"{s['sessions_started']} sessions started, {s['reached_end_of_learning']} reached the "
        f"end of learning, {s['rating_items_answered']} rating items answered"
        + (f" (stopped early by {s['stopped_early_by']})" if s["stopped_early_by"] else ""),
        *latency_rows(tally),
        "errors by status: "
        + (", ".join(f"{k}: {v}" for k, v in s["errors"].items()) or "none")
        + f" (resends: {s['resends']})",
        f"RSS of the server tree: {s['rss_mb_after_warmup']} MiB after warm-up, "
        f"{s['rss_mb_end']} MiB at the end ({s['rss_growth_pct']:+.1f} %), "
        f"max {s['rss_mb_max_after_warmup']} MiB",
        f"open FDs: {s['fds_after_warmup']} after warm-up, {s['fds_end']} at the end, "
        f"min/max {s['fds_min_max_after_warmup']}; processes min/max {s['processes_min_max']}",
        f"machine load average (1 min), median of the samples: {s['load1_median']:.2f}; "
        f"server tree CPU, median: {s['tree_cpu_pct_median']:.0f} % of one core",
        "per window: minutes, answer/rating/state p50/p95/p99 ms (n), RSS MiB, FDs",
    ]
    for r in rows:
        parts = [f"{r['start_min']:g}-{r['end_min']:g}"]
        for kind in KINDS:
            ps = "/".join(f"{r[f'{kind}_p{q}_ms'] or 0:.0f}" for q in (50, 95, 99))
            parts.append(f"{kind} {ps} ({r[f'{kind}_n']})")
        parts.append(f"RSS {r['rss_mb_median']} FDs {r['fds_median']}")
        lines.append("  ".join(parts))
    lines.append("answers: " + ", ".join(f"{k} {v}" for k, v in s["checks"].items()))
    lines.append(
        "every acknowledged answer stored exactly once: " + ("yes" if s["exactly_once"] else "NO")
    )
    left = s["processes_left"]
    lines.append(
        f"processes of the server left after stop: {len(left)} of {s['processes_seen']} seen"
        + "".join(f"\n  {p}" for p in left)
    )
    return "\n".join(lines)


def give_priority(pids: tuple[int, ...], nice: int) -> None:
    """Set the scheduler autogroup of each PID (its session: the server and the processes it
    starts) to ``nice``. With autogroups (Linux's default) a process's nice value only ranks it
    within its own session, so on a machine shared with other sessions (test runs, builds) only
    the autogroup's nice keeps the server from queueing behind them; below 0 needs root. The
    load generator's session is the one it was started in: start it with ``setsid``."""
    for pid in pids:
        Path(f"/proc/{pid}/autogroup").write_text(f"{nice}\n")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.slug = f"soak-{secrets.token_hex(3)}"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "samples.csv").unlink(missing_ok=True)
    interrupt_on_sigterm()
    ensure_query_db(args.query_db)
    with tempfile.TemporaryDirectory(prefix="rdyn-soak-") as tmp:
        url = args.database_url or f"sqlite:///{tmp}/soak.sqlite3"
        env = prepare_study(args, url)
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        log = args.out / "server.log"
        server = start_server(env, port, args.workers, log)
        if args.priority is not None:
            give_priority((os.getpid(), server.pid), args.priority)
        sampler = Sampler(server.pid, args.out / "samples.csv")
        try:
            wait_ready(base, args.slug, server)
            tally, run = asyncio.run(drive(base, args, sampler))
            interrupt_on_sigterm()  # asyncio.run took its handlers back
        except BaseException:
            sys.stderr.write(log.read_text(errors="replace")[-4000:])
            raise
        finally:
            sampler.see()  # the tree as it is when stopped, whatever happened before
            stop_server(server)
            left = sampler.left()
            if left:
                sys.stderr.write("server processes left after stop:\n  " + "\n  ".join(left))
        checks = check_answers(url, args.slug, tally.acknowledged)
    rows = windows(tally, sampler, args, run["wall"])
    write_csv(args.out / "processes.csv", sampler.per_process)
    write_csv(args.out / "windows.csv", rows)
    plot(args.out / "soak.png", sampler.rows, rows, args)
    summary = summarize(args, tally, sampler, run, checks, left)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    text = summary_text(summary, tally, rows)
    (args.out / "summary.txt").write_text(text + "\n")
    print(text)
    return 0 if summary["exactly_once"] and not left else 1


if __name__ == "__main__":
    sys.exit(main())
