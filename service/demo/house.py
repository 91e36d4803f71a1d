r"""The true house of the demo, stepped 5 minutes at a time on the service's clock.

:class:`controller.sim.simulator.HouseSimulator` needs its number of steps up front; the demo
and the closed-loop runs are open-ended and interleave the house with HTTP requests, so
:class:`SimulatedHouse` runs it in chunks (a day each by default), carrying the full true
state — air and, if modelled, the thermal mass — from one chunk to the next.

Clocks: the weather clock ``t_h`` counts hours from 00:00 on 1 January of the weather
year in the weather file's standard time (``WeatherYear.timestamps``); the service counts
integer UTC epoch seconds. With ``epoch_ts`` the epoch second of ``t_h = 0`` in ``year``,

.. math:: t_h = (ts - \mathrm{epoch\_ts}) / 3600.

Telemetry row ``k`` follows the simulator's convention: the indoor temperature measured
(with sensor noise) at ``ts_k``, the weather at ``ts_k`` and the powers applied over
``[ts_k, ts_k + 5 min)``. The record of true temperatures and applied powers feeds
:func:`controller.kpis.kpis_from_series`, scored against the house's comfort schedule.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controller.kpis import CostWeights, Kpis, kpis_from_series
from controller.sim.closed_loop import Environment, Observation
from controller.sim.field import FieldConditions
from controller.sim.house import House
from controller.sim.simulator import SIM_DT_H, HouseSimulator, Telemetry, TrueHouse
from controller.sim.weather import NOMINAL_YEAR, WeatherYear, day_start_h
from controller.units import HOUR_S
from service.core.timeutil import iso

STEP_S = 300
FloatArray = NDArray[np.float64]
#: One telemetry sample as the API takes it (``ts`` ISO 8601 with an offset).
Sample = dict[str, str | float]


@dataclass
class HouseRecord:
    """What happened since the record started: N steps, N + 1 boundaries.

    ``t_h`` and ``t_in_c`` (true air temperature, °C) are at the step boundaries;
    ``p_hp_kw`` and ``p_bh_kw`` are the powers applied over each step.
    """

    t_h: list[float] = field(default_factory=list)
    t_in_c: list[float] = field(default_factory=list)
    p_hp_kw: list[float] = field(default_factory=list)
    p_bh_kw: list[float] = field(default_factory=list)

    @property
    def n_steps(self) -> int:
        return len(self.p_hp_kw)


def weather_epoch_ts(weather: WeatherYear, year: int = NOMINAL_YEAR) -> int:
    """Epoch seconds of the weather clock's ``t_h = 0``: 00:00 on 1 January of ``year`` in
    the weather file's standard time."""
    return int(weather.timestamps([0.0], year=year)[0].timestamp())


def day_start_ts(weather: WeatherYear, day: int, year: int = NOMINAL_YEAR) -> int:
    """Epoch seconds of 00:00 on day-of-year ``day`` (1 = 1 January) of the weather clock."""
    return weather_epoch_ts(weather, year) + int(day_start_h(day) * HOUR_S)


class SimulatedHouse:
    """One true house from ``start_ts`` (a 5-minute boundary), stepped on demand.

    Parameters
    ----------
    house:
        The house file (θ_state, limits, COP, simulator options, comfort schedule).
    weather:
        The weather year; its standard-time offset fixes ``epoch_ts``.
    start_ts:
        Epoch seconds of the first step.
    t_in0_c:
        Initial air temperature (°C); default: the comfort target at ``start_ts``. The
        thermal mass, if any, starts at θ_state ``T_m``.
    year:
        Calendar year the weather clock is placed in.
    chunk_steps:
        Steps simulated per chunk.
    field:
        Field conditions (:mod:`controller.sim.field`); the house applies their sensor faults
        (noise in place of the house file's, rounding), the gateway the others.
    """

    def __init__(
        self,
        house: House,
        weather: WeatherYear,
        start_ts: int,
        *,
        t_in0_c: float | None = None,
        year: int = NOMINAL_YEAR,
        chunk_steps: int = 288,
        field: FieldConditions | None = None,
    ) -> None:
        if start_ts % STEP_S:
            raise ValueError(f"start_ts: must be a 5-minute boundary, got {start_ts}")
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps: must be ≥ 1, got {chunk_steps}")
        self.house, self.weather, self.field = house, weather, field
        self.truth = TrueHouse.from_houses([house])
        self.env = Environment(weather, house.schedule)
        self.epoch_ts = weather_epoch_ts(weather, year)
        self.start_ts, self.chunk_steps = int(start_ts), chunk_steps
        self.k = 0  # steps taken since start_ts
        self._chunk = 0
        t0 = self.schedule_target_c(start_ts) if t_in0_c is None else float(t_in0_c)
        self._sim = self._new_chunk(self.truth.initial_state(np.array([t0]))[0])
        self.record = HouseRecord()
        self._record_boundary()

    # --- clocks -------------------------------------------------------------------------
    @property
    def now_ts(self) -> int:
        """Epoch seconds of the next step's start (the present boundary)."""
        return self.start_ts + STEP_S * self.k

    def t_h(self, ts: int | float) -> float:
        """Weather-clock hours of epoch seconds ``ts``."""
        return (float(ts) - self.epoch_ts) / HOUR_S

    def schedule_target_c(self, ts: int) -> float:
        """The house's comfort target (°C) at ``ts``."""
        return float(self.env.schedule.at_hours([self.t_h(ts)])[0])

    # --- state --------------------------------------------------------------------------
    @property
    def true_state(self) -> FloatArray:
        """(n,) true state now: air (and mass) temperature, °C. Privileged."""
        return self._sim.state[0].copy()

    def measured_t_in_c(self) -> float:
        """The indoor temperature the thermostat reports now (with sensor noise), °C."""
        return float(self._sim.measured_t_in_c()[0])

    @property
    def u_max_kw(self) -> FloatArray:
        """(1, 2) heat-pump and backup power limits, kW."""
        return self.truth.u_max_kw

    def observation(self, target_c: float) -> Observation:
        """What a simulated controller sees now, with target ``target_c``."""
        sim, j = self._sim, self._sim.k
        return Observation(
            step=self.k,
            t_h=self.t_h(self.now_ts),
            ts=self.weather.timestamps([self.t_h(self.now_ts)])[0],
            t_in_c=np.array([self.measured_t_in_c()]),
            t_out_c=np.array([sim.t_out_c[j]]),
            q_sol_wm2=np.array([sim.q_sol_wm2[j]]),
            target_c=float(target_c),
            env=self.env,
            true_state=sim.state.copy(),
            history=self._telemetry,
        )

    # --- stepping -----------------------------------------------------------------------
    def step(self, p_hp_kw: float, p_bh_kw: float) -> Sample:
        """Apply powers (clipped to the limits) for 5 minutes; the telemetry row it made."""
        sim, j = self._sim, self._sim.k
        ts = self.now_ts
        measured = self.measured_t_in_c()
        u = sim.step(float(p_hp_kw), float(p_bh_kw))[0]
        self.k += 1
        if sim.k >= sim.n_steps:  # the chunk is used up: the next one starts here
            self._chunk += 1
            self._sim = self._new_chunk(sim.state[0])
        self.record.p_hp_kw.append(float(u[0]))
        self.record.p_bh_kw.append(float(u[1]))
        self._record_boundary()
        return {
            "ts": iso(ts),
            "t_in_c": round(measured, 4),
            "t_out_c": round(float(sim.t_out_c[j]), 4),
            "q_sol_wm2": round(max(float(sim.q_sol_wm2[j]), 0.0), 4),
            "p_hp_kw": float(u[0]),
            "p_bh_kw": float(u[1]),
        }

    def fork(self) -> SimulatedHouse:
        """An independent copy in the same state whose record starts now (counterfactuals)."""
        twin = copy.deepcopy(self)
        twin.record = HouseRecord()
        twin._record_boundary()
        return twin

    # --- weather ahead and scores -------------------------------------------------------
    def hourly_forecast(self, hour_ts: int, hours: int) -> list[tuple[int, float, float]]:
        """Perfect forecast: (hour start, mean °C, mean W/m²) of ``hours`` hours from ``hour_ts``.

        The means are over the 5-minute values the simulator will hold in each hour, as in
        :meth:`controller.sim.closed_loop.Environment.hourly_forecast`.
        """
        if hour_ts % HOUR_S:
            raise ValueError(f"hour_ts: must be the start of an hour, got {hour_ts}")
        fc = self.env.hourly_forecast(self.t_h(hour_ts), hours)
        return [
            (hour_ts + HOUR_S * i, float(t), max(float(q), 0.0))
            for i, (t, q) in enumerate(zip(fc.t_out_c, fc.q_sol_wm2, strict=True))
        ]

    def kpis(self, weights: CostWeights, start: int = 0, stop: int | None = None) -> Kpis:
        """KPIs of recorded steps ``start … stop − 1`` (true temperatures, house schedule)."""
        rec = self.record
        stop = rec.n_steps if stop is None else stop
        if not 0 <= start < stop <= rec.n_steps:
            raise ValueError(f"kpis: need 0 ≤ start < stop ≤ {rec.n_steps}, got {start}, {stop}")
        t_h = np.asarray(rec.t_h[start : stop + 1])
        return kpis_from_series(
            t_h,
            np.asarray(rec.t_in_c[start : stop + 1]),
            self.env.schedule.at_hours(t_h),
            np.asarray(rec.p_hp_kw[start:stop]),
            np.asarray(rec.p_bh_kw[start:stop]),
            SIM_DT_H,
            weights,
        )

    # --- internals ----------------------------------------------------------------------
    def _new_chunk(self, state: FloatArray) -> HouseSimulator:
        # A fresh noise stream per chunk; the same seed would repeat the noise every day.
        seeds = tuple(s + 104_729 * self._chunk for s in self.truth.seeds)
        truth = dataclasses.replace(self.truth, seeds=seeds)
        sim = HouseSimulator(
            truth, self.weather, self.t_h(self.now_ts), self.chunk_steps, float(state[0]),
            SIM_DT_H,
        )  # fmt: skip
        sim.z[:, 0] = state  # carry the mass node too, not only the air
        if self.field is not None:
            self.field.prepare_sensor(sim)
        return sim

    def _record_boundary(self) -> None:
        self.record.t_h.append(self.t_h(self.now_ts))
        self.record.t_in_c.append(float(self._sim.state[0, 0]))

    def _telemetry(self) -> Telemetry:
        return self._sim.telemetry()
