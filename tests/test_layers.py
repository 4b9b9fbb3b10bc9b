"""The layers: each package imports only the layers below it (function-level imports included), and the
algorithm's core none of the distributed runtime's libraries."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("vgaifoso_core", "vgaifoso_demonstrators", "vgaifoso_experiments", "vgaifoso_reporting", "vgaifoso_cli",
        "services")
ALLOWED = {  # package -> the packages of ours it may import (itself aside)
    "vgaifoso_core": set(),
    "vgaifoso_demonstrators": {"vgaifoso_core"},
    "vgaifoso_experiments": {"vgaifoso_core"},
    "vgaifoso_reporting": {"vgaifoso_core", "vgaifoso_experiments"},
    "vgaifoso_cli": {"vgaifoso_core", "vgaifoso_demonstrators", "vgaifoso_experiments", "vgaifoso_reporting"},
    "services": set(OURS) - {"services"},
}
RUNTIME_LIBRARIES = ("ray", "redis", "prometheus_client", "msgpack")


def imported_roots(path: Path) -> set[str]:
    """The top-level names every import statement of a file names (relative imports: its own package)."""
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_imported_roots_by_hand(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os.path\nfrom . import x\nfrom vgaifoso_core.config import C\n"
                 "def g():\n    import ray\n    from services.cli import main\n")
    assert imported_roots(f) == {"os", "vgaifoso_core", "ray", "services"}


@pytest.mark.parametrize("package", OURS)
def test_each_layer_imports_only_the_layers_below(package):
    offending = []
    for path in sorted((REPO / package).rglob("*.py")):
        roots = imported_roots(path)
        for root in roots & (set(OURS) - {package} - ALLOWED[package]):
            offending.append(f"{path.relative_to(REPO)} imports {root}")
        if package == "vgaifoso_core":
            offending += [f"{path.relative_to(REPO)} imports {lib}" for lib in roots & set(RUNTIME_LIBRARIES)]
    assert offending == []


@pytest.mark.parametrize("package", OURS)
def test_relative_imports_name_modules_of_their_own_package(package):
    """A function-level import runs only when its function does: a module moved to another layer must
    not leave one behind that names it where it no longer is."""
    missing = []
    for path in sorted((REPO / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                here = path.parent / node.module.split(".")[0]
                if not (here.with_suffix(".py").is_file() or (here / "__init__.py").is_file()):
                    missing.append(f"{path.relative_to(REPO)}: from .{node.module}")
    assert missing == []
