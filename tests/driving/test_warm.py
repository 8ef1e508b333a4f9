"""Every compiled entry point of the driving world is loaded by the warm-up (issue 27 item 2:
the first rating item after an install compiled the planner's fallback inside a request)."""

from __future__ import annotations

import inspect
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

from app.driving import compiled
from app.driving.compiled.contacts import contacts

ROOT = Path(__file__).resolve().parents[2]

# In a fresh process, so no earlier test has called a compiled function: warm up, then list
# the compiled functions of app.driving.compiled that Python code of the package calls (its
# functions and its classes' methods) and whether each was loaded.
CHECK = """
import importlib, inspect, json, pkgutil
from numba.core.registry import CPUDispatcher
from app.driving import compiled, warm
warm.warm_up()
modules = [importlib.import_module(f"app.driving.compiled.{m.name}")
           for m in pkgutil.iter_modules(compiled.__path__)]
jitted, python = {}, []
for module in modules:
    for name, f in vars(module).items():
        if isinstance(f, CPUDispatcher) and f.py_func.__module__ == module.__name__:
            assert name not in jitted, f"two compiled functions named {name}"
            jitted[name] = f
        elif inspect.isfunction(f) and f.__module__ == module.__name__:
            python.append(f)
        elif inspect.isclass(f) and f.__module__ == module.__name__:
            python += [g for g in vars(f).values() if inspect.isfunction(g)]
def called(fn):
    code = getattr(fn, "__code__", None)
    return set(code.co_names) if code is not None else set()
entries = sorted(set().union(*(called(f) for f in python)) & set(jitted))
print(json.dumps({"modules": [m.__name__ for m in modules],
                  "loaded": {n: len(jitted[n].signatures) for n in entries}}))
"""


def test_the_warm_up_loads_every_compiled_entry_point():
    out = subprocess.run([sys.executable, "-c", CHECK], cwd=ROOT, capture_output=True,
                         text=True, check=True, timeout=900)  # fmt: skip
    found = json.loads(out.stdout.strip().splitlines()[-1])
    package = [f"app.driving.compiled.{m.name}" for m in pkgutil.iter_modules(compiled.__path__)]
    assert found["modules"] == package and len(package) >= 5
    loaded = found["loaded"]
    # the entry points as of issue 28 (the check finds new ones by itself)
    assert {"_bfgsb", "_minimise_rows", "_contact_rows", "_simulate", "_env_only"} <= set(loaded)
    assert [name for name, n in loaded.items() if n == 0] == []
    assert inspect.isfunction(contacts)
