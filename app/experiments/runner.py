"""The truths of ``rdyn simulate``: one function runs one truth, a store keeps every finished
truth in ``OUT/truths/`` as it finishes (so a run resumes and Ctrl-C loses only the truths
under way), and three executors run the unfinished ones: in this process (``--workers 1``), in
N processes (``--workers N``) or on a Dask distributed cluster (``--scheduler ADDRESS``). All
three call :func:`run_one` and hand its :class:`TruthResult` to the same store, so their
per-truth results are identical (each truth is seeded by its index,
:func:`app.core.experiment.truth_seed`).
"""

from __future__ import annotations

import csv
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from app.core.experiment import ExperimentConfig, run_truth, truth_seed
from app.core.model import Array, ModelSpec
from app.core.parallel import exit_with_parent
from app.core.samplers import Posterior
from app.core.users import mode_one_likelihood

# Options that change how fast a run goes or where it writes, not its results.
NOT_RESULTS = frozenset(
    {"workers", "threads", "quiet", "scheduler", "scheduler_timeout", "out", "fresh"}
    | {"func", "command"}  # the argument parser's own
)
TMP = ".rdyn-tmp-"  # prefix of files being written (removed if a run died writing them)


@dataclass(frozen=True)
class Job:
    """What a worker needs besides the world's features: the model and the experiment."""

    spec: ModelSpec
    config: ExperimentConfig


@dataclass
class TruthResult:
    """One truth's rows (as results.csv holds them) and its last posterior."""

    index: int
    rows: list[dict]
    samples: Array
    weights: Array
    asked: list[int]


def run_one(
    features: Array,
    job: Job,
    index: int,
    truth: Array,
    progress: Callable[[int, int, dict], None] | None = None,
) -> TruthResult:
    """Run truth ``index`` (seeded by its index) through the experiment; k = 2 rows also hold
    the truth's mean p(m = M1) over the database's trajectories (``truth_p_mode1``)."""
    spec, config = job.spec, job.config
    rng = np.random.default_rng(truth_seed(config.seed, index))
    final: list[tuple[Posterior, list[int]]] = []
    rows = run_truth(
        features,
        truth,
        spec,
        config,
        rng,
        truth_index=index,
        progress=progress,
        finished=lambda _i, posterior, asked: final.append((posterior, asked)),
    )
    if spec.modes == 2:
        trajectories = features[:, : 2**spec.subqueries - 1].reshape(-1, spec.features)
        p_mode1 = mode_one_likelihood(truth, spec, trajectories)
        for row in rows:
            row["truth_p_mode1"] = p_mode1
    posterior, asked = final[0]
    return TruthResult(index, rows, posterior.samples, posterior.weights, list(asked))


# ---------------------------------------------------------------------------- the store


def fingerprint(args: object, world: dict) -> dict:
    """Everything that determines a run's results: every option of ``rdyn simulate`` but
    those in :data:`NOT_RESULTS`, plus ``world`` (the database's description with its
    checksum, the ground truths' hash)."""
    options = {
        key: str(value) if isinstance(value, Path) else value
        for key, value in sorted(vars(args).items())
        if key not in NOT_RESULTS and not callable(value)
    }
    return {"options": options, **world}


def truths_digest(truths: list[Array]) -> str:
    """A hash of the ground truths (a --truths-file's contents are part of the results)."""
    digest = hashlib.sha256()
    for truth in truths:
        digest.update(np.ascontiguousarray(truth, dtype=np.float64).tobytes())
    return digest.hexdigest()[:16]


def _differences(old: dict, new: dict) -> list[str]:
    out = []
    for key in sorted(set(old.get("options", {})) | set(new["options"])):
        was, now = old.get("options", {}).get(key), new["options"].get(key)
        if was != now:
            out.append(f"--{key.replace('_', '-')} {was} (now {now})")
    for key in sorted((set(old) | set(new)) - {"options"}):
        if old.get(key) != new.get(key):
            out.append(f"{key} {old.get(key)} (now {new.get(key)})")
    return out


class TruthStore:
    """Finished truths in ``OUT/truths/``: ``truth-0007.npz`` (the last posterior) and
    ``truth-0007.csv`` (the rows), each written to a temporary file and renamed, the CSV last
    (a truth is finished once both exist), beside ``config.json``, the run's fingerprint."""

    def __init__(self, out: Path, total: int) -> None:
        self.folder = Path(out) / "truths"
        self.total = total

    def check(self, finger: dict, fresh: bool) -> None:
        """Refuse (SystemExit, nothing changed) finished truths of a run with other options,
        unless ``fresh``."""
        saved = self.folder / "config.json"
        if fresh or not saved.exists():
            return
        try:
            old = json.loads(saved.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SystemExit(f"cannot read {saved}: {exc}; --fresh discards it") from exc
        differ = _differences(old, json.loads(json.dumps(finger)))
        if differ:
            raise SystemExit(
                f"{self.folder} holds {len(self.finished())} finished truths of a run with other "
                f"options: {'; '.join(differ)}. Run with those options to finish it, --fresh to "
                "discard them, or another --out"
            )

    def open(self, finger: dict, fresh: bool) -> list[int]:
        """Check (see :meth:`check`), discard the old truths if ``fresh``, write the
        fingerprint; the indices of the truths finished already."""
        self.check(finger, fresh)
        if fresh and self.folder.exists():
            shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        for folder in (self.folder, self.folder.parent):
            for stale in folder.glob(TMP + "*"):
                stale.unlink()
        write_atomic(self.folder / "config.json", lambda p: p.write_text(json.dumps(finger)))
        return self.finished()

    def _path(self, index: int, ext: str) -> Path:
        return self.folder / f"truth-{index:04d}.{ext}"

    def finished(self) -> list[int]:
        """Indices of the finished truths, in order."""
        return [
            i
            for i in range(self.total)
            if self._path(i, "csv").exists() and self._path(i, "npz").exists()
        ]

    def write(self, result: TruthResult) -> None:
        """Keep one finished truth."""

        def npz(path: Path) -> None:
            with path.open("wb") as fh:
                np.savez(
                    fh,
                    samples=result.samples,
                    weights=result.weights,
                    asked=np.asarray(result.asked, dtype=np.int64),
                )

        write_atomic(self._path(result.index, "npz"), npz)
        write_atomic(self._path(result.index, "csv"), lambda p: _write_rows(p, result.rows))

    def rows(self, index: int) -> list[dict]:
        """Truth ``index``'s rows, numbers parsed (written back, the same text)."""
        from app.experiments import report  # not in the workers: matplotlib

        return report.read_csv(self._path(index, "csv"))

    def posterior(self, index: int) -> tuple[Array, Array, list[int]]:
        """Truth ``index``'s last posterior samples, weights and asked queries."""
        with np.load(self._path(index, "npz")) as kept:
            return kept["samples"], kept["weights"], kept["asked"].tolist()


def _write_rows(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` to a temporary file beside ``path`` (same suffix), then rename it to
    ``path``: a reader (or a run after a kill) sees the old file or the whole new one."""
    tmp = path.with_name(f"{TMP}{os.getpid()}-{path.name}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_posteriors(path: Path, truths: list[Array], store: TruthStore, done: list[int]) -> None:
    """The last posterior of every finished truth (for ``rdyn diagnose``): samples (T, M, P)
    float32, weights (T, M), truths (T, P) and the asked queries (T, Q; -1 after a run that
    stopped early)."""
    kept = [store.posterior(i) for i in done]
    asked = np.full((len(kept), max((len(k[2]) for k in kept), default=0)), -1, dtype=np.int64)
    for row, k in enumerate(kept):
        asked[row, : len(k[2])] = k[2]

    def save(tmp: Path) -> None:
        np.savez_compressed(
            tmp,
            samples=np.stack([k[0] for k in kept]).astype(np.float32),
            weights=np.stack([k[1] for k in kept]),
            truths=np.stack([truths[i] for i in done]),
            asked=asked,
        )

    write_atomic(path, save)


# ---------------------------------------------------------------------------- progress


class Progress:
    """One line on stderr: truths finished of all, the current truth's query (in this
    process), the time per truth and the ETA over every worker."""

    def __init__(self, total: int, before: int, queries: int) -> None:
        self.total, self.done, self.before, self.queries = total, before, before, queries
        self.partial = 0.0  # the share of a truth under way here (--workers 1)
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def begin(self, todo: int, where: str) -> None:
        """Before the first truth: how many run where."""
        self._show(f"running {todo} {where}", end="" if self.tty else "\n")

    def query(self, truth: int, it: int, row: dict) -> None:
        """After query ``it`` of ``truth`` (in this process)."""
        self.partial = it / self.queries
        if self.tty:
            rs = " ".join(f"{k[2:]}={v:.2f}" for k, v in row.items() if k.startswith("r_"))
            self._show(f"truth {truth + 1} query {it}/{self.queries} {rs}", end="")

    def truth(self, index: int) -> None:
        """After truth ``index`` finished."""
        self.done += 1
        self.partial = 0.0
        self._show(f"truth {index + 1} finished", end="" if self.tty else "\n")

    def _show(self, what: str, end: str) -> None:
        elapsed = time.perf_counter() - self.start
        share = self.done - self.before + self.partial
        timing = ""
        if share > 0:
            per = elapsed / share
            eta = per * (self.total - self.done - self.partial)
            timing = f" {per:.1f}s/truth eta {_duration(eta)}"
        line = f"{self.done}/{self.total} truths finished, {what}{timing}"
        print(("\r" if self.tty else "") + line + "   ", end=end, file=sys.stderr, flush=True)

    def close(self) -> None:
        """End the line."""
        if self.tty:
            print(file=sys.stderr)


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m"


# ---------------------------------------------------------------------------- executors


_WORKER: dict = {}


def _init_worker(features: Array, job: Job) -> None:
    exit_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the workers on Ctrl-C
    _WORKER["blas"] = threadpool_limits(limits=1, user_api="blas")  # workers share the cores
    _WORKER["features"], _WORKER["job"] = features, job


def _worker_truth(index: int, truth: Array) -> TruthResult:
    return run_one(_WORKER["features"], _WORKER["job"], index, truth)


def _cluster_truth(features: Array, job: Job, index: int, truth: Array) -> TruthResult:
    with threadpool_limits(limits=1, user_api="blas"):  # one thread per task, as the workers
        return run_one(features, job, index, truth)


Todo = list[tuple[int, Array]]
Done = Callable[[TruthResult], None]


class Executor:
    """Runs truths and hands each result to ``done`` as it finishes: in this process
    (``workers`` 1, ``threads`` for the selection), in ``workers`` processes (one selection
    thread each) or, with ``scheduler``, on a Dask cluster (connected on creation, so an
    unreachable scheduler is refused before anything is written)."""

    def __init__(
        self,
        features: Array,
        job: Job,
        workers: int = 1,
        scheduler: str | None = None,
        timeout: float = 30.0,
    ) -> None:
        self.features, self.job, self.workers = features, job, workers
        self.client = None
        if scheduler:
            self.client = _connect(scheduler, timeout)

    def run(self, todo: Todo, done: Done, progress: Progress | None = None) -> None:
        """Run the truths of ``todo`` (index, truth); KeyboardInterrupt stops every worker."""
        if not todo:
            return
        if progress:
            progress.begin(len(todo), self._where(len(todo)))
        if self.client is not None:
            self._on_cluster(todo, done, progress)
        elif self.workers > 1:
            self._in_processes(todo, done, progress)
        else:
            for index, truth in todo:
                done(run_one(self.features, self.job, index, truth, progress and progress.query))
                if progress:
                    progress.truth(index)

    def _where(self, todo: int) -> str:
        if self.client is not None:
            workers = len(self.client.scheduler_info().get("workers", {}))
            return f"on the Dask cluster at {self.client.scheduler.address} ({workers} workers)"
        if self.workers > 1:
            return f"in {min(self.workers, todo)} worker processes"
        return "in this process"

    def _in_processes(self, todo: Todo, done: Done, progress: Progress | None) -> None:
        job = replace(self.job, config=replace(self.job.config, threads=1))
        pool = ProcessPoolExecutor(
            max_workers=min(self.workers, len(todo)),
            mp_context=mp.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.features, job),
        )
        try:
            futures = [pool.submit(_worker_truth, index, truth) for index, truth in todo]
            for future in as_completed(futures):
                result = future.result()
                done(result)
                if progress:
                    progress.truth(result.index)
        except BaseException:
            # Stop the truths under way too (Python 3.14: pool.terminate_workers()).
            for process in list((pool._processes or {}).values()):
                process.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)

    def _on_cluster(self, todo: Todo, done: Done, progress: Progress | None) -> None:
        from distributed import as_completed as completed

        client = self.client
        job = replace(self.job, config=replace(self.job.config, threads=1))
        world = client.scatter(self.features, broadcast=True)  # once per worker, not per task
        run = uuid.uuid4().hex[:8]
        futures = [
            client.submit(_cluster_truth, world, job, index, truth, key=f"rdyn-{run}-truth-{index}")
            for index, truth in todo
        ]
        try:
            for future in completed(futures, loop=client.loop):
                result = future.result()
                done(result)
                if progress:
                    progress.truth(result.index)
        except BaseException:
            client.cancel(futures)
            raise

    def close(self) -> None:
        """Disconnect from the cluster (processes end with each run)."""
        if self.client is not None:
            self.client.close()
            self.client = None

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _connect(address: str, timeout: float):
    try:
        from distributed import Client
    except ImportError as exc:  # a dependency; an install without it cannot use a cluster
        raise SystemExit(f"--scheduler needs the distributed package: {exc}") from exc
    try:
        return Client(address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SystemExit(
            f"--scheduler: cannot reach the Dask scheduler at {address} within {timeout:g} s "
            f"(--scheduler-timeout): {exc}"
        ) from exc


# ---------------------------------------------------------------------------- signals


@contextmanager
def interrupts() -> Iterator[None]:
    """SIGINT and SIGTERM raise KeyboardInterrupt here (in the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


@contextmanager
def deferred_interrupts() -> Iterator[list[int]]:
    """SIGINT and SIGTERM are noted, not acted on, while the results are written; the list
    holds the signals that came."""
    came: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield came
        return
    old = {
        s: signal.signal(s, lambda n, f: came.append(n)) for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield came
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
