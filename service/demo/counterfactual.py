"""Counterfactuals: another controller on a copy of the house, on the same weather and days.

A :class:`Twin` is a fork of the :class:`~service.demo.house.SimulatedHouse` (same true
state, air and mass) driven in-process by any simulated controller of
:mod:`controller.sim.closed_loop` — the thermostat that made the history, or the oracle — so
its KPIs are comparable step for step with the house the daemon controls.
"""

from __future__ import annotations

from controller.kpis import CostWeights, Kpis
from controller.sim.closed_loop import Controller
from service.demo.house import STEP_S, SimulatedHouse


class Twin:
    """``controller`` acting on ``house`` (already forked) every ``period_h`` hours.

    The controller's target is the house's comfort schedule.
    """

    def __init__(self, house: SimulatedHouse, controller: Controller) -> None:
        every = round(controller.period_h * 3600 / STEP_S)
        if every < 1 or abs(every * STEP_S - controller.period_h * 3600) > 1e-6:
            raise ValueError(
                f"{controller.name}: period {controller.period_h} h is not whole steps"
            )
        self.house, self.controller, self.every = house, controller, every
        self._u: tuple[float, float] | None = None

    @property
    def name(self) -> str:
        return self.controller.name

    def step(self) -> None:
        """One 5-minute step; the controller acts at the first and on its period's boundaries
        (whole hours for an hourly controller)."""
        house = self.house
        if self._u is None or house.now_ts % (self.every * STEP_S) == 0:
            p_hp, p_bh = self.controller.act(
                house.observation(house.schedule_target_c(house.now_ts))
            )
            self._u = (float(p_hp[0]), float(p_bh[0]))
        house.step(*self._u)

    def run_until(self, ts: int) -> None:
        """Step until the twin's house reaches ``ts``."""
        while self.house.now_ts < ts:
            self.step()

    def kpis(self, weights: CostWeights) -> Kpis:
        """KPIs since the fork."""
        return self.house.kpis(weights)
