"""The server process's runtime: uvloop + httptools when installed, start-up objects
frozen out of the garbage collector for the life of the app."""

from __future__ import annotations

import asyncio
import gc
import importlib.util

from fastapi import FastAPI

from service.api.runtime import freeze_after_startup, uvicorn_options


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
