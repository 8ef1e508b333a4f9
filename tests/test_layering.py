"""The numerical core and the driving world import only NumPy, SciPy and the standard library."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {"numpy", "scipy", "app"}


@pytest.mark.parametrize("package", ["core", "driving"])
def test_numerical_packages_import_only_numpy_scipy_and_stdlib(package):
    files = sorted((ROOT / "app" / package).rglob("*.py"))
    assert files, f"app/{package} has no modules"
    for path in files:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                assert top in ALLOWED or top in sys.stdlib_module_names, f"{path}: {name}"
                if top == "app":
                    assert name.startswith(("app.core", f"app.{package}")), f"{path}: {name}"
