"""Reproducible installs (issue #18, item 8): constraints.txt pins every dependency of
pyproject.toml at a version its range admits, torch at the local CPU wheel's 2.13.0, and
the Makefile and the Dockerfile install from it."""

from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]


def _pins() -> dict[str, Version]:
    out: dict[str, Version] = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version and name == canonicalize_name(name), line
            assert name not in out, f"{name} pinned twice"
            out[name] = Version(version)
    return out


def test_every_dependency_is_pinned_within_its_range() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in ("postgres", "dev"):
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    pins = _pins()
    for req in reqs:
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} has no pin in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), (req, pins[name])
    assert pins["torch"] == Version("2.13.0")
    assert len(pins) > len(reqs)  # what they require is pinned too


def test_makefile_and_dockerfile_install_from_the_constraints() -> None:
    makefile = (ROOT / "Makefile").read_text()
    assert "-e '.[dev,postgres]' -c constraints.txt" in makefile
    assert "tools/refresh_constraints.py" in makefile
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "constraints.txt" in dockerfile.split("COPY pyproject.toml")[1].split("\n")[0]
    assert "install '.[postgres]' -c constraints.txt" in dockerfile
