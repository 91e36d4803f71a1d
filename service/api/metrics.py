"""Request metrics of the API: counts and durations by route template, on the app's
:class:`~service.core.metrics.Metrics`.
"""

from __future__ import annotations

import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.core.metrics import Metrics


def route_template(scope: Scope) -> str:
    """The matched route's template (``/v1/buildings/{building_id}/action``), else unmatched.

    Rebuilt from the path and its parameters: routes of included routers may carry only
    their own part of the template.
    """
    if scope.get("route") is None:
        return "unmatched"
    segments = str(scope.get("path", "")).split("/")
    names: dict[str, Any] = {str(v): k for k, v in scope.get("path_params", {}).items()}
    return "/".join(f"{{{names[s]}}}" if s in names else s for s in segments)


class RequestMetricsMiddleware:
    """Counts requests and their duration by route *template* (bounded cardinality)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            template = route_template(scope)
            self.metrics.requests.labels(scope["method"], template, str(status["code"])).inc()
            self.metrics.request_seconds.labels(template).observe(time.perf_counter() - started)
