"""Every error the API answers is a problem document, the database's included.

:class:`ServerErrorsAsProblems` sits around the routes (inside the request metrics, so
they count what it answers). An exception that reaches it before the response started
becomes ``application/problem+json`` instead of Starlette's ``500 text/plain``:

* a database error (:data:`UNAVAILABLE`: the database unreachable, locked past its busy
  timeout, a table or schema missing, a pool exhausted) is ``503`` with ``Retry-After``:
  the request may succeed once the database is back, and the daemon needs no restart for
  that (each request takes a connection from the pool, which drops dead ones);
* anything else is ``500`` with no detail of the failure (it is logged, with its
  traceback, under ``bldgctl.api``).
"""

from __future__ import annotations

import logging

from sqlalchemy import exc as sa_exc
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.problem import problem_response

log = logging.getLogger("bldgctl.api")
#: Seconds a client is told to wait after a 503 of the database.
RETRY_AFTER_S = 5
#: SQLAlchemy errors that mean "the database cannot serve now", not "this request is wrong".
UNAVAILABLE: tuple[type[BaseException], ...] = (
    sa_exc.OperationalError,
    sa_exc.InterfaceError,
    sa_exc.ProgrammingError,
    sa_exc.InternalError,
    sa_exc.DisconnectionError,
    sa_exc.TimeoutError,
    sa_exc.ResourceClosedError,
)


def database_unavailable_response(exc: BaseException) -> tuple[int, str, dict[str, str]]:
    """Status, detail and headers of the answer to a database error ``exc``."""
    return (
        503,
        f"the database is unavailable ({type(exc).__name__}); retry later",
        {"Retry-After": str(RETRY_AFTER_S)},
    )


class ServerErrorsAsProblems:
    """503 problem+json for a database error, 500 problem+json for any other exception."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def watch(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, watch)
        except Exception as exc:
            if started:
                raise  # too late to answer: the server closes the connection
            if isinstance(exc, UNAVAILABLE):
                status, detail, headers = database_unavailable_response(exc)
                log.warning("%s %s: database unavailable: %s", scope["method"],
                            scope["path"], type(exc).__name__)  # fmt: skip
                response = problem_response(status, detail, slug="unavailable", headers=headers)
            else:
                log.exception("%s %s failed", scope["method"], scope["path"])
                response = problem_response(
                    500, "internal error: the daemon's log has the details", slug="internal"
                )
            await response(scope, receive, send)
