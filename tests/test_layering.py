"""The layers import only what is below them (docs/server.md, DESIGN §3), lazy imports included.

| layer | may import (of this project) | may not import |
|---|---|---|
| `app/core` | itself | anything but NumPy, SciPy, numba and the standard library |
| `app/driving` | itself, `app.worlds.base` and `.dbfile` | anything but NumPy, SciPy, numba |
| `app/study` | itself, `app.core`, `app.driving`, `app.worlds` | `app.web`, FastAPI, Starlette |
| `app/study/learning` | as `app/study` | `app.study.session`, `app.study.research` |
| `app/study/session` | as `app/study` | `app.study.research` |
| `app/study/research` | as `app/study` | `app.web`, FastAPI, Starlette |

The study's wings: the learning steps sit below the participant's session (whose turn runs
them), and the session below the researcher's side (which reads what sessions store).

Every ``import`` statement counts, at module level or inside a function (``ast.walk``);
relative imports are resolved against the importing module's package. No module of `app/`
imports itself back through others (``test_no_import_circle_in_app``).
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
# The core may compile its selection kernel's pair path and the SMC update's proposals and
# support check (numba; issue 31).
NUMERICAL_COMPILED = NUMERICAL | {"numba"}
STUDY = ("app.study", "app.core", "app.driving", "app.worlds")
LAYERS = {
    # layer: (own and lower packages it may import, packages of those it may not, third-party rule)
    "core": (("app.core",), (), "numerical"),
    "driving": (("app.driving", "app.worlds.base", "app.worlds.dbfile"), (), "compiled"),
    "study": (STUDY, (), "no web framework"),
    "study/learning": (STUDY, ("app.study.session", "app.study.research"), "no web framework"),
    "study/session": (STUDY, ("app.study.research",), "no web framework"),
    "study/research": (STUDY, (), "no web framework"),
}
WEB_FRAMEWORKS = {"fastapi", "starlette"}
MIN_FILES = {"core": 8, "driving": 8, "study": 10, "study/learning": 5}
MIN_FILES |= {"study/session": 8, "study/research": 7}


def _within(name: str, packages: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """Every import statement of ``path``, anywhere in the file: (absolute dotted module, the
    names taken from it; [] for ``import module``)."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            found.append((module, [alias.name for alias in node.names]))
    return found


def imported_modules(path: Path) -> list[str]:
    """Every module ``path`` imports, anywhere in the file, as an absolute dotted name."""
    found = []
    for module, names in _imports(path):
        found.append(module)
        # `from app import web` imports the package app.web (`app.study.config_of`, an
        # object, is within its module's package all the same)
        found += [f"{module}.{name}" for name in names if module.startswith("app")]
    return found


def _violations(layer: str) -> list[str]:
    allowed_app, forbidden, rule = LAYERS[layer]
    files = sorted((ROOT / "app" / layer).rglob("*.py"))
    assert len(files) >= MIN_FILES[layer], f"app/{layer} has too few modules"
    bad = []
    for path in files:
        for name in imported_modules(path):
            top = name.split(".")[0]
            where = f"{path.relative_to(ROOT)} imports {name}"
            if top == "app":
                ok = name == "app" or _within(name, allowed_app)
                ok = ok and not _within(name, forbidden)
            elif rule == "numerical":
                ok = top in NUMERICAL_COMPILED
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
    assert imported_modules(module) == ["fastapi", "app.web", "app.web.deps", "app", "app.web"]


def test_a_learning_module_importing_the_session_is_a_violation(monkeypatch):
    """The wing rows bite: a lazy ``from app.study.session import turn`` in a learning module,
    or a research import in a session module, is reported."""
    real = Path.read_text
    probes = {
        "steps.py": "def f():\n    from app.study.session import turn\n",
        "flow.py": "from ..research import admin\n",
    }

    def read(self: Path, *a: object, **k: object) -> str:
        return probes.get(self.name, "") if self.name in probes else real(self, *a, **k)

    monkeypatch.setattr(Path, "read_text", read)
    assert _violations("study/learning") == [
        "app/study/learning/steps.py imports app.study.session",
        "app/study/learning/steps.py imports app.study.session.turn",
    ]
    assert _violations("study/session") == [
        "app/study/session/flow.py imports app.study.research",
        "app/study/session/flow.py imports app.study.research.admin",
    ]


def module_graph() -> dict[str, set[str]]:
    """Every module of ``app/`` and the modules of ``app/`` it imports (anywhere in the file);
    ``from package import module`` is an edge to the module, ``from package import name`` to
    the package's ``__init__``."""
    files = {}
    for path in sorted((ROOT / "app").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in files.items():
        edges = set()
        for module, names in _imports(path):
            subs = [f"{module}.{n}" for n in names if f"{module}.{n}" in files]
            edges |= set(subs)
            if module in files and (not names or len(subs) < len(names)):
                edges.add(module)
        graph[name] = edges - {name}
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                circles.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(circles)


def test_no_import_circle_in_app():
    """No module of app/ imports itself back through others, lazy imports included."""
    assert import_circles(module_graph()) == []


def test_the_circle_finder_finds_a_circle_and_only_one():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert import_circles(graph) == [["a", "b", "c"]]
