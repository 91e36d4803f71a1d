"""The server process's runtime: uvloop + httptools when installed, the switch interval
of its settings, start-up objects frozen out of the garbage collector for the life of
the app."""

from __future__ import annotations

import asyncio
import gc
import importlib.util
import sys
from pathlib import Path

import pytest
from fastapi import FastAPI

from service.api.runtime import freeze_after_startup, set_switch_interval, uvicorn_options
from service.cli import serve
from service.core.settings import Settings


def test_uvicorn_gets_the_fast_loop_and_parser_when_installed() -> None:
    options = uvicorn_options()
    has_uvloop = importlib.util.find_spec("uvloop") is not None
    has_httptools = importlib.util.find_spec("httptools") is not None
    assert options["loop"] == ("uvloop" if has_uvloop else "asyncio")
    assert options["http"] == ("httptools" if has_httptools else "h11")


def test_freeze_after_startup_freezes_for_the_life_of_the_app() -> None:
    counts: list[int] = []

    async def run() -> None:
        async with freeze_after_startup(FastAPI()):
            counts.append(gc.get_freeze_count())

    asyncio.run(run())
    assert counts[0] > 1000  # the interpreter's start-up objects at least
    assert gc.get_freeze_count() == 0  # unfrozen at shutdown: collectable again


def test_serve_sets_the_switch_interval_of_its_settings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """run_server applies gil_switch_interval_s before serving (uvicorn itself stubbed)."""
    seen: list[float] = []
    monkeypatch.setattr(serve.uvicorn, "run", lambda *a, **k: seen.append(sys.getswitchinterval()))
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'x.db'}", gil_switch_interval_s=0.002)
    before = sys.getswitchinterval()
    try:
        serve.run_server(settings)
    finally:
        previous = set_switch_interval(before)
    assert seen == [pytest.approx(0.002)] and previous == pytest.approx(0.002)
    assert sys.getswitchinterval() == pytest.approx(before)
