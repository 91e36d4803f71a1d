"""The FastAPI application: ``create_app(settings)``.

Application state (``app.state``): ``settings``, ``engine``, ``sessionmaker``, ``metrics``,
``clock`` (every "now" of the API, :mod:`service.core.clock`), ``action_cache`` and
``principal_cache`` (in-process caches of ``/action`` and of key checks), ``scheduler``
(None until the hourly cycle sets one; ``/readyz`` reports it) and ``lifespan_hooks``: async context
managers ``hook(app)`` entered at start-up in order and exited at shutdown, so later
issues extend the daemon without editing this module.
"""

from __future__ import annotations

import logging
import os
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import AbstractAsyncContextManager, AsyncExitStack, asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from controller import __version__
from service.api.action_cache import ActionCache
from service.api.auth import verify_in_database
from service.api.auth_cache import PrincipalCache
from service.api.docs_page import install_docs
from service.api.fast_action import ActionFastPath
from service.api.logs import redact_keys_in_logs
from service.api.metrics import RequestMetricsMiddleware
from service.api.openapi_extra import install_openapi_extras
from service.api.problem import install_problem_handlers, problem_response, problem_responses
from service.api.rate_limit import RateLimiter
from service.api.routers import (
    action,
    away,
    buildings,
    cycle,
    discomfort,
    forecast,
    health,
    hold,
    params,
    prices,
    savings,
    telemetry,
)
from service.api.routers.dashboard import install as install_dashboard
from service.api.server_errors import ServerErrorsAsProblems
from service.core.clock import Clock, SystemClock
from service.core.metrics import Metrics
from service.core.settings import Settings
from service.db.engine import make_engine
from service.db.session import make_sessionmaker, session_scope
from service.repo.keys import create_key, has_operator_key

log = logging.getLogger("bldgctl.app")
LifespanHook = Callable[[FastAPI], AbstractAsyncContextManager[None]]
_PER_BUILDING = (
    telemetry, forecast, action, discomfort, params, cycle, hold, away, prices, savings,
)  # fmt: skip
# Documented errors (problem+json) of each group of routes; a route adds its own (415, 409).
# Any request may be 413 (BodyLimitMiddleware) or 503 (the database: server_errors), any
# authenticated one 401/403/422 and 429 (the per-key rate limit).
_ANY = problem_responses(413, 503)
_AUTHENTICATED = problem_responses(401, 403, 413, 422, 429)
_SCOPED = problem_responses(401, 403, 404, 413, 422, 429)
_SCOPED_PREFIX = "/v1/buildings/{building_id}"


class BldgctlApi(FastAPI):
    """FastAPI, with the ``/action`` fast path (:mod:`service.api.fast_action`) asked
    first, before FastAPI's own per-request work; None when ``action_fast_path`` is off."""

    fast_path: ActionFastPath | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        fast = self.fast_path
        if fast is not None:
            try:
                if await fast.answer(scope, receive, send):
                    return
            except Exception:
                # A bug in the fast path must not become uvicorn's 500 text/plain: it sends
                # nothing before it can answer, so the app answers (its errors are
                # problem+json).
                log.exception("the /action fast path failed; the app answers instead")
        await super().__call__(scope, receive, send)


class BodyLimitMiddleware:
    """413 for any request whose body is over the limit: at once when it declares its
    length, else as soon as the streamed (chunked) body passes the limit."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        detail = f"body larger than {self.max_bytes} bytes"
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                await problem_response(413, detail, slug="too-large")(scope, receive, send)
                return
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    # An HTTPException passes FastAPI's body reader unchanged and becomes
                    # a problem response in the app's handler.
                    raise StarletteHTTPException(413, detail)
            return message

        await self.app(scope, limited, send)


@asynccontextmanager
async def bootstrap_operator_key(app: FastAPI) -> AsyncIterator[None]:
    """With ``bootstrap_key_file`` set and no operator key stored, create one into that file.

    The key goes to a file readable by the owner only, never to the log.
    """
    settings: Settings = app.state.settings
    path = settings.bootstrap_key_file
    try:
        _bootstrap(app.state.sessionmaker, path)
    except SQLAlchemyError as exc:  # /readyz reports the database; do not die here
        log.warning("could not check for an operator key: %s", type(exc).__name__)
    yield


def _bootstrap(factory: sessionmaker[Session], path: Path | None) -> None:
    with session_scope(factory) as session:
        if not has_operator_key(session):
            if path is None:
                log.warning("no operator key yet: run `bldgctl keys create --role operator`")
            else:
                row, token = create_key(session, role="operator", label="bootstrap")
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
                with os.fdopen(fd, "w") as fh:
                    fh.write(token + "\n")
                log.warning("created bootstrap operator key id=%s in %s", row.id, path)


def create_app(
    settings: Settings | None = None,
    *,
    clock: Clock | None = None,
    lifespan_hooks: Sequence[LifespanHook] = (),
) -> FastAPI:
    """The daemon's API on the database of ``settings`` (default: from the environment).

    ``clock`` answers every "now" (default: the wall clock); the demo passes an
    accelerated one, tests a manual one.

    The database must already be migrated (``bldgctl db upgrade``; ``bldgctl serve`` does
    it at start-up). Operators get their first key from ``bldgctl keys create --role
    operator``, or from ``BLDGCTL_BOOTSTRAP_KEY_FILE``.
    """
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state = app.state
        state.action_cache.listen()  # again, after an earlier shutdown
        state.principal_cache.listen()
        # While the app runs (never through a disposed engine), a change notice reads
        # the changed buildings' answers again at the clock's time (tests replace it).
        state.action_cache.reload = lambda b, carry: action.load_action(
            state.sessionmaker, b, state.clock.now_ts(), carry, state.settings.setpoint_step_c
        )
        state.principal_cache.revalidate = lambda token: verify_in_database(
            state.sessionmaker, token
        )
        async with AsyncExitStack() as stack:
            for hook in list(app.state.lifespan_hooks):
                await stack.enter_async_context(hook(app))
            yield
        # Shut down: the caches stop hearing this process's changes (whoever disposes
        # the engine next must not have it reopened by a reload).
        app.state.action_cache.close()
        app.state.principal_cache.close()

    app = BldgctlApi(
        title="bldgctl",
        version=__version__,
        summary="Learning, physics-informed MPC for homes with a heat pump and backup heater.",
        lifespan=lifespan,
        docs_url=None,  # service.api.docs_page: Swagger UI from the installed package
        redoc_url=None,  # a CDN page
        responses=_ANY,
    )
    engine = make_engine(
        settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms,
        synchronous=settings.sqlite_synchronous,
    )  # fmt: skip
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    app.state.metrics = Metrics()
    app.state.clock = clock or SystemClock()
    # Served from memory for up to the TTLs; this process's writes invalidate at once.
    app.state.action_cache = ActionCache(
        ttl_s=settings.action.cache_ttl_s, max_entries=settings.action.cache_max_entries
    )
    app.state.action_cache.listen()
    app.state.principal_cache = PrincipalCache(ttl_s=settings.auth.cache_ttl_s)
    app.state.principal_cache.listen()
    app.state.scheduler = None
    app.state.rate_limiter = RateLimiter(settings.rate_limit.rps, settings.rate_limit.burst)
    app.state.lifespan_hooks = [bootstrap_operator_key, redact_keys_in_logs, *lifespan_hooks]

    install_problem_handlers(app)
    install_openapi_extras(app)  # the bearer scheme, links between operations
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    if settings.action.fast_path:
        app.fast_path = ActionFastPath(app.state)
    app.add_middleware(ServerErrorsAsProblems)  # 503/500 as problem+json, counted below
    app.add_middleware(RequestMetricsMiddleware, metrics=app.state.metrics)
    # Routes match in order of inclusion, one by one: the gateways' poll of /action,
    # by far the most frequent request, comes first (no other path overlaps it).
    per_building = (action, *(m for m in _PER_BUILDING if m is not action))
    app.include_router(action.make_router(single=False), prefix=_SCOPED_PREFIX, responses=_SCOPED)
    app.include_router(action.make_router(single=True), responses=_SCOPED)
    app.include_router(health.router)
    app.include_router(buildings.router, responses=_SCOPED)
    for module in per_building[1:]:
        app.include_router(
            module.make_router(single=False), prefix=_SCOPED_PREFIX, responses=_SCOPED
        )
    # With exactly one building, /action, /params, /discomfort-price, /telemetry (and
    # /forecast) serve it.
    for module in per_building[1:]:
        app.include_router(module.make_router(single=True), responses=_SCOPED)
    install_dashboard(app)  # /dashboard and its read-only /v1/dashboard JSON
    install_docs(app)
    return app
