"""The test suite's own layout: a package whose modules share code only through
``tests.helpers`` (and fixtures through ``conftest``), with one hour constant."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent
MODULES = sorted(TESTS.glob("test_*.py"))


def _imported_modules(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.ImportFrom):  # relative: from . import x, from .x import y
            out.add("." * node.level + (node.module or ""))
        elif isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
    return out


def test_no_test_module_imports_another_or_conftest() -> None:
    assert MODULES
    offending = {
        path.name: sorted(
            m
            for m in _imported_modules(path)
            if m.split(".")[-1].startswith(("test_", "conftest")) or m.startswith(".")
        )
        for path in [*MODULES, *sorted((TESTS / "helpers").glob("*.py"))]
    }
    assert {name: mods for name, mods in offending.items() if mods} == {}


def test_no_module_defines_its_own_hour() -> None:
    defined = []
    for path in [*MODULES, *sorted((TESTS / "helpers").glob("*.py")), TESTS / "conftest.py"]:
        for node in ast.parse(path.read_text()).body:
            if (
                isinstance(node, ast.Assign)
                and isinstance(node.value, ast.Constant)
                and node.value.value == 3600
            ):
                defined.append(f"{path.name}:{node.lineno}")
    assert defined == []
