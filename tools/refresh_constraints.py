"""Write ``constraints.txt``: the exact versions of bldgctl's dependencies, from an
environment where they are installed and tested.

    .venv/bin/python tools/refresh_constraints.py            # rewrite constraints.txt
    .venv/bin/python tools/refresh_constraints.py --check    # fail if it is out of date

It walks the requirements of ``pyproject.toml`` (the runtime dependencies, and the
``postgres`` and ``dev`` extras) through the installed distributions' own requirements
(markers evaluated for this interpreter), and pins each one reached at its installed
version: the closure of what bldgctl needs, not whatever else the environment holds
(``pip freeze``, restricted). torch is pinned at the version without its local label
(``2.13.0``, which the local CPU wheel ``2.13.0+cpu`` satisfies). The Makefile and the
Dockerfile install with ``-c constraints.txt``; to move to newer versions, upgrade them
in the environment, run the tests, then run this and commit the file.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "constraints.txt"
EXTRAS = ("postgres", "dev")
HEADER = """\
# Exact versions of bldgctl's dependencies (runtime, postgres and dev extras, and
# everything they require), as installed and tested. Installs use it as constraints:
#   pip install -e '.[dev,postgres]' -c constraints.txt    (the Makefile)
#   pip install '.[postgres]' -c constraints.txt           (the Dockerfile)
# Regenerate with `python tools/refresh_constraints.py` (see its docstring); never edit.
"""


def _wanted(req: Requirement, extras: set[str]) -> bool:
    if req.marker is None:
        return True
    env = dict(default_environment())
    return any(req.marker.evaluate({**env, "extra": e}) for e in (extras or {""}))


def closure(requirements: list[Requirement]) -> dict[str, str]:
    """{distribution name: installed version} of ``requirements`` and all they require."""
    pins: dict[str, str] = {}
    todo = [(r, set(r.extras)) for r in requirements]
    seen: set[tuple[str, frozenset[str]]] = set()
    while todo:
        req, extras = todo.pop()
        name = canonicalize_name(req.name)
        key = (name, frozenset(extras))
        if key in seen:
            continue
        seen.add(key)
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            raise SystemExit(f"{req.name} is required but not installed") from None
        pins[name] = dist.version.split("+")[0]
        for text in dist.requires or []:
            sub = Requirement(text)
            if _wanted(sub, extras):
                todo.append((sub, set(sub.extras)))
    return pins


def render() -> str:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in EXTRAS:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    pins = closure(reqs)
    pins.pop("bldgctl", None)
    return HEADER + "".join(f"{n}=={v}\n" for n, v in sorted(pins.items()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if the file is stale")
    args = parser.parse_args()
    text = render()
    if args.check:
        if OUT.read_text() != text:
            print("constraints.txt is out of date: run tools/refresh_constraints.py")
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)}: {text.count(chr(10)) - HEADER.count(chr(10))} pins")
    return 0


if __name__ == "__main__":
    sys.exit(main())
