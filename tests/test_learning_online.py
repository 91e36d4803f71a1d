"""The hourly online update and its held-out guard."""

from __future__ import annotations

import pytest
import torch
from numpy.testing import assert_allclose

from controller.learning import HourlyData, LearningError, OnlineConfig, online_update
from controller.learning.synthetic import Weather, random_actions, random_weather, simulate_data
from controller.model.params import ThermalParams
from controller.model.thermal import simulate_hours

HOURS = 24 * 6
TRUE = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)
# A plausible but wrong estimate, as after a poor initial fit.
OFF = ThermalParams.create(C=10.4, R_m=1.5, R_out=4.0, T_m=20.0, eta=0.665, alpha=3.0)
CFG = OnlineConfig(steps=10, lr=0.02)


def _weather_actions(seed: int = 3) -> tuple[Weather, torch.Tensor]:
    weather = random_weather(1, HOURS, seed=seed)
    return weather, random_actions(1, HOURS, seed=seed, p_hp_max_kw=1.5)


def _normal(seed: int = 3) -> HourlyData:
    weather, u = _weather_actions(seed)
    return simulate_data(TRUE, weather, u, noise_c=0.05, seed=seed)


def _with_window_open(start: int, stop: int, seed: int = 3) -> HourlyData:
    """The house loses heat fast while a window is open between hours start and stop."""
    weather, u = _weather_actions(seed)
    open_house = ThermalParams.create(C=8.0, R_m=1.5, R_out=0.7, T_m=20.0, eta=0.95, alpha=3.0)
    xs = [torch.tensor([20.0], dtype=torch.float64)]
    for k in range(HOURS - 1):
        p = open_house if start <= k < stop else TRUE
        s = slice(k, k + 1)
        xs.append(
            simulate_hours(p, xs[-1], u[:, s], weather.t_out_c[:, s], weather.q_sol_wm2[:, s])[:, 0]
        )
    noise = 0.05 * torch.randn(
        1, HOURS, generator=torch.Generator().manual_seed(seed), dtype=torch.float64
    )
    return HourlyData.create(
        t_in_c=torch.stack(xs, 1) + noise,
        t_out_c=weather.t_out_c,
        q_sol_wm2=weather.q_sol_wm2,
        u_kw=u,
    )


def _stuck_sensor(start: int, stop: int) -> HourlyData:
    data = _normal()
    t_in = data.t_in_c.clone()
    t_in[:, start:stop] = t_in[:, start]
    return HourlyData.create(
        t_in_c=t_in, t_out_c=data.t_out_c, q_sol_wm2=data.q_sol_wm2, u_kw=data.u_kw
    )


def test_good_update_is_accepted() -> None:
    result = online_update(OFF, _normal(), CFG)
    assert bool(result.accepted[0]), result.reasons
    assert result.reasons == ["accepted"]
    assert float(result.loss_after[0]) < float(result.loss_before[0])
    assert_allclose(result.params.stack().numpy(), result.candidate.stack().numpy())
    # The action-related parameters move toward the truth (the others need not: a lower
    # loss is not a closer parameter vector, the paper's Section 3.1).
    for name in ("C", "eta"):
        start, now, true = (float(getattr(p, name)[0]) for p in (OFF, result.params, TRUE))
        assert abs(now - true) < abs(start - true), name


@pytest.mark.parametrize(
    "data",
    [_with_window_open(40, 80), _stuck_sensor(30, 100)],
    ids=["window open for 40 h", "stuck sensor for 70 h"],
)
def test_damaging_update_is_rejected(data: HourlyData) -> None:
    result = online_update(TRUE, data, CFG)
    assert not bool(result.accepted[0])
    assert result.reasons[0].startswith("held-out loss worse")
    assert float(result.loss_after[0]) > float(result.loss_before[0])
    # The last good parameters stay, exactly.
    assert_allclose(result.params.stack().numpy(), TRUE.stack().numpy(), rtol=0, atol=0)


def test_per_building_accept_and_reject_in_one_batch() -> None:
    good, bad = _normal(), _with_window_open(40, 80)
    both = HourlyData(
        *(torch.cat([getattr(good, f), getattr(bad, f)]) for f in good.__dataclass_fields__)
    )
    last = ThermalParams.from_tensor(torch.cat([OFF.stack(), TRUE.stack()]))
    result = online_update(last, both, CFG)
    assert result.accepted.tolist() == [True, False]
    rows = result.per_building()
    assert rows[0]["accepted"] and not rows[1]["accepted"]
    assert rows[1]["params"] == TRUE.to_dicts()[0]
    alone = online_update(OFF, good, CFG)
    assert_allclose(result.params.stack().numpy()[0], alone.params.stack().numpy()[0], rtol=1e-12)


def test_masked_training_part_means_no_update() -> None:
    data = _normal()
    mask = torch.ones_like(data.mask)
    mask[:, : HOURS - 30] = False
    sparse = HourlyData.create(
        t_in_c=data.t_in_c,
        t_out_c=data.t_out_c,
        q_sol_wm2=data.q_sol_wm2,
        u_kw=data.u_kw,
        mask=mask,
    )
    result = online_update(OFF, sparse, CFG)
    assert not bool(result.accepted[0])
    assert result.reasons[0].startswith("too little data")
    assert_allclose(result.params.stack().numpy(), OFF.stack().numpy(), rtol=0, atol=0)


def test_masked_held_out_part_means_no_update() -> None:
    data = _normal()
    mask = torch.ones_like(data.mask)
    mask[:, -24:] = False  # only the hour before the held-out part is observed
    gappy = HourlyData.create(
        t_in_c=data.t_in_c,
        t_out_c=data.t_out_c,
        q_sol_wm2=data.q_sol_wm2,
        u_kw=data.u_kw,
        mask=mask,
    )
    result = online_update(OFF, gappy, CFG)
    assert not bool(result.accepted[0])
    assert result.reasons[0].startswith("no held-out data")


def test_window_too_short_is_an_error() -> None:
    with pytest.raises(LearningError, match=r"^window"):
        online_update(TRUE, _normal().take_hours(0, 25), CFG)
