"""Whether a process is still running, for the tests that stop or kill worker processes."""

from __future__ import annotations

import time
from pathlib import Path


def alive(pid: int) -> bool:
    """True while ``pid`` runs; a zombie (exited, not yet reaped) counts as gone."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def gone(pid: int, polls: int = 6000) -> bool:
    """Wait (polling every 10 ms, a condition, at most ``polls`` times) until ``pid`` is gone."""
    for _ in range(polls):
        if not alive(pid):
            return True
        time.sleep(0.01)
    return False
