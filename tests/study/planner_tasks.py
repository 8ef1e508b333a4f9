"""Planner tasks for ``test_runtime.py``, in a module of their own so that a planner process
imports nothing else to run them (a spawned process imports the task's module)."""

from __future__ import annotations

import os
import time
from pathlib import Path


def where(work: int, resources: object) -> tuple[int, int, int]:
    """Where the task ran, a result of its input, and its resources' planner setting."""
    return os.getpid(), work * 2, resources.planner_workers


def die_once(marker: str, resources: object) -> int:  # noqa: ARG001
    """Kill the process the first time (as a segfault or the OOM killer would), else its pid."""
    if not Path(marker).exists():
        Path(marker).write_text("died")
        os._exit(1)
    return os.getpid()


def die_always(marker: str, resources: object) -> int:  # noqa: ARG001
    """Kill every process that runs it."""
    os._exit(1)


def clips_kept(work: tuple, resources: object) -> int:
    """How many of the queries ``work = (config, queries)`` still have their clips cached
    after each one's demo clip was made in turn."""
    config, queries = work
    for q in queries:
        resources.clip(config, q, 0)
    return sum(resources.clips_cached(config, q) for q in queries)


def pid_of() -> int:
    """The process's pid (``ProcessSlots.broadcast`` reaches each process once)."""
    return os.getpid()


def wait_for(marker: str, resources: object) -> int:  # noqa: ARG001
    """Wait until ``marker`` exists (the test's signal), then return the pid."""
    import time

    while not Path(marker).exists():
        time.sleep(0.01)
    return os.getpid()


def own_timeout(work: int, resources: object) -> int:  # noqa: ARG001
    """A job that raises TimeoutError itself (not a hang): the error is the job's result."""
    raise TimeoutError(f"the job's own timeout ({work})")


def slow_start() -> None:
    """A worker initializer that takes a while (a process still starting when closed)."""
    time.sleep(3)
