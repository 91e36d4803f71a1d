"""An in-process, synchronous ``httpx.Client`` over an ASGI app (no socket, no server).

``httpx.ASGITransport`` is asynchronous; the virtual gateway is a plain loop (the demo
runs it in a thread), so :class:`SyncASGITransport` runs each request on an event loop
kept in a worker thread (an ``anyio`` blocking portal) and hands back a fully read
response. The app's lifespan is not run: hooks such as the scheduler stay off, which is
what a driver that runs the cycle itself (the closed-loop test, the benchmark) wants.
"""

from __future__ import annotations

from contextlib import ExitStack
from typing import Any

import httpx
from anyio.from_thread import BlockingPortal, start_blocking_portal


class SyncASGITransport(httpx.BaseTransport):
    """``httpx.ASGITransport`` behind a synchronous interface; close it to stop the loop."""

    def __init__(self, app: Any) -> None:
        self._inner = httpx.ASGITransport(app=app)
        self._stack = ExitStack()
        self._portal: BlockingPortal = self._stack.enter_context(start_blocking_portal())

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        async def send() -> tuple[int, list[tuple[bytes, bytes]], bytes]:
            body = request.read()
            inner = httpx.Request(
                request.method, request.url, headers=request.headers, content=body
            )
            response = await self._inner.handle_async_request(inner)
            content = await response.aread()
            return response.status_code, response.headers.raw, content

        status, headers, content = self._portal.call(send)
        return httpx.Response(status, headers=headers, content=content, request=request)

    def close(self) -> None:
        self._stack.close()


def in_process_client(app: Any, base_url: str = "http://bldgctl.local") -> httpx.Client:
    """A client whose requests go straight to ``app``; use it as a context manager."""
    return httpx.Client(transport=SyncASGITransport(app), base_url=base_url)
