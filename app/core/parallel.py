"""Query scoring on several processes, one shard of the database each.

NumPy threads do not scale on the selection kernel: its passes are short, so the threads spend
their time handing the GIL to each other (measured: no speed-up with 2 threads). Processes
sidestep the GIL. Each worker holds the whole database (a few MB) and its own
:class:`FusedKernel` for its shard; a selection sends the samples (M × P floats) to every
worker and concatenates the scores. Workers are started with "spawn", which is safe beside
threads (web servers, BLAS), and live until :meth:`ParallelKernel.close`.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from app.core.kernel import FusedKernel
from app.core.model import Array, ModelSpec

_WORKER: dict = {}


def exit_with_parent() -> None:
    """In a worker process: exit when the parent dies (a SIGKILLed server would otherwise leave
    its idle workers behind, seen after the fault tests). A daemon thread waits on the parent's
    sentinel, which is ready once the parent is gone (also if it died before this ran)."""
    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        mp_connection.wait([parent.sentinel])
        os._exit(0)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _init_worker(
    features: Array,
    spec: ModelSpec,
    bounds: list[tuple[int, int]],
    setup: Callable[[], None] | None = None,
) -> None:
    exit_with_parent()
    if setup is not None:
        setup()
    _WORKER["kernels"] = {lo: FusedKernel(features[lo:hi], spec) for lo, hi in bounds}


def _score_shard(
    lo: int, theta: Array, weights: Array, method: str, rows: Array | None = None
) -> tuple[int, Array]:
    kernel = _WORKER["kernels"][lo]
    return lo, kernel.scores(theta, weights, method, threads=1, rows=rows)


class ParallelKernel:
    """The fused float32 kernel run over ``workers`` processes (same results, same interface)."""

    def __init__(
        self,
        features: Array,
        spec: ModelSpec,
        workers: int = 2,
        setup: Callable[[], None] | None = None,
    ) -> None:
        """``setup``: a picklable function each worker runs first (e.g. to limit BLAS threads)."""
        N = features.shape[0]
        edges = np.linspace(0, N, workers + 1).astype(int)
        self.bounds = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        self.workers = workers
        self._pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_init_worker,
            initargs=(np.asarray(features, dtype=np.float32), spec, self.bounds, setup),
        )
        self._N = N

    def scores(
        self,
        theta: Array,
        weights: Array,
        method: str,
        threads: int = 1,
        rows: Array | None = None,
    ) -> Array:
        """Scores as :meth:`FusedKernel.scores` (of ``rows`` only, in their order, if given);
        ``threads`` is ignored (one per worker)."""
        theta = np.ascontiguousarray(theta)
        weights = np.ascontiguousarray(weights)
        if rows is None:
            futures = [
                self._pool.submit(_score_shard, lo, theta, weights, method) for lo, _ in self.bounds
            ]
            out = np.empty(self._N)
            for fut in futures:
                lo, part = fut.result()
                out[lo : lo + part.size] = part
            return out
        rows = np.asarray(rows, dtype=np.intp)
        if rows.size and (rows.min() < 0 or rows.max() >= self._N):
            raise IndexError(f"rows must be query indices in [0, {self._N})")
        out = np.empty(rows.size)
        jobs = []
        for lo, hi in self.bounds:
            mine = np.flatnonzero((rows >= lo) & (rows < hi))
            if mine.size:
                fut = self._pool.submit(_score_shard, lo, theta, weights, method, rows[mine] - lo)
                jobs.append((mine, fut))
        for mine, fut in jobs:
            out[mine] = fut.result()[1]
        return out

    def close(self) -> None:
        """Stop the worker processes."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ParallelKernel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
