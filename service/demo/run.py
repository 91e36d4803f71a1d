"""``bldgctl serve --demo``: the daemon with a simulated house behind a virtual gateway.

1. Migrate the database (default ``./bldgctl-demo.db``) and create the building ``demo``
   (an existing one is reset) with an operator, a homeowner and a gateway key.
2. Simulate ``history_days`` days of the existing thermostat on the house (the example
   house, Greensboro weather) and post them through the telemetry ingest.
3. Run the hourly cycle once for the first hour: its initial fit learns θ_state from that
   history, so the daemon plans from the start.
4. Serve the API with an :class:`~service.core.clock.AcceleratedClock` (one simulated hour
   every ``speed_s_per_hour`` seconds) driving both the app and the hourly scheduler,
   while the virtual gateway runs in a thread: telemetry every 5 simulated minutes,
   ``/action`` applied. Once per simulated day it reports the cost so far next to the
   thermostat's on the same weather (a counterfactual house run in-process).

Ctrl-C sets the gateway's stop event first, then shuts the server down.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import httpx
import uvicorn
from fastapi import FastAPI
from pydantic_settings import BaseSettings

from controller.kpis import CostWeights, Kpis
from controller.sim.house import load_house
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import load_weather
from service.api.app import create_app
from service.api.scheduler_hook import scheduler_hook
from service.core.clock import AcceleratedClock, Clock, ManualClock
from service.core.settings import Settings
from service.core.timeutil import iso
from service.cycle.scheduling.runner import run_cycle
from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.models import Building
from service.db.session import make_sessionmaker
from service.demo.counterfactual import Twin
from service.demo.gateway_loop import Decision, GatewayError, VirtualGateway, run_with_clock
from service.demo.house import HOUR_S, STEP_S, SimulatedHouse, day_start_ts
from service.demo.setup import (
    DEMO_BUILDING_ID,
    DemoKeys,
    create_demo_building,
    create_demo_keys,
    post_thermostat_history,
    reset_building,
)
from service.demo.transport import in_process_client
from service.savings import SavingsUnavailableError, savings_report

log = logging.getLogger("bldgctl.demo")
DAY_S = 86_400
DEMO_DATABASE_URL = "sqlite:///./bldgctl-demo.db"
Echo = Callable[[str], None]


class DemoError(RuntimeError):
    """The demo could not be prepared (bad options, or the initial cycle failed)."""


@dataclass(frozen=True)
class DemoOptions:
    """Options of :func:`run_demo`.

    Attributes
    ----------
    speed_s_per_hour:
        Wall-clock seconds per simulated hour.
    history_days:
        Days of thermostat history simulated before the closed loop starts.
    start_day:
        Day of the weather year (1 = 1 January) at whose 00:00 the closed loop starts.
    building_id, house_file, weather:
        The demo building's id; the house file (default: the shipped example) and the
        weather (default: Greensboro TMY3).
    """

    speed_s_per_hour: float = 2.0
    history_days: float = 14.0
    start_day: int = 11
    building_id: str = DEMO_BUILDING_ID
    house_file: Path | None = None
    weather: str = "greensboro"


@dataclass
class DemoState:
    """What :func:`prepare_demo` made: the house at the start of the closed loop and more."""

    house: SimulatedHouse
    thermostat: ThermostatController  # the history's thermostat, in its final state
    keys: DemoKeys
    loop_start_ts: int
    loop_start_step: int  # index of the closed loop's first step in ``house.record``
    reset: bool


def demo_settings(settings: Settings, speed_s_per_hour: float = 2.0) -> Settings:
    """``settings`` for the demo, where not given explicitly: its own SQLite file; the
    scheduler polls the accelerated clock every 5 simulated minutes and runs only the
    newest due hour (a late plan for an hour that has passed would serve no one); no
    per-key rate limit (its gateway runs on the accelerated clock)."""

    def unless_given(model: BaseSettings, defaults: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in defaults.items() if k not in model.model_fields_set}

    cycle = {"poll_s": max(speed_s_per_hour / 12.0, 0.02), "catch_up_hours": 0}
    update = unless_given(settings, {"database_url": DEMO_DATABASE_URL})
    update["cycle"] = settings.cycle.model_copy(update=unless_given(settings.cycle, cycle))
    # The simulated gateway polls at the accelerated clock's pace, not a real one's.
    update["rate_limit"] = settings.rate_limit.model_copy(
        update=unless_given(settings.rate_limit, {"rps": 0.0})
    )
    return settings.model_copy(update=update)


def prepare_demo(settings: Settings, options: DemoOptions, echo: Echo) -> DemoState:
    """Steps 1–3 of the module docstring."""
    steps = options.history_days * DAY_S / STEP_S
    if options.history_days <= 0 or abs(steps - round(steps)) > 1e-9:
        raise DemoError(f"history days: need a positive number of 5-minute steps, got {steps}")
    if options.speed_s_per_hour <= 0:
        raise DemoError(f"speed: must be positive, got {options.speed_s_per_hour}")
    house_file, weather = load_house(options.house_file), load_weather(options.weather)
    engine = make_engine(settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    try:
        upgrade(engine)
        factory = make_sessionmaker(engine)
        existed = reset_building(engine, options.building_id)
        create_demo_building(factory, house_file, building_id=options.building_id)
        keys = create_demo_keys(factory, options.building_id)
    finally:
        engine.dispose()
    if existed:
        echo(f"demo: reset the existing building {options.building_id!r} (its data was deleted)")
    loop_start = day_start_ts(weather, options.start_day)
    history_start = loop_start - round(steps) * STEP_S
    house = SimulatedHouse(house_file, weather, history_start)
    echo(
        f"demo: simulating {options.history_days:g} days of thermostat history "
        f"({iso(history_start)} to {iso(loop_start)}) ..."
    )
    app = create_app(settings, clock=ManualClock(loop_start))
    try:
        with in_process_client(app) as client:
            gateway = VirtualGateway(
                client, house, key=keys.gateway, building_id=options.building_id
            )
            thermostat = post_thermostat_history(gateway, loop_start)
            gateway.prepare_hour()  # the forecast the first plan needs
        echo(f"demo: posted {gateway.stats.accepted} samples; initial fit (the first cycle) ...")
        started = time.perf_counter()
        outcome = run_cycle(
            app.state.sessionmaker,
            building_id=options.building_id,
            at_ts=loop_start,
            settings=settings,
            clock=ManualClock(loop_start + 60 * settings.cycle.minute),
        )
    finally:
        app.state.engine.dispose()
    took = time.perf_counter() - started
    echo(
        f"demo: first plan for {iso(loop_start)}: source {outcome.source}, "
        f"parameter version {outcome.param_version} ({took:.1f} s; {outcome.reason})"
    )
    return DemoState(house, thermostat, keys, loop_start, house.record.n_steps, existed)


class DemoGateway:
    """The virtual gateway thread of the demo, started and stopped by a lifespan hook."""

    def __init__(
        self,
        state: DemoState,
        *,
        base_url: str,
        clock: Clock,
        settings: Settings,
        building_id: str,
        echo: Echo,
    ) -> None:
        self.state, self.base_url, self.clock = state, base_url, clock
        self.building_id, self.echo = building_id, echo
        self.stop = threading.Event()
        self.thermostat = Twin(state.house.fork(), copy.deepcopy(state.thermostat))
        self._engine = make_engine(
            settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms
        )
        self._factory = make_sessionmaker(self._engine)
        self._thread: threading.Thread | None = None
        self.gateway: VirtualGateway | None = None

    @asynccontextmanager
    async def hook(self, app: FastAPI) -> AsyncIterator[None]:
        """Lifespan hook: the thread runs while the app does."""
        self._thread = threading.Thread(target=self._run, name="demo-gateway", daemon=True)
        self._thread.start()
        try:
            yield
        finally:
            self.stop.set()
            self._thread.join(timeout=30)
            self._engine.dispose()

    def _run(self) -> None:
        try:
            with httpx.Client(base_url=self.base_url, timeout=60) as client:
                self.gateway = VirtualGateway(
                    client, self.state.house, key=self.state.keys.gateway,
                    building_id=self.building_id, retries=8, stop=self.stop,
                )  # fmt: skip
                run_with_clock(self.gateway, self.clock, self.stop, on_step=self._on_step)
        except GatewayError as exc:
            if not self.stop.is_set():
                self.echo(f"demo: the virtual gateway stopped: {exc}")
        except Exception:  # a demo thread must say why it died, then let the server run
            log.exception("the virtual gateway failed")

    def weights(self) -> CostWeights:
        """The building's prices now (the homeowner may have changed w_c)."""
        with self._factory() as session:
            b = session.get(Building, self.building_id)
            if b is None:
                return CostWeights()
            return CostWeights(w_e=b.w_e, w_c=b.w_c, w_d=b.w_d)

    def _on_step(self, decision: Decision) -> None:
        house = self.state.house
        self.thermostat.run_until(house.now_ts)
        elapsed = house.now_ts - self.state.loop_start_ts
        if elapsed > 0 and elapsed % DAY_S == 0:
            self.echo(self.day_line(elapsed // DAY_S))

    def day_line(self, day: int) -> str:
        """One line: the closed loop's cost so far against the thermostat's, same weather."""
        weights, house = self.weights(), self.state.house
        ours = house.kpis(weights, start=self.state.loop_start_step)
        theirs = self.thermostat.kpis(weights)
        change = 100.0 * (ours.cost_usd / theirs.cost_usd - 1.0) if theirs.cost_usd else 0.0
        date = house.weather.timestamps([house.t_h(house.now_ts - 1)])[0].date()
        stats = self.gateway.stats if self.gateway else None
        hours = stats.hour_source if stats else {}
        planned = sum(s == "mpc" for s in hours.values())
        steps = stats.steps if stats else Counter[str]()
        local = 100.0 * steps["fallback"] / max(sum(steps.values()), 1)
        return (
            f"day {day} ({date}): cost so far ${ours.cost_usd:.2f}, thermostat "
            f"${theirs.cost_usd:.2f} ({change:+.1f} %); energy {ours.energy_kwh:.0f} vs "
            f"{theirs.energy_kwh:.0f} kWh; discomfort {ours.discomfort_degch:.1f} vs "
            f"{theirs.discomfort_degch:.1f} °C·h; MPC plans {planned}/{len(hours)} h, local "
            f"thermostat {local:.1f} % of the time (w_c ${weights.w_c:g}/°C·h); "
            f"{self.savings_words(ours, theirs)}"
        )

    def savings_words(self, ours: Kpis, theirs: Kpis) -> str:
        """The bill saving the savings report estimates (GET …/savings, from the daemon's
        data alone) next to the true one (the thermostat twin on the same weather)."""
        true_base = theirs.energy_cost_usd + theirs.peak_cost_usd
        true_pct = 100.0 * (1.0 - (ours.energy_cost_usd + ours.peak_cost_usd) / true_base)
        with self._factory() as session:
            b = session.get(Building, self.building_id)
            if b is None:
                return "no savings report"
            try:
                report = savings_report(
                    session, b, self.state.loop_start_ts, self.state.house.now_ts, "month"
                )
            except SavingsUnavailableError as exc:
                return f"savings report: {exc}"
        totals = report["totals"]
        if totals["savings_pct"] is None:
            return f"bill saving: not estimated yet, true {true_pct:.1f} %"
        band = totals["savings_pct_band"]
        shown = "" if band is None else f" [{band[0]:.1f}, {band[1]:.1f}]"
        return (
            f"bill saving: estimated {totals['savings_pct']:.1f} %{shown} by /savings, "
            f"true {true_pct:.1f} %"
        )


class _DemoServer(uvicorn.Server):
    """uvicorn's server, telling the gateway to stop as soon as a signal arrives."""

    def __init__(self, config: uvicorn.Config, on_exit: Callable[[], None]) -> None:
        super().__init__(config)
        self._on_exit = on_exit

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        self._on_exit()
        super().handle_exit(sig, frame)


def run_demo(settings: Settings, options: DemoOptions, echo: Echo) -> None:
    """Prepare the demo, then serve it until Ctrl-C (see the module docstring)."""
    settings = demo_settings(settings, options.speed_s_per_hour)
    state = prepare_demo(settings, options, echo)
    # The clock starts when the scheduler would have run the first hour, which is done.
    clock = AcceleratedClock(
        start_ts=state.loop_start_ts + 60 * settings.cycle.minute,
        speed=HOUR_S / options.speed_s_per_hour,
    )
    url = f"http://{settings.host}:{settings.port}"
    demo = DemoGateway(
        state, base_url=url, clock=clock, settings=settings, building_id=options.building_id,
        echo=echo,
    )  # fmt: skip
    app = create_app(settings, clock=clock, lifespan_hooks=[scheduler_hook(clock), demo.hook])
    bid = options.building_id
    echo(f"bldgctl demo on {url} — one simulated hour every {options.speed_s_per_hour:g} s")
    echo(f"  API docs:      {url}/docs   (Authorize with a key below)")
    echo(f"  dashboard:     {url}/dashboard")
    echo(f"  operator key:  {state.keys.operator}")
    echo(f"  homeowner key: {state.keys.homeowner}")
    echo(f"  the plan:      curl -H 'Authorization: Bearer <key>' {url}/v1/buildings/{bid}/action")
    echo(
        "  discomfort:    curl -X PUT -H 'Authorization: Bearer <homeowner key>' "
        "-H 'Content-Type: application/json' -d '{\"w_c_usd_per_degc_h\": 1.0}' "
        f"{url}/v1/buildings/{bid}/discomfort-price"
    )
    echo("  Ctrl-C stops the demo.")
    # Polling the accelerated clock, the scheduler skips polls while a cycle runs and
    # warns about each one; that is expected here.
    logging.getLogger("apscheduler.scheduler").setLevel(logging.ERROR)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=settings.log_level.lower(),
        access_log=False,
    )  # fmt: skip
    try:
        # uvicorn re-raises the signal after a graceful shutdown: Ctrl-C ends as SIGINT.
        _DemoServer(config, on_exit=demo.stop.set).run()
    finally:
        demo.stop.set()
        app.state.engine.dispose()
        days = (state.house.now_ts - state.loop_start_ts) / DAY_S
        echo(f"demo stopped after {days:.1f} simulated days of closed loop")
