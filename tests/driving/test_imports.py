"""app.driving imports only numpy, scipy, the standard library and itself."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import app.driving

ALLOWED = {"numpy", "scipy", "app", "__future__"} | set(sys.stdlib_module_names)


def _imports(path: Path) -> set[tuple[str, str]]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {(alias.name, alias.name) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            found.add((node.module.split(".")[0], node.module))
    return {(name.split(".")[0], full) for name, full in found}


def test_driving_imports_only_numpy_scipy_stdlib():
    files = sorted(Path(app.driving.__file__).parent.glob("*.py"))
    assert len(files) >= 8
    for path in files:
        for top, full in _imports(path):
            assert top in ALLOWED, f"{path.name} imports {full}"
            if top == "app":
                assert full.startswith("app.driving"), f"{path.name} imports {full}"
