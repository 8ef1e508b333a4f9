"""Fault injection for the crash tests: ``point(name)`` SIGKILLs the process at a named point.

Inert unless the environment names a point when this module is imported (test-only):

- ``RDYN_FAULT_POINT=NAME`` kills the process with SIGKILL at ``point(NAME)``;
- ``RDYN_FAULT_AFTER=n`` (default 1) only on the n-th time this process reaches that point.

The points (``tests/web/test_faults.py``, docs/server.md "Faults"): ``answer:before_commit``,
``answer:after_commit``, ``posterior:after_store``, ``select:during``, ``rating:before_commit``,
``planner:before_store`` (a rating item planned in the background, not yet stored),
``request:before_commit`` (a write request's transaction, just before its commit, which
comes before the response starts).

And a full disk, for the disk-full tests (``tests/web/test_disk_full.py``,
``scripts/disk_full_loop.py``): ``RDYN_FAULT_DISK_FULL=PATH`` makes every SQLite transaction
of this process begin with ``PRAGMA max_page_count`` at the file's current size while ``PATH``
exists (a write that needs a new page fails with ``SQLITE_FULL``, "database or disk is full",
as on a full disk), and lifts the limit once ``PATH`` is removed ("space is back").
"""

from __future__ import annotations

import os
import signal
import threading

FAULT_POINT = os.environ.get("RDYN_FAULT_POINT", "")
FAULT_AFTER = int(os.environ.get("RDYN_FAULT_AFTER", "1") or "1")
DISK_FULL_FLAG = os.environ.get("RDYN_FAULT_DISK_FULL", "")
SQLITE_MAX_PAGES = 4294967294  # SQLite's largest max_page_count: no limit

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


def disk_full_pragma() -> str | None:
    """The statement that makes the next SQLite transaction see a full disk (or space back);
    None unless ``RDYN_FAULT_DISK_FULL`` is set (then it runs before every transaction)."""
    if not DISK_FULL_FLAG:
        return None
    # SQLite never lowers the limit below the current size: 1 means "no page more"
    pages = 1 if os.path.exists(DISK_FULL_FLAG) else SQLITE_MAX_PAGES
    return f"PRAGMA max_page_count={pages}"
