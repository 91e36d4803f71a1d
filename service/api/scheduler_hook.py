"""The hourly scheduler in the API's lifespan: ``create_app(..., lifespan_hooks=[...])``
starts it with the app and stops it (after its running cycle) with the app."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool

from service.api.app import LifespanHook
from service.core.clock import Clock
from service.core.settings import Settings
from service.cycle.scheduling.scheduler import HourlyScheduler


def scheduler_hook(clock: Clock | None = None) -> LifespanHook:
    """A lifespan hook for ``create_app(..., lifespan_hooks=[...])`` that runs the
    scheduler on the app's database and sets ``app.state.scheduler``.

    ``clock`` defaults to ``app.state.clock``. With ``cycle.scheduler_enabled`` false the
    hook does nothing.
    """

    @asynccontextmanager
    async def hook(app: FastAPI) -> AsyncIterator[None]:
        settings: Settings = app.state.settings
        if not settings.cycle.scheduler_enabled:
            yield
            return
        scheduler = HourlyScheduler(
            app.state.sessionmaker, settings, clock or app.state.clock,
            minute=settings.cycle.minute, catch_up_hours=settings.cycle.catch_up_hours,
            metrics=app.state.metrics,
        )  # fmt: skip
        app.state.scheduler = scheduler
        scheduler.start()
        try:
            yield
        finally:
            await run_in_threadpool(scheduler.shutdown)

    return hook
