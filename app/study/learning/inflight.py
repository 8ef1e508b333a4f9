"""Numerical steps that outlive their request (issue 27 item 2).

A request that needs a step (a posterior update and selection, a rating item) waits for it up
to the deadline ``RDYN_STEP_DEADLINE`` (2 s); if it is not ready by then the request answers
with the state as it is (the page shows "preparing" and polls), and the step goes on in a
thread of this process. The next request of the same participant that needs the same step
(the poll) takes the running step's result instead of computing it again, and stores it as
usual (``steps.apply``, idempotent). A step nobody comes back for is dropped after
``FORGET_AFTER_S``: its work is still pending and is computed again when next needed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Any

TAKEN_GRACE_S = 30.0
"""A result taken by one request is still handed, without computing it again, to whoever asks
for the same step within this many seconds (e.g. the background planner, which read the item
as due just before a poll stored it); the step of a key is deterministic, so this is the same
result."""
FORGET_AFTER_S = 600.0
"""A finished step whose result nobody took is dropped this many seconds after it finished."""


class InFlight:
    """Steps by key, each computed once in a thread of this process while requests wait for
    it up to their deadline."""

    def __init__(self, threads: int = 64) -> None:
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="rdyn-step")
        self._lock = threading.Lock()
        self._steps: dict[Hashable, Future] = {}
        self._finished: dict[Future, float] = {}  # when each step ended (monotonic)
        self._taken: dict[Hashable, tuple[Future, float]] = {}  # recently taken results

    def wait(
        self, key: Hashable, compute: Callable[[], Any], timeout: float | None
    ) -> tuple[bool, Any]:
        """(True, ``compute()``'s result) if the step of ``key`` (started now unless running)
        ends within ``timeout`` seconds (None: however long it takes), else (False, None) and
        it goes on; a step that raised is forgotten and its exception raised here; a step
        cancelled by ``close`` counts as not done."""
        with self._lock:
            self._forget_stale(keep=key)
            future = self._steps.get(key)
            if future is None and key in self._taken:  # taken a moment ago: the same result
                return True, self._taken[key][0].result()
            started = future is None
            if started:
                future = self._pool.submit(compute)
                self._steps[key] = future
        if started:  # outside the lock: a step already done runs the callback here
            future.add_done_callback(self._ended)
        wait([future], timeout=timeout)
        if not future.done() or future.cancelled():
            return False, None
        with self._lock:
            if self._steps.get(key) is future:
                del self._steps[key]
            self._finished.pop(future, None)
            if future.exception() is None:
                self._taken[key] = (future, time.monotonic())
        return True, future.result()

    def _ended(self, future: Future) -> None:
        with self._lock:
            if future in self._steps.values():
                self._finished[future] = time.monotonic()

    def running(self) -> int:
        """Steps started and not yet taken (running, or done and waiting for their poll)."""
        with self._lock:
            return len(self._steps)

    def _forget_stale(self, keep: Hashable) -> None:
        """Drop results nobody took within ``FORGET_AFTER_S`` of their step's end (never the
        one of ``keep``, which is being waited for)."""
        now = time.monotonic()
        for key, (_, taken) in list(self._taken.items()):
            if now - taken > TAKEN_GRACE_S:
                del self._taken[key]
        for key, future in list(self._steps.items()):
            ended = self._finished.get(future)
            if key != keep and ended is not None and now - ended > FORGET_AFTER_S:
                del self._steps[key]
                del self._finished[future]

    def close(self) -> None:
        """Stop taking steps; running ones finish (their results are not stored)."""
        with self._lock:
            self._steps.clear()
            self._finished.clear()
            self._taken.clear()
        self._pool.shutdown(wait=False, cancel_futures=True)
