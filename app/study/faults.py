"""Fault injection for the crash tests: ``point(name)`` SIGKILLs the process at a named point.

Inert unless the environment names a point when this module is imported (test-only):

- ``RDYN_FAULT_POINT=NAME`` kills the process with SIGKILL at ``point(NAME)``;
- ``RDYN_FAULT_AFTER=n`` (default 1) only on the n-th time this process reaches that point.

The points (``tests/web/test_faults.py``, docs/server.md "Faults"): ``answer:before_commit``,
``answer:after_commit``, ``posterior:after_store``, ``select:during``, ``rating:before_commit``,
``planner:before_store`` (a rating item planned in the background, not yet stored),
``request:before_commit`` (a write request's transaction, just before its commit, which
comes before the response starts).
"""

from __future__ import annotations

import os
import signal
import threading

FAULT_POINT = os.environ.get("RDYN_FAULT_POINT", "")
FAULT_AFTER = int(os.environ.get("RDYN_FAULT_AFTER", "1") or "1")

_hits = 0
_guard = threading.Lock()
_parent_too: list[int] = []  # in a learning process: the server's pid, killed first


def kill_parent_too() -> None:
    """In a worker process (the learning processes): a fault point here kills the parent, the
    server, first, as if the work had run in the server's own thread."""
    _parent_too[:] = [os.getppid()]


def point(name: str) -> None:
    """Kill this process (SIGKILL, no clean-up) if ``name`` is the configured fault point."""
    global _hits
    if not FAULT_POINT or name != FAULT_POINT:
        return
    with _guard:
        _hits += 1
        if _hits >= FAULT_AFTER:
            for pid in _parent_too:
                if os.getppid() == pid:  # still our parent (not a pid reused after its death)
                    os.kill(pid, signal.SIGKILL)
            os.kill(os.getpid(), signal.SIGKILL)
