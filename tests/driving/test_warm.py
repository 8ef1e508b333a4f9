"""Every compiled entry point of the driving world is loaded by the warm-up (issue 27 item 2:
the first rating item after an install compiled the planner's fallback inside a request)."""

from __future__ import annotations

import inspect
import json
import subprocess
import sys
from pathlib import Path

from app.driving.compiled import world as rollout

ROOT = Path(__file__).resolve().parents[2]

# In a fresh process, so no earlier test has called a compiled function: warm up, then list
# the compiled functions that Python code of rollout.py calls and whether each was loaded.
CHECK = """
import inspect, json
from numba.core.registry import CPUDispatcher
from app.driving import warm
from app.driving.compiled import world as rollout
warm.warm_up()
jitted = {n: f for n, f in vars(rollout).items() if isinstance(f, CPUDispatcher)}
def called(fn):
    code = getattr(fn, "__code__", None)
    return set(code.co_names) if code is not None else set()
python = [f for f in vars(rollout).values()
          if inspect.isfunction(f) and f.__module__ == rollout.__name__]
for cls in [c for c in vars(rollout).values() if inspect.isclass(c)]:
    python += [f for f in vars(cls).values() if inspect.isfunction(f)]
entries = sorted(set().union(*(called(f) for f in python)) & set(jitted))
print(json.dumps({n: len(jitted[n].signatures) for n in entries}))
"""


def test_the_warm_up_loads_every_compiled_entry_point():
    out = subprocess.run([sys.executable, "-c", CHECK], cwd=ROOT, capture_output=True,
                         text=True, check=True, timeout=900)  # fmt: skip
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    # the entry points as of issue 27 (the check finds new ones by itself)
    assert {"_bfgsb", "_minimise_rows", "_contact_rows", "_simulate", "_env_only"} <= set(loaded)
    assert [name for name, n in loaded.items() if n == 0] == []
    assert inspect.isfunction(rollout.contacts)
