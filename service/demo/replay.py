"""Closed loop on a manual clock: the hourly cycle run through ``POST …/cycle`` each hour.

For the closed-loop test and ``bench/closed_loop.py``: no scheduler and no waiting. Each
hour ``H`` the driver sets the clock to ``H``, lets the gateway post the rows so far and
the forecast, asks the daemon to run the cycle for ``H`` (timing the request), then moves
the clock to the end of the hour and lets the gateway run the house through it, applying
``/action``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from service.core.clock import ManualClock
from service.core.timeutil import iso
from service.demo.gateway_loop import GatewayError, VirtualGateway
from service.demo.house import HOUR_S


@dataclass(frozen=True)
class CycleRecord:
    """One hour's cycle as the API reported it, with the request's wall time (s)."""

    hour_ts: int
    source: str
    reason: str
    wall_s: float
    phases_s: dict[str, float] = field(default_factory=dict)
    learning: dict[str, Any] = field(default_factory=dict)


def run_cycle_request(
    gateway: VirtualGateway, building_id: str, hour_ts: int, operator_key: str
) -> CycleRecord:
    """``POST /v1/buildings/{id}/cycle?at=…`` for the hour ``hour_ts``, timed."""
    started = time.perf_counter()
    response = gateway.client.post(
        f"/v1/buildings/{building_id}/cycle",
        params={"at": iso(hour_ts)},
        headers={"Authorization": f"Bearer {operator_key}"},
    )
    wall = time.perf_counter() - started
    if response.status_code >= 400:
        raise GatewayError(f"POST cycle: HTTP {response.status_code} {response.text[:300]}")
    body: dict[str, Any] = response.json()
    action = body.get("action", body)
    return CycleRecord(
        hour_ts=hour_ts,
        source=str(body.get("source", action.get("source"))),
        reason=str(body.get("reason", action.get("reason", ""))),
        wall_s=wall,
        phases_s={k: float(v) for k, v in (body.get("phases_s") or {}).items()},
        learning=dict(body.get("learning") or {}),
    )


def run_hourly_loop(
    gateway: VirtualGateway,
    clock: ManualClock,
    *,
    building_id: str,
    operator_key: str,
    until_ts: int,
    on_hour: Callable[[CycleRecord], None] | None = None,
) -> list[CycleRecord]:
    """Run cycle and house hour by hour until the house reaches ``until_ts``."""
    records: list[CycleRecord] = []
    while gateway.house.now_ts < until_ts:
        hour = gateway.house.now_ts
        if hour % HOUR_S:
            raise ValueError(f"the house must stand at the top of an hour, not {iso(hour)}")
        clock.set(hour)
        gateway.prepare_hour()
        record = run_cycle_request(gateway, building_id, hour, operator_key)
        records.append(record)
        if on_hour is not None:
            on_hour(record)
        clock.set(hour + HOUR_S)  # the gateway reports the hour as it passes
        gateway.run_until(hour + HOUR_S)
    return records
