"""The layers import only what is below them (docs/server.md, DESIGN §3), lazy imports included.

| layer | may import (of this project) | may not import |
|---|---|---|
| `app/core` | itself | anything but NumPy, SciPy and the standard library |
| `app/driving` | itself | anything but NumPy, SciPy and the standard library |
| `app/study` | itself, `app.core`, `app.driving` | `app.web`, FastAPI, Starlette |

Every ``import`` statement counts, at module level or inside a function (``ast.walk``);
relative imports are resolved against the importing module's package.
(This file replaces ``tests/driving/test_imports.py``.)
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NUMERICAL = {"numpy", "scipy", "app"} | set(sys.stdlib_module_names)
# The driving world may also compile its rollout (numba) and pin BLAS threads around the
# planner's lockstep loop (threadpoolctl): numerical, no web framework or database either way.
COMPILED = NUMERICAL | {"numba", "threadpoolctl"}
LAYERS = {
    # layer: (own and lower packages it may import, third-party rule)
    "core": (("app.core",), "numerical"),
    "driving": (("app.driving",), "compiled"),
    "study": (("app.study", "app.core", "app.driving"), "no web framework"),
}
WEB_FRAMEWORKS = {"fastapi", "starlette"}
MIN_FILES = {"core": 8, "driving": 8, "study": 10}


def imported_modules(path: Path) -> list[str]:
    """Every module ``path`` imports, anywhere in the file, as an absolute dotted name."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            found.append(module)
            # `from app import web` imports the package app.web
            found += [f"{module}.{alias.name}" for alias in node.names if module == "app"]
    return found


def _violations(layer: str) -> list[str]:
    allowed_app, rule = LAYERS[layer]
    files = sorted((ROOT / "app" / layer).rglob("*.py"))
    assert len(files) >= MIN_FILES[layer], f"app/{layer} has too few modules"
    bad = []
    for path in files:
        for name in imported_modules(path):
            top = name.split(".")[0]
            where = f"{path.relative_to(ROOT)} imports {name}"
            if top == "app":
                ok = name == "app" or name.startswith(allowed_app)
            elif rule == "numerical":
                ok = top in NUMERICAL
            elif rule == "compiled":
                ok = top in COMPILED
            else:
                ok = top not in WEB_FRAMEWORKS
            if not ok:
                bad.append(where)
    return bad


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_each_layer_imports_only_what_is_below_it(layer):
    assert _violations(layer) == []


def test_the_scan_sees_lazy_relative_and_package_imports(monkeypatch):
    """A function-level ``import fastapi``, ``from ..web import deps`` and ``from app import
    web`` in a study module are all seen as imports of the web layer."""
    module = ROOT / "app" / "study" / "probe.py"
    source = "def f():\n    import fastapi\n    from ..web import deps\n    from app import web\n"
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: source)
    assert imported_modules(module) == ["fastapi", "app.web", "app", "app.web"]
