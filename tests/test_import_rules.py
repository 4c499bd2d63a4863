"""DEVELOPERS.md's layering: graph/ never pulls in torch, network/ never gtsam; neither imports the other or hybrid_vio;
beyond the standard library each imports only what README's "may import" column names."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT

FORBIDDEN = {
    "graph": {"torch", "network", "hybrid_vio"},
    "network": {"gtsam", "graph", "hybrid_vio"},
}


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_source_files_do_not_import_forbidden_packages(package):
    files = sorted((REPO_ROOT / package).rglob("*.py"))
    assert files, f"{package}/ has no Python files"
    for path in files:
        bad = _imported_roots(path) & FORBIDDEN[package]
        assert not bad, f"{path.relative_to(REPO_ROOT)} imports {sorted(bad)}"


# beyond the standard library, what each layer may import at all (README's "may import" column)
ALLOWED = {
    "graph": {"graph", "gtsam", "numpy"},
    "network": {"network", "torch", "numpy"},
}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_source_files_import_only_the_standard_library_and_their_allowed_packages(package):
    for path in sorted((REPO_ROOT / package).rglob("*.py")):
        extra = {root for root in _imported_roots(path) if root not in sys.stdlib_module_names} - ALLOWED[package]
        assert not extra, f"{path.relative_to(REPO_ROOT)} imports {sorted(extra)}, beyond {sorted(ALLOWED[package])}"


@pytest.mark.parametrize("package,absent", [("graph", "torch"), ("network", "gtsam")])
def test_importing_every_module_does_not_load_forbidden_package(package, absent):
    # A fresh interpreter: indirect imports (through a third-party package) count too.
    code = (
        "import importlib, pkgutil, sys\n"
        f"import {package}\n"
        f"for m in pkgutil.walk_packages({package}.__path__, '{package}.'):\n"
        "    importlib.import_module(m.name)\n"
        f"print('{absent}' in sys.modules, 'hybrid_vio' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"], out.stdout + out.stderr
