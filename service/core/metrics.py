"""Prometheus metrics, one CollectorRegistry per app so several apps never collide.

The API counts requests on it (:mod:`service.api.metrics`); the hourly cycle observes
``cycle_duration`` and the parameter versions through ``app.state.metrics``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram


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
