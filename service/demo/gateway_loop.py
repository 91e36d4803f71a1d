"""The virtual gateway: a simulated house that talks to bldgctl over its HTTP API.

Every 5 minutes of simulated time, at the step boundary ``T``, the gateway

1. at the start of an hour, posts a perfect hourly weather forecast for the next
   ``forecast_hours`` hours (the gateway stands in for a forecast provider, so the hourly
   cycle plans with the weather the house will see, as the oracle does);
2. reads ``GET …/action?at=T`` (revalidating with the ETag it holds) and decides:

   * ``mpc`` — the action carries planned powers: apply ``p_hp_kw`` and ``p_bh_kw``;
   * ``held`` — the answer is a fallback but the gateway holds an MPC plan, issued at
     most ``hold_plan_h`` hours ago, that covers this hour: apply that plan's powers for
     the hour. This covers the minutes between the top of the hour and the moment the
     scheduler has stored the new plan (and an hour the daemon was too busy to plan), as
     a real gateway keeps following its last plan for a while;
   * ``fallback`` — otherwise: a local reactive thermostat
     (:class:`controller.sim.thermostat.ThermostatController`) toward ``setpoint_c``, with
     backup heat only if ``backup_allowed``, nothing at all if ``hvac_mode`` is ``off``;

3. steps the house 5 minutes with those powers and posts the telemetry row (buffered:
   ``post_every_steps`` rows per request).

With ``field`` (:class:`controller.sim.field.FieldConditions`) it behaves as gateways do in
the field, with the same seeded faults as the in-process simulator: the forecast it posts
carries :class:`~controller.sim.field.ForecastErrors` (issued at the top of the hour); each
row is lost with :class:`~controller.sim.field.LostSamples`' probability; during a
:class:`~controller.sim.field.GatewayOutages` outage it makes no request at all, runs its
local thermostat on the last ``fallback_schedule`` it received (the hour's setpoint and
``backup_allowed``; the house's comfort schedule if it never got one) and buffers its
rows until the outage ends; and a ``setpoint`` gateway applies no power: its thermostat
follows ``setpoint_c`` whatever the source, with backup heat only if ``backup_allowed``
and nothing if ``hvac_mode`` is ``off`` — a Home Assistant climate entity. (The sensor
faults are the house's: :class:`service.demo.house.SimulatedHouse`.)

The client is any ``httpx.Client``: real HTTP to a running server, or
:func:`service.demo.transport.in_process_client` for the ASGI app in this process.
:func:`run_with_clock` paces the loop against a :class:`service.core.clock.Clock` (the demo);
:meth:`VirtualGateway.run_until` runs it as fast as possible (the test and benchmark,
which run the hourly cycle themselves between hours).
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import httpx
import numpy as np

from controller.sim.field import FieldConditions
from controller.sim.thermostat import ThermostatConfig, ThermostatController
from service.core.clock import Clock
from service.core.timeutil import iso, parse_aware
from service.demo.house import HOUR_S, STEP_S, Sample, SimulatedHouse

Mode = Literal["mpc", "held", "fallback", "setpoint", "outage"]
_RETRY_STATUS = frozenset({500, 502, 503, 504})


class GatewayError(RuntimeError):
    """The daemon refused a request, or could not be reached after the retries."""


class GatewayStoppedError(GatewayError):
    """The gateway was told to stop while waiting to retry a request."""


@dataclass(frozen=True)
class Decision:
    """What the gateway applies over the step starting at ``ts``."""

    ts: int
    mode: Mode
    p_hp_kw: float
    p_bh_kw: float
    source: str  # the daemon's answer: mpc | fallback
    reason: str


@dataclass
class GatewayStats:
    """Counters of a gateway run.

    ``hour_source`` maps each hour (start, epoch s) to the source of the last ``/action``
    answer read during it, i.e. whether the daemon had a plan for it in the end.
    """

    steps: Counter[str] = field(default_factory=Counter)
    hour_source: dict[int, str] = field(default_factory=dict)
    fallback_reasons: Counter[str] = field(default_factory=Counter)
    posted: int = 0
    accepted: int = 0
    duplicates: int = 0
    rejected: int = 0
    requests: int = 0
    lost: int = 0  # rows lost on the way (field conditions)

    def fallback_hour_share(self, since_ts: int | None = None) -> float:
        """Share of hours (from ``since_ts``) whose final answer was a fallback."""
        hours = [s for h, s in self.hour_source.items() if since_ts is None or h >= since_ts]
        return sum(s == "fallback" for s in hours) / len(hours) if hours else 0.0


class VirtualGateway:
    """A gateway for ``house`` posting to ``client`` (see the module docstring).

    Parameters
    ----------
    client:
        HTTP client whose base URL is the daemon's root.
    house:
        The simulated house it measures and drives.
    key:
        A gateway (or operator) API key for the building.
    building_id:
        The building; ``None`` uses the short paths (a daemon with one building).
    post_every_steps:
        Telemetry rows per request (1: every 5 minutes, like a live gateway).
    forecast_hours:
        Hours of forecast posted at each top of the hour.
    hold_plan_h:
        How many hours a held MPC plan may be followed while the daemon has none for the
        hour (0: never).
    retries:
        Retries of a request that failed to connect or got a 5xx answer.
    thermostat:
        Tuning of the local fallback thermostat.
    stop:
        Set to end the retries of a request at once (:class:`GatewayStoppedError`).
    field:
        Field conditions: forecast errors, lost rows, outages and the gateway mode (the
        module docstring); ``None``: a perfect gateway that applies powers.
    """

    def __init__(
        self,
        client: httpx.Client,
        house: SimulatedHouse,
        *,
        key: str,
        building_id: str | None = None,
        post_every_steps: int = 1,
        forecast_hours: int = 26,
        hold_plan_h: int = 3,
        retries: int = 5,
        thermostat: ThermostatConfig | None = None,
        stop: threading.Event | None = None,
        field: FieldConditions | None = None,
    ) -> None:
        if post_every_steps < 1 or forecast_hours < 1 or hold_plan_h < 0:
            raise ValueError("post_every_steps, forecast_hours ≥ 1 and hold_plan_h ≥ 0 needed")
        self.client, self.house = client, house
        self.base = "" if building_id is None else f"/v1/buildings/{building_id}"
        self.headers = {"Authorization": f"Bearer {key}"}
        self.post_every_steps, self.forecast_hours = post_every_steps, forecast_hours
        self.hold_plan_h, self.retries = hold_plan_h, retries
        self.stop = stop or threading.Event()
        self.thermostat = ThermostatController(house.u_max_kw, thermostat)
        self.stats = GatewayStats()
        self.field = field or FieldConditions()
        self._buffer: list[Sample] = []
        self._forecast_hour: int | None = None
        self._etag: str | None = None
        self._action: dict[str, Any] | None = None
        self._held: dict[str, Any] | None = None  # the newest MPC action read

    # --- HTTP ---------------------------------------------------------------------------
    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One request with bounded retries on connection errors and 5xx answers."""
        headers = {**self.headers, **kwargs.pop("headers", {})}
        for attempt in range(self.retries + 1):
            try:
                response = self.client.request(method, path, headers=headers, **kwargs)
            except httpx.TransportError as exc:
                if attempt == self.retries:
                    raise GatewayError(f"{method} {path}: {exc}") from exc
            else:
                self.stats.requests += 1
                if response.status_code not in _RETRY_STATUS or attempt == self.retries:
                    if response.status_code >= 400:
                        detail = response.text[:300]
                        raise GatewayError(f"{method} {path}: HTTP {response.status_code} {detail}")
                    return response
            if self.stop.wait(min(0.2 * 2**attempt, 5.0)):
                raise GatewayStoppedError(f"{method} {path}: stopped while retrying")
        raise GatewayError(f"{method} {path}: no answer")  # pragma: no cover (loop returns)

    def flush(self) -> None:
        """Post the buffered telemetry rows (JSON) and count what the daemon said."""
        rows, self._buffer = self._buffer, []
        self.post_samples(rows)

    def post_samples(self, rows: list[Sample]) -> None:
        """Post telemetry rows in one request and count what the daemon said."""
        if not rows:
            return
        answer = self.request("POST", f"{self.base}/telemetry", json={"samples": rows}).json()
        self.stats.posted += len(rows)
        self.stats.accepted += int(answer["accepted"])
        self.stats.duplicates += int(answer["duplicates"])
        self.stats.rejected += int(answer["rejected"])

    def post_forecast(self, hour_ts: int) -> None:
        """Post the perfect forecast for ``forecast_hours`` hours from ``hour_ts``."""
        hours = self.house.hourly_forecast(hour_ts, self.forecast_hours)
        errors = self.field.forecast
        if errors is not None:
            dt_out, factor = errors.draw(self.house.t_h(hour_ts), len(hours))
            q_sol = errors.irradiance(np.array([q for _, _, q in hours]), factor)
            hours = [
                (h, t + float(d), float(q))
                for (h, t, _), d, q in zip(hours, dt_out, q_sol, strict=True)
            ]
        body = {
            "issued_at": iso(hour_ts),
            "hours": [{"ts": iso(h), "t_out_c": t, "q_sol_wm2": q} for h, t, q in hours],
        }
        self.request("POST", f"{self.base}/forecast", json=body)
        self._forecast_hour = hour_ts

    def read_action(self, at_ts: int) -> dict[str, Any]:
        """The action valid at ``at_ts`` (a 304 reuses the body held for the same ETag)."""
        headers = {"If-None-Match": self._etag} if self._etag and self._action else {}
        response = self.request(
            "GET", f"{self.base}/action", params={"at": iso(at_ts)}, headers=headers
        )
        if response.status_code != 304:
            self._action = response.json()
            self._etag = response.headers.get("etag")
        assert self._action is not None  # a 304 is only asked for with a held body
        return self._action

    # --- the loop -----------------------------------------------------------------------
    def prepare_hour(self) -> None:
        """At the top of an hour: post the rows so far and the forecast (once per hour);
        nothing while cut off."""
        ts = self.house.now_ts
        if self.cut_off(ts):
            return
        hour = ts // HOUR_S * HOUR_S
        if self._forecast_hour != hour:
            self.flush()
            self.post_forecast(hour)

    def cut_off(self, ts: int | None = None) -> bool:
        """Whether the gateway is in an outage at ``ts`` (default: now)."""
        outages = self.field.outages
        ts = self.house.now_ts if ts is None else ts
        return outages is not None and outages.active(self.house.t_h(ts))

    def _local(self, setpoint: float, backup: bool, off: bool) -> tuple[float, float]:
        """The local thermostat's powers toward ``setpoint`` (kW)."""
        p_hp_arr, p_bh_arr = self.thermostat.act(self.house.observation(setpoint))
        p_hp = 0.0 if off else float(p_hp_arr[0])
        return p_hp, float(p_bh_arr[0]) if backup and not off else 0.0

    def _outage_step(self, ts: int) -> Decision:
        """Cut off: the last fallback_schedule's hour, else the house's comfort schedule."""
        hour = ts // HOUR_S * HOUR_S
        self.stats.hour_source[hour] = "outage"
        steps = [] if self._action is None else self._action.get("fallback_schedule", [])
        setpoint, backup = self.house.schedule_target_c(ts), True
        for entry in steps:
            if parse_aware(str(entry["ts"])) <= hour:
                setpoint, backup = float(entry["setpoint_c"]), bool(entry["backup_allowed"])
        p_hp, p_bh = self._local(setpoint, backup, False)
        return Decision(ts, "outage", p_hp, p_bh, "outage", "gateway cut off")

    def decide(self) -> Decision:
        """Read the action for the present step and choose the powers (module docstring)."""
        ts = self.house.now_ts
        if self.cut_off(ts):
            return self._outage_step(ts)
        if ts % HOUR_S == 0:
            self.prepare_hour()
        action = self.read_action(ts)
        source, reason = str(action["source"]), str(action.get("reason", ""))
        hour = ts // HOUR_S * HOUR_S
        self.stats.hour_source[hour] = source
        off = action.get("hvac_mode") == "off"
        if self.field.gateway == "setpoint":
            backup = bool(action.get("backup_allowed", True))
            p_hp, p_bh = self._local(float(action["setpoint_c"]), backup, off)
            return Decision(ts, "setpoint", p_hp, p_bh, source, reason)
        if source == "mpc" and action.get("p_hp_kw") is not None:
            self._held = action
            p_hp, p_bh = float(action["p_hp_kw"]), float(action.get("p_bh_kw") or 0.0)
            return Decision(ts, "mpc", 0.0 if off else p_hp, 0.0 if off else p_bh, source, reason)
        held = self._held_step(hour)
        if held is not None:
            return Decision(ts, "held", held[0], held[1], source, reason)
        setpoint = float(action["setpoint_c"])
        p_hp_arr, p_bh_arr = self.thermostat.act(self.house.observation(setpoint))
        p_hp = 0.0 if off else float(p_hp_arr[0])
        p_bh = float(p_bh_arr[0]) if action.get("backup_allowed", True) and not off else 0.0
        return Decision(ts, "fallback", p_hp, p_bh, source, reason)

    def apply(self, decision: Decision) -> Sample:
        """Step the house 5 minutes with the decided powers and queue its telemetry row."""
        if decision.ts != self.house.now_ts:
            raise ValueError(f"decision for {decision.ts} applied at {self.house.now_ts}")
        t_h = self.house.t_h(decision.ts)
        sample = self.house.step(decision.p_hp_kw, decision.p_bh_kw)
        self.stats.steps[decision.mode] += 1
        if decision.mode == "fallback":
            self.stats.fallback_reasons[decision.reason] += 1
        lost = self.field.lost
        if lost is not None and not lost.keep(t_h):
            self.stats.lost += 1
        else:
            self._buffer.append(sample)
        if len(self._buffer) >= self.post_every_steps and not self.cut_off():
            self.flush()
        return sample

    def step(self) -> Decision:
        """One 5-minute step: decide, then apply."""
        decision = self.decide()
        self.apply(decision)
        return decision

    def run_until(self, ts: int, on_step: Callable[[Decision], None] | None = None) -> None:
        """Step until the house reaches ``ts``, then post what is buffered."""
        while self.house.now_ts < ts:
            decision = self.step()
            if on_step is not None:
                on_step(decision)
        if not self.cut_off():
            self.flush()

    def _held_step(self, hour: int) -> tuple[float, float] | None:
        held = self._held
        if held is None or parse_aware(str(held["valid_from"])) < hour - self.hold_plan_h * HOUR_S:
            return None
        for entry in held.get("plan", []):
            if parse_aware(str(entry["ts"])) == hour and entry.get("p_hp_kw") is not None:
                return float(entry["p_hp_kw"]), float(entry.get("p_bh_kw") or 0.0)
        return None


def run_with_clock(
    gateway: VirtualGateway,
    clock: Clock,
    stop: threading.Event,
    *,
    on_step: Callable[[Decision], None] | None = None,
    poll_s: float = 0.05,
) -> None:
    """Run the gateway in step with ``clock`` until ``stop`` is set.

    The decision for the step ``[T, T + 5 min)`` is taken once the clock has reached
    ``T`` and applied (the house stepped, the row posted) once it has reached
    ``T + 5 min``; a gateway that fell behind catches up step by step.
    """
    decision: Decision | None = None
    while not stop.is_set():
        now = clock.now_ts()
        if decision is None and now >= gateway.house.now_ts:
            decision = gateway.decide()
            continue
        if decision is not None and now >= decision.ts + STEP_S:
            gateway.apply(decision)
            if on_step is not None:
                on_step(decision)
            decision = None
            continue
        stop.wait(poll_s)
    gateway.flush()
