"""Imitation learning (Eq. 6) on data from a reactive thermostat."""

from __future__ import annotations

import pytest
import torch
from numpy.testing import assert_allclose

from controller.learning import (
    HourlyData,
    ImitationConfig,
    LearningError,
    cut_windows,
    imitate,
    state_loss,
)
from controller.learning.synthetic import random_weather, reactive_thermostat
from controller.losses import imitation_loss
from controller.model.params import CostParams, ParamBounds, ThermalParams
from controller.mpc import mpc_plan

DAYS = 4
N = 24 * DAYS + 1
DT = torch.float64
TRUE = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)
INIT = ThermalParams.create(C=5.0, R_m=1.0, R_out=4.0, T_m=20.0, eta=0.7, alpha=2.0)
COST0 = CostParams.create(O=1.0, R1=0.1, R2=0.1)
U_MAX = torch.tensor([3.0, 3.0], dtype=DT)


def _history() -> tuple[HourlyData, torch.Tensor]:
    weather = random_weather(1, N, seed=3)
    h = torch.arange(N)
    target = torch.where((h % 24 >= 6) & (h % 24 < 22), 21.0, 18.0).to(DT)[None]
    x, u = reactive_thermostat(TRUE, weather, target)
    data = HourlyData.create(
        t_in_c=x[:, :N], t_out_c=weather.t_out_c, q_sol_wm2=weather.q_sol_wm2, u_kw=u
    )
    return data, target


DATA, TARGET = _history()


def test_imitation_lowers_eq6_and_stays_physical() -> None:
    cfg = ImitationConfig(epochs=20, lam=1.0, lr=0.05)
    result = imitate(DATA, TARGET, U_MAX, INIT, COST0, cfg)
    assert result.loss_total.shape == (21, 1)
    assert float(result.loss_total[-1, 0]) < 0.7 * float(result.loss_total[0, 0])
    assert float(result.loss_action[-1, 0]) < float(result.loss_action[0, 0])
    assert bool(result.within_bounds[0]) and result.violations == [[]]
    assert (result.cost.stack() > 0).all()
    assert result.windows.tolist() == [DAYS]


def test_losses_match_eq6_computed_independently() -> None:
    cfg = ImitationConfig(epochs=0, lam=0.3)
    result = imitate(DATA, TARGET, U_MAX, INIT, COST0, cfg)
    win = cut_windows(DATA, TARGET)
    p = ThermalParams.from_tensor(INIT.stack().expand(win.count, -1).clone())
    c = CostParams.create(O=[1.0] * win.count, R1=0.1, R2=0.1)
    lo = torch.zeros(win.count, 2, dtype=DT)
    plan = mpc_plan(
        p, c, win.x0_c, win.t_out_c, win.q_sol_wm2, win.x_target_c, lo, U_MAX.expand(win.count, 2)
    )
    ref = imitation_loss(plan.x, win.x_obs_c, plan.u, win.u_obs_kw, lam=0.3)
    # Eq. 6's action term over all planned hours (one building: same average).
    assert_allclose(float(result.loss_action[0, 0]), float(ref.action), rtol=1e-10)
    assert_allclose(
        float(result.loss_state[0, 0]), float(state_loss(INIT, DATA, 24)[0]), rtol=1e-12
    )


def test_fixed_state_learns_only_the_cost() -> None:
    cfg = ImitationConfig(epochs=5, fit_state=False)
    result = imitate(DATA, TARGET, U_MAX, TRUE, COST0, cfg)
    assert_allclose(result.params.stack().numpy(), TRUE.stack().numpy(), rtol=1e-12)
    assert not torch.allclose(result.cost.stack(), COST0.stack())
    assert_allclose(result.loss_state.numpy(), 0.0, atol=1e-20)


def test_unconstrained_kind_is_reported_not_hidden() -> None:
    cfg = ImitationConfig(epochs=3, kind="unconstrained")
    result = imitate(DATA, TARGET, U_MAX, INIT, COST0, cfg)
    inside = ParamBounds().contains(result.params)
    assert result.within_bounds.tolist() == inside.tolist()


def test_power_above_the_box_is_an_error_naming_the_field() -> None:
    with pytest.raises(LearningError, match=r"^p_bh_kw"):
        imitate(DATA, TARGET, torch.tensor([3.0, 1.0], dtype=DT), INIT, COST0)


def test_no_complete_window_is_an_error() -> None:
    mask = torch.ones_like(DATA.mask)
    mask[:, 12::20] = False
    gappy = HourlyData.create(
        t_in_c=DATA.t_in_c,
        t_out_c=DATA.t_out_c,
        q_sol_wm2=DATA.q_sol_wm2,
        u_kw=DATA.u_kw,
        mask=mask,
    )
    with pytest.raises(LearningError, match="no fully observed"):
        imitate(gappy, TARGET, U_MAX, INIT, COST0)
