"""COP anomalies through the hourly cycle (``run_cycle``) on the fault scenarios' house and
database set-up (:mod:`tests.helpers.faults`): isolated hours in which the reported
heat-pump power heated nothing are counted in the run record's online update, and the
models learned around them keep describing the true house.

The heating here is smooth (a daily profile with small hour-to-hour noise, as a
thermostat or an MPC gives) rather than the fault scenarios' random powers: with powers
jumping by kilowatts every hour, the hourly-mean estimate of the boundary temperatures
alone is off by ~0.5 °C, and a single hour's missing heat hides in that noise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from controller.model.thermal import simulate_hours
from service.repo.telemetry import Sample
from tests.helpers.faults import F0, T0, TRUE, WEATHER, N, truth_mse


def _heating() -> torch.Tensor:
    """(N, 2) kW: heat pump on a daily profile plus noise, no backup."""
    gen = torch.Generator().manual_seed(2)
    h = torch.arange(N, dtype=torch.float64)
    noise = 0.3 * torch.randn(N, generator=gen, dtype=torch.float64)
    hp = (1.6 + torch.sin(2 * math.pi * h / 24) + noise).clamp(0.0, 3.0)
    return torch.stack([hp, torch.zeros_like(hp)], dim=-1)


def _telemetry(u_kw: torch.Tensor, no_heat: list[int]) -> list[Sample]:
    """5-minute samples of the true house; in the ``no_heat`` hours the reported heat-pump
    power delivered nothing."""
    delivered = u_kw.clone()
    delivered[no_heat, 0] = 0.0

    def fine(t: torch.Tensor) -> torch.Tensor:
        return t.repeat_interleave(12, dim=-2 if t.ndim == 3 else -1)

    x0 = torch.tensor([20.0], dtype=torch.float64)
    x = simulate_hours(TRUE, x0, fine(delivered[None]), fine(WEATHER.t_out_c),
                       fine(WEATHER.q_sol_wm2), dt_h=1 / 12)  # fmt: skip
    t_in = torch.cat([x0[:, None], x], dim=1)[0].numpy()
    return [
        (T0 + 300 * i, round(float(t_in[i]), 3), float(WEATHER.t_out_c[0, i // 12]),
         float(WEATHER.q_sol_wm2[0, i // 12]), float(u_kw[i // 12, 0]), 0.0, False)
        for i in range(12 * N)
    ]  # fmt: skip


def test_hours_that_heat_nothing_are_counted_and_kept_out(run_scenario: Any) -> None:
    u = _heating()
    strong = [h for h in range(F0 + 3, N - 24) if float(u[h, 0]) > 1.8]
    no_heat = strong[::14][:4]  # isolated: about a day apart
    assert len(no_heat) == 4 and min(np.diff(no_heat)) >= 12
    run = run_scenario(_telemetry(u, no_heat), range(F0 + 1, no_heat[-1] + 30, 3))
    counted = [
        o.learning["online_update"]["anomalous_hours"]
        for o in run.outcomes.values()
        if "online_update" in o.learning
    ]
    assert counted and max(counted) >= 2  # the 96-hour window holds several of them
    assert run.kinds(range(F0 + 1, N)) == {"mpc"}
    assert max(truth_mse(v.theta_state) for v in run.versions()) < 0.1
