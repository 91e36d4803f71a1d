"""A parameter the data cannot speak to is held at its physical default, so the plan does
not lean on it: η when the backup never ran (controller.learning.defaults, applied by the
initial fit), reported as not determined; with backup use, η is fitted."""

from __future__ import annotations

import torch

from controller.agent import hourly as agent
from controller.learning import HourlyData, RewardWeights
from controller.learning.defaults import DEFAULT_ETA, hold_unexcited_at_defaults
from controller.learning.synthetic import random_weather, reactive_thermostat
from controller.model.params import STATE_NAMES, ThermalParams
from service.cycle.planning.config import agent_config
from tests.helpers.cycle import fast_settings

TRUE = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.7, alpha=3.0)
HOURS = 96
ETA = STATE_NAMES.index("eta")


def _data(backup_kw: float) -> tuple[HourlyData, torch.Tensor]:
    w = random_weather(1, HOURS, seed=1)
    local_h = torch.arange(HOURS) % 24
    target = torch.where((local_h >= 6) & (local_h < 22), 21.0, 18.0).to(torch.float64)[None]
    x, u = reactive_thermostat(TRUE, w, target, p_bh_max_kw=backup_kw)
    noisy = x[:, :HOURS] + 0.05 * torch.randn(1, HOURS, generator=torch.Generator().manual_seed(2))
    data = HourlyData.create(t_in_c=noisy, t_out_c=w.t_out_c, q_sol_wm2=w.q_sol_wm2, u_kw=u)
    return data, target


def test_eta_without_backup_use_is_held_at_its_default_and_reported_undetermined() -> None:
    data, target = _data(backup_kw=0.0)
    assert float(data.u_kw[..., 1].sum()) == 0.0
    held, where = hold_unexcited_at_defaults(TRUE, data)
    assert bool(where[0]) and float(held.eta[0]) == DEFAULT_ETA
    assert torch.equal(held.stack()[:, :ETA], TRUE.stack()[:, :ETA])  # nothing else moves
    u_max = torch.tensor([[3.0, 6.0]], dtype=torch.float64)
    fit = agent.initial_fit(
        data, target, u_max, RewardWeights(), agent_config(fast_settings("sqlite://"))
    )
    assert float(fit.model.params.eta[0]) == DEFAULT_ETA
    eta = fit.identifiability[0]["eta"]
    assert eta["identified"] is False and eta["determined"] is False


def test_eta_with_backup_use_is_fitted_not_defaulted() -> None:
    data, target = _data(backup_kw=6.0)
    assert float(data.u_kw[..., 1].sum()) > 0.0
    _, where = hold_unexcited_at_defaults(TRUE, data)
    assert not bool(where[0])
    u_max = torch.tensor([[3.0, 6.0]], dtype=torch.float64)
    fit = agent.initial_fit(
        data, target, u_max, RewardWeights(), agent_config(fast_settings("sqlite://"))
    )
    assert float(fit.model.params.eta[0]) != DEFAULT_ETA
