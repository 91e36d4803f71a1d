"""Prometheus metrics, one CollectorRegistry per app so several apps never collide.

The hourly cycle observes ``cycle_duration`` through ``app.state.metrics``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.types import ASGIApp, Message, Receive, Scope, Send


@dataclass
class Metrics:
    """The app's metrics; every name is prefixed ``bldgctl_``."""

    registry: CollectorRegistry = field(default_factory=CollectorRegistry)

    def __post_init__(self) -> None:
        reg = self.registry
        self.requests = Counter(
            "bldgctl_http_requests", "HTTP requests by route template and status.",
            ["method", "route", "status"], registry=reg,
        )  # fmt: skip
        self.request_seconds = Histogram(
            "bldgctl_http_request_duration_seconds", "HTTP request duration by route.",
            ["route"], registry=reg,
        )  # fmt: skip
        self.ingest_samples = Counter(
            "bldgctl_ingest_samples", "Telemetry samples by outcome.",
            ["outcome"], registry=reg,
        )  # fmt: skip
        self.cycle_duration = Histogram(
            "bldgctl_cycle_duration_seconds", "Duration of the hourly learn-and-plan cycle.",
            registry=reg, buckets=(0.1, 0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600),
        )  # fmt: skip
        self.fallback_actions = Counter(
            "bldgctl_fallback_actions", "Actions served from the fallback (no MPC plan).",
            registry=reg,
        )  # fmt: skip
        self.action_fast_answers = Counter(
            "bldgctl_action_fast_answers", "GET /action answered from memory before routing.",
            registry=reg,
        )  # fmt: skip
        self.param_versions = Gauge(
            "bldgctl_parameter_versions",
            "Parameter versions published per building (its newest version number; "
            "compaction deletes old rows, not this count).",
            ["building"], registry=reg,
        )  # fmt: skip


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
