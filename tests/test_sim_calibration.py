"""``bldgctl simulate --controller mpc`` calibrates θ_cost to the run's own prices
(controller.sim.calibration): with the peak free (``--w-d 0``) it plans with another
θ_cost than the defaults' and costs no more than with the θ_cost derived from the prices
(the one it used before), and a time-of-use tariff is calibrated and run too."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from typer.testing import CliRunner

from controller.kpis import CostWeights
from controller.sim.calibration import calibrate_sim_cost, calibration_problem_starts
from controller.sim.closed_loop import Environment
from controller.sim.controllers import default_cost_params
from controller.sim.house import load_house
from controller.sim.weather import load_weather
from service.cli.main import _register, app

HOUSE = load_house(None)


def _simulate(tmp_path: Path, name: str, *args: str) -> dict[str, object]:
    _register()
    out = tmp_path / name
    result = CliRunner().invoke(
        app, ["simulate", "--controller", "mpc", "--days", "3", "--warmup-hours", "0",
              "--out", str(out), *args],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    data: dict[str, object] = json.loads((out / "kpis.json").read_text("utf-8"))
    return data


def test_energy_only_tariff_gets_its_own_theta_cost_and_costs_no_more(tmp_path: Path) -> None:
    defaults = _simulate(tmp_path, "defaults")
    energy_only = _simulate(tmp_path, "wd0", "--w-d", "0")
    derived = default_cost_params(HOUSE, CostWeights(w_d=0.0)).to_dicts()[0]
    theta = ",".join(f"{derived[n]:.12g}" for n in ("O", "R1", "R2"))
    before = _simulate(tmp_path, "derived", "--w-d", "0", "--theta-cost", theta)
    cal_default = defaults["theta_cost"]
    cal_wd0 = energy_only["theta_cost"]
    assert isinstance(cal_default, dict) and isinstance(cal_wd0, dict)
    ratio = [cal_wd0[n] / cal_default[n] for n in ("O", "R1", "R2")]
    assert max(abs(np.log(ratio))) > np.log(1.2)  # a different θ_cost, not the defaults'
    kpis_wd0, kpis_before = energy_only["kpis"], before["kpis"]
    assert isinstance(kpis_wd0, dict) and isinstance(kpis_before, dict)
    assert kpis_wd0["cost_usd"] <= kpis_before["cost_usd"]
    assert kpis_wd0["backup_kwh"] < kpis_before["backup_kwh"]


def test_time_of_use_tariff_is_calibrated_against_its_mean_and_shape(tmp_path: Path) -> None:
    flat = _simulate(tmp_path, "flat")
    tou = _simulate(tmp_path, "tou", "--tariff", "day-night")
    assert flat["theta_cost"] != tou["theta_cost"]
    kpis = tou["kpis"]
    assert isinstance(kpis, dict) and np.isfinite(kpis["cost_usd"])


def test_calibration_problems_precede_the_first_hour_when_the_year_allows() -> None:
    assert calibration_problem_starts(240.0, 8, 12) == [132.0 + 12 * i for i in range(8)]
    assert calibration_problem_starts(10.0, 8, 12)[0] == 10.0  # too early: the days after
    year = load_weather("greensboro")
    env = Environment(year, HOUSE.schedule)
    u_max = torch.tensor([[HOUSE.p_hp_max_kw, HOUSE.p_bh_max_kw]], dtype=torch.float64)
    params, cop = HOUSE.thermal_params(), HOUSE.cop()
    start = default_cost_params(HOUSE, CostWeights())
    a = calibrate_sim_cost(params, env, CostWeights(w_d=0.0), u_max, 240.0, cop, [start])
    b = calibrate_sim_cost(params, env, CostWeights(w_d=0.0), u_max, 240.0, cop, [start])
    assert a.to_dicts() == b.to_dicts()  # deterministic
    assert all(v > 0 for v in a.to_dicts()[0].values())


def test_service_calibrates_to_the_posted_prices_in_force() -> None:
    from types import SimpleNamespace

    from service.cycle.hour_inputs import reward_weights_of

    flat = SimpleNamespace(
        weights=(0.2, 0.15, 0.0), plan_price_usd_per_kwh=None, prices_posted=False
    )
    assert reward_weights_of(flat).w_e == 0.15  # type: ignore[arg-type]
    posted = SimpleNamespace(
        weights=(0.2, 0.15, 0.0),
        plan_price_usd_per_kwh=np.array([0.05] * 12 + [0.45] * 12),
        prices_posted=True,
    )
    w = reward_weights_of(posted)  # type: ignore[arg-type]
    assert (w.w_c, w.w_d) == (0.2, 0.0) and abs(w.w_e - 0.25) < 1e-12
