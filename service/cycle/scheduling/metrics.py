"""Prometheus observations of the cycle on the app's :class:`~service.core.metrics.Metrics`:
its duration, fallback hours and parameter versions per building."""

from __future__ import annotations

from prometheus_client import Counter
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from service.core.metrics import Metrics
from service.cycle.scheduling.runner import CycleOutcome
from service.db.models import ParamVersion

_ATTR = "_cycle_runs"


def _runs_counter(metrics: Metrics) -> Counter:
    # Registered once per app registry, on first use.
    counter = getattr(metrics, _ATTR, None)
    if counter is None:
        counter = Counter(
            "bldgctl_cycle_runs", "Hourly cycles run, by the source of the hour's plan.",
            ["source"], registry=metrics.registry,
        )  # fmt: skip
        setattr(metrics, _ATTR, counter)
    assert isinstance(counter, Counter)
    return counter


def observe(
    metrics: Metrics | None, outcome: CycleOutcome, factory: sessionmaker[Session] | None = None
) -> None:
    """Record one cycle: duration, plan source and (with ``factory``) the version count."""
    if metrics is None:
        return
    metrics.cycle_duration.observe(outcome.total_s)
    _runs_counter(metrics).labels(outcome.source).inc()
    if factory is not None:
        with factory() as session:
            count = session.scalar(  # the newest version number: one index lookup
                select(func.max(ParamVersion.version)).where(
                    ParamVersion.building_id == outcome.building_id
                )
            )
        metrics.param_versions.labels(outcome.building_id).set(int(count or 0))
