"""The controller's docstrings, checked the way python-control's
``control/tests/docstrings_test.py`` checks its own.

Every public function, class and method of the controller's public modules has a
docstring; one with ``MIN_DOCUMENTED_PARAMETERS`` parameters or more has a numpydoc
``Parameters`` section naming each of them (read from :func:`inspect.signature`); module
docstrings stay short (derivations live in docs/model.md and docs/solver.md); and no
docstring quotes a measured figure (those live in docs/ and the benchmarks' output).
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
import re
import tokenize
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

import controller

MIN_DOCUMENTED_PARAMETERS = 4
MAX_MODULE_DOCSTRING_LINES = 15
# "~45 ms", "0.67 ms", "16–84 ms", "8× slower", "x faster", "150 µs": a measurement.
MEASURED = re.compile(
    r"~\s?\d[\d.]*\s?(?:ns|µs|us|ms|s|MiB|GiB)\b"
    r"|\b\d[\d.]*\s?(?:[–-]\s?\d[\d.]*\s?)?(?:ns|µs|us|ms)\b"
    r"|\b\d[\d.]*\s?[x×]\s(?:faster|slower)|\b[x×]\s?(?:faster|slower)\b"
)
_NAME = r"\*{0,2}[A-Za-z_]\w*"
_ENTRY = re.compile(rf"^({_NAME}(?:\s*,\s*{_NAME})*)\s*(?::.*)?$")


def _modules() -> list[ModuleType]:
    out = [controller]
    for info in pkgutil.walk_packages(controller.__path__, "controller."):
        if any(part.startswith("_") for part in info.name.split(".")):
            continue
        out.append(importlib.import_module(info.name))
    return out


MODULES = _modules()


def _public_callables() -> Iterator[tuple[str, Any]]:
    """(qualified name, object) of every public function, class and method defined in a
    public controller module."""
    for module in MODULES:
        for name, obj in vars(module).items():
            if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
                continue
            if inspect.isfunction(obj):
                yield f"{module.__name__}.{name}", obj
            elif inspect.isclass(obj):
                yield f"{module.__name__}.{name}", obj
                for attr, member in vars(obj).items():
                    if attr.startswith("_"):
                        continue
                    func = member.fget if isinstance(member, property) else member
                    func = getattr(func, "__func__", func)  # staticmethod, classmethod
                    if inspect.isfunction(func):
                        yield f"{module.__name__}.{name}.{attr}", func


CALLABLES = sorted(_public_callables(), key=lambda item: item[0])


def _parameters(func: Any) -> list[str]:
    names = []
    for p in inspect.signature(func).parameters.values():
        if p.name in ("self", "cls"):
            continue
        prefix = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "")
        names.append(prefix + p.name)
    return names


def _documented_parameters(doc: str) -> set[str] | None:
    """Names in the numpydoc ``Parameters`` section (None: no such section)."""
    lines = doc.splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.strip() == "Parameters" and set(lines[i + 1].strip()) == {"-"}:
            break
    else:
        return None
    names: set[str] = set()
    for k in range(i + 2, len(lines)):
        line = lines[k]
        if k + 1 < len(lines) and line.strip() and set(lines[k + 1].strip()) == {"-"}:
            break  # the next section
        if line and not line[0].isspace() and (m := _ENTRY.match(line)):
            names |= {n.strip() for n in m.group(1).split(",")}
    return names


def test_the_controller_has_public_modules_and_callables() -> None:
    assert len(MODULES) > 20 and len(CALLABLES) > 100


@pytest.mark.parametrize(("name", "obj"), CALLABLES, ids=[n for n, _ in CALLABLES])
def test_every_public_callable_has_a_docstring(name: str, obj: Any) -> None:
    doc = vars(obj).get("__doc__") if inspect.isclass(obj) else obj.__doc__
    # A dataclass without a docstring gets its signature as one: that does not count.
    assert doc and not doc.startswith(f"{obj.__name__}("), name


WITH_MANY = [
    (n, f)
    for n, f in CALLABLES
    if inspect.isfunction(f) and len(_parameters(f)) >= MIN_DOCUMENTED_PARAMETERS
]


@pytest.mark.parametrize(("name", "func"), WITH_MANY, ids=[n for n, _ in WITH_MANY])
def test_many_parameters_are_each_documented(name: str, func: Any) -> None:
    documented = _documented_parameters(inspect.getdoc(func) or "")
    assert documented is not None, f"{name}: no Parameters section"
    bare = {n.lstrip("*") for n in documented}
    missing = [p for p in _parameters(func) if p.lstrip("*") not in bare]
    assert missing == [], f"{name}: undocumented {missing}"


@pytest.mark.parametrize("module", MODULES, ids=[m.__name__ for m in MODULES])
def test_module_docstrings_are_short(module: ModuleType) -> None:
    doc = inspect.getdoc(module)
    assert doc, module.__name__
    assert len(doc.splitlines()) <= MAX_MODULE_DOCSTRING_LINES, module.__name__


def test_no_docstring_quotes_a_measured_figure() -> None:
    docs = [(m.__name__, inspect.getdoc(m) or "") for m in MODULES]
    docs += [(name, inspect.getdoc(obj) or "") for name, obj in CALLABLES]
    quoted = [f"{where}: {m.group(0)!r}" for where, d in docs for m in MEASURED.finditer(d)]
    assert quoted == []


def test_no_comment_or_docstring_of_the_controller_or_the_service_quotes_a_figure() -> None:
    root = Path(__file__).resolve().parents[1]
    quoted = []
    for path in sorted([*root.glob("controller/**/*.py"), *root.glob("service/**/*.py")]):
        where = path.relative_to(root)
        with path.open("rb") as f:
            for tok in tokenize.tokenize(f.readline):
                if tok.type == tokenize.COMMENT and (m := MEASURED.search(tok.string)):
                    quoted.append(f"{where}:{tok.start[0]}: {m.group(0)!r}")
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                for m in MEASURED.finditer(ast.get_docstring(node) or ""):
                    quoted.append(f"{where}:{getattr(node, 'lineno', 1)}: {m.group(0)!r}")
    assert quoted == []


@pytest.mark.parametrize(
    ("text", "measured"),
    [("took ~45 ms instead of ~3 ms", True), ("0.67 ms against 0.83 ms", True),
     ("p99 16–84 ms", True), ("~8× slower", True), ("3x faster", True), ("150 µs", True),
     ("a 24 h horizon of 5-minute steps", False), ("kW, °C, (B, T, 2)", False),
     ("most 64 buildings", False)],
)  # fmt: skip
def test_the_measured_figure_pattern(text: str, measured: bool) -> None:
    assert bool(MEASURED.search(text)) is measured
