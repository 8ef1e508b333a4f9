"""The worker processes' supervisor: ``ProcessSlots`` runs jobs in ``n`` processes, replaces a
process that died and stops one whose job ran over its time limit; the learning processes'
setup (exit with the server, one BLAS thread, the fault points)."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from app.core.parallel import exit_with_parent
from app.study import faults

log = logging.getLogger(__name__)
_BLAS_LIMIT: list = []


def one_blas_thread() -> None:
    """Run first in every selection worker process: one BLAS thread. Its matrix products are
    small and several processes share the cores, so OpenBLAS threads only spin (measured: 5
    kernel passes over N = 10 000, M = 1000 took 1.30 CPU s with them, 1.02 without). The
    planner process keeps them: a rating item took 1.0 s with them, 1.5 s without (wall, one
    run), and the 50-participant rating benchmark waited no longer with them."""
    from threadpoolctl import threadpool_limits

    _BLAS_LIMIT.append(threadpool_limits(limits=1, user_api="blas"))


def learning_worker_setup() -> None:
    """Run first in every learning process: exit with the server, one BLAS thread (as the
    selection workers), and fault points that kill the server too (a crash test's SIGKILL
    "during selection" means the server's, wherever the selection runs)."""
    exit_with_parent()
    one_blas_thread()
    faults.kill_parent_too()


class JobTimeoutError(RuntimeError):
    """A job of a worker process took longer than its ``timeout``: the process was stopped and
    replaced, the job is not retried (its work is still pending; the request answers 503 and
    the page resends)."""


class JobHungError(RuntimeError):
    """The same job (same ``key``) already timed out ``HUNG_AFTER`` times: it is not run again
    (a pure function that hung twice on one input would hang again); the request is a 500,
    recorded for the monitoring page, instead of a 503 the page would resend for ever."""


HUNG_AFTER = 2  # timeouts of one job (by key) after which it is refused
_HUNG_KEYS = 1024  # keys of timed-out jobs remembered (oldest forgotten first)
CLOSE_GRACE_S = 10.0  # close(): a worker still busy after this is killed


class ProcessSlots:
    """``n`` worker processes, each its own single-process executor running one job at a
    time, so a job goes to the least busy one and a call can reach every process
    (``broadcast``: warm-up). A process that died is replaced and the job run once more (jobs
    are pure functions of their input). A job whose run (from the moment its process takes
    it, a started process) exceeds ``timeout`` seconds (None: no limit) has its process
    killed and replaced and raises :class:`JobTimeoutError`, so a hung process cannot hold
    the requests waiting for it (and their participants' locks) for ever; jobs waiting for
    the slot are not affected. A job ``key`` that timed out ``HUNG_AFTER`` times raises
    :class:`JobHungError` without running. Started on first use."""

    def __init__(
        self,
        n: int,
        initializer: Callable[[], None],
        timeout: float | None = None,
        ready: Callable[[], int] = os.getpid,
    ) -> None:
        self._initializer = initializer
        self._ready = ready  # a new process's first call (its imports: outside any job's limit)
        self._slots: list[ProcessPoolExecutor | None] = [None] * n
        self._gates = [threading.Lock() for _ in range(n)]  # one job per process at a time
        self._busy = [0] * n  # jobs running or waiting for the gate, per slot
        self._lock = threading.Lock()
        self._closed = False
        self._timeouts: OrderedDict[Any, int] = OrderedDict()
        self.timeout = timeout

    def _executor(self, i: int) -> ProcessPoolExecutor:
        """Slot ``i``'s executor, its process started (under slot ``i``'s gate)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the worker processes are closed")
            ex = self._slots[i]
            fresh = ex is None
            if ex is None:
                ex = ProcessPoolExecutor(
                    max_workers=1,
                    mp_context=mp.get_context("spawn"),
                    initializer=self._initializer,
                )
                self._slots[i] = ex
        if fresh:  # start the process, its initializer and imports outside any job's limit
            try:
                ex.submit(self._ready).result()
            except (BrokenProcessPool, CancelledError):
                self._retire(i, ex, kill=False)
                raise
        return ex

    def _retire(self, slot: int, ex: ProcessPoolExecutor, *, kill: bool) -> None:
        """Take ``ex`` out of ``slot`` (a new process starts on its next job); ``kill``: stop
        its process first (it is hung, or too slow)."""
        with self._lock:
            if self._slots[slot] is ex:
                self._slots[slot] = None
        if kill:
            for proc in _processes_of(ex):
                proc.kill()
        ex.shutdown(wait=False, cancel_futures=True)

    def _run_on(self, i: int | None, fn: Callable[..., Any], *args: Any, key: Any = None) -> Any:  # noqa: ANN401
        with self._lock:
            if key is not None and self._timeouts.get(key, 0) >= HUNG_AFTER:
                raise JobHungError(f"this job timed out {HUNG_AFTER} times; it is not run again")
            slot = self._busy.index(min(self._busy)) if i is None else i
            self._busy[slot] += 1
        try:
            with self._gates[slot]:
                return self._run_gated(slot, fn, args, key)
        finally:
            with self._lock:
                self._busy[slot] -= 1

    def _run_gated(self, slot: int, fn: Callable[..., Any], args: tuple, key: Any) -> Any:  # noqa: ANN401
        for attempt in range(2):
            try:
                ex = self._executor(slot)
            except (BrokenProcessPool, CancelledError):  # it died starting: retired
                if attempt:
                    raise
                continue
            try:
                future, limit = ex.submit(fn, *args), self.timeout  # read once
                if not settled(future, limit):
                    self._timed_out(slot, ex, fn, key, limit)
                return future.result()  # its own exceptions (a TimeoutError too) as raised
            except (BrokenProcessPool, CancelledError):  # its process died (or was stopped)
                self._retire(slot, ex, kill=False)
                if attempt:
                    raise
        raise AssertionError("unreachable")

    def _timed_out(
        self, slot: int, ex: ProcessPoolExecutor, fn: Callable[..., Any], key: Any, limit: float
    ) -> None:  # noqa: ANN401
        log.error("a job of %s ran over %s s: its process is stopped", fn, limit)
        self._retire(slot, ex, kill=True)
        if key is not None:
            with self._lock:
                self._timeouts[key] = self._timeouts.get(key, 0) + 1
                self._timeouts.move_to_end(key)
                while len(self._timeouts) > _HUNG_KEYS:
                    self._timeouts.popitem(last=False)
        raise JobTimeoutError(
            f"a worker process took over {limit:g} s for one job; it was stopped and is replaced"
        )

    def pids(self) -> list[int]:
        """The pids of the processes started now."""
        with self._lock:
            return [pid for ex in self._slots if ex is not None for pid in _pids_of(ex)]

    def run(self, fn: Callable[..., Any], *args: Any, key: Any = None) -> Any:  # noqa: ANN401
        """``fn(*args)`` in the least busy process; its result (or its exception). ``key``
        names the job for :class:`JobHungError` (None: never refused)."""
        return self._run_on(None, fn, *args, key=key)

    def broadcast(self, fn: Callable[..., Any], *args: Any) -> list[Any]:
        """``fn(*args)`` once in every process (in parallel), their results in order."""
        results: list[Any] = [None] * len(self._slots)
        errors: list[BaseException] = []

        def one(i: int) -> None:
            try:
                results[i] = self._run_on(i, fn, *args)
            except BaseException as exc:  # noqa: BLE001 - re-raised below
                errors.append(exc)

        threads = [threading.Thread(target=one, args=(i,)) for i in range(len(self._slots))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]
        return results

    def close(self, grace: float = CLOSE_GRACE_S) -> None:
        """Stop the processes: each finishes its job within ``grace`` seconds or is killed."""
        with self._lock:
            self._closed = True
            slots, self._slots = self._slots, [None] * len(self._slots)
        for ex in slots:
            if ex is None:
                continue
            # The executor's own table, not a copy: a process a racing job started before the
            # shutdown is in it too (shutdown drops the executor's reference to it, and no
            # process starts after shutdown).
            table = _process_table(ex)
            ex.shutdown(wait=False, cancel_futures=True)
            for proc in list(table.values()):
                proc.join(grace)
                if proc.is_alive():
                    proc.kill()
                    proc.join(grace)


def settled(future: Future, timeout: float | None) -> bool:
    """Whether ``future`` finished, failed or was cancelled within ``timeout`` seconds (None:
    waits until it does). Not ``concurrent.futures.wait``: a future that an executor's
    ``shutdown(cancel_futures=True)`` cancels is never "notified", so ``wait`` would not return
    for it (with no timeout: never; seen as a hung test when close() raced a submit). A done
    callback runs on every way a future ends, cancel() included."""
    ended = threading.Event()
    future.add_done_callback(lambda _f: ended.set())
    return ended.wait(timeout)


def job_key(work: Any) -> tuple | None:  # noqa: ANN401
    """What names a job for :class:`JobHungError`: the participant and the iteration (an
    update) or the item (a rating item); None for other work."""
    pid = getattr(work, "participant_id", None)
    if pid is None:
        return None
    return (type(work).__name__, pid, getattr(work, "iteration", getattr(work, "item_index", None)))


def _process_table(ex: ProcessPoolExecutor) -> dict[int, Any]:
    """An executor's private table of its processes (pid → ``multiprocessing.Process``), the
    object itself ({} once shut down): the standard library offers no other way to stop a hung
    worker."""
    table = getattr(ex, "_processes", None)
    return table if table is not None else {}


def _processes_of(ex: ProcessPoolExecutor) -> list[Any]:
    """The processes of an executor now (see :func:`_process_table`)."""
    return list(_process_table(ex).values())


def _pids_of(ex: ProcessPoolExecutor) -> list[int]:
    return [p.pid for p in _processes_of(ex) if p.pid is not None]
