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

FORGET_AFTER_S = 600.0
"""A finished step whose result nobody took is dropped after this many seconds."""


class InFlight:
    """Steps by key, each computed once in a thread of this process while requests wait for
    it up to their deadline."""

    def __init__(self, threads: int = 64) -> None:
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="rdyn-step")
        self._lock = threading.Lock()
        self._steps: dict[Hashable, tuple[Future, float]] = {}

    def wait(self, key: Hashable, compute: Callable[[], Any], timeout: float) -> tuple[bool, Any]:
        """(True, ``compute()``'s result) if the step of ``key`` (started now unless running)
        ends within ``timeout`` seconds, else (False, None) and it goes on; a step that
        raised is forgotten and its exception raised here."""
        with self._lock:
            self._forget_stale()
            entry = self._steps.get(key)
            if entry is None:
                entry = (self._pool.submit(compute), time.monotonic())
                self._steps[key] = entry
        future = entry[0]
        wait([future], timeout=timeout)
        if not future.done():
            return False, None
        with self._lock:
            if self._steps.get(key) is entry:
                del self._steps[key]
        return True, future.result()

    def running(self) -> int:
        """Steps started and not yet taken (running, or done and waiting for their poll)."""
        with self._lock:
            return len(self._steps)

    def _forget_stale(self) -> None:
        now = time.monotonic()
        for key, (future, started) in list(self._steps.items()):
            if future.done() and now - started > FORGET_AFTER_S:
                del self._steps[key]

    def close(self) -> None:
        """Stop taking steps; running ones finish (their results are not stored)."""
        with self._lock:
            self._steps.clear()
        self._pool.shutdown(wait=False, cancel_futures=True)
