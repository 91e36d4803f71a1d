"""Tariffs in the simulator: a day/night tariff moves the MPC's energy into the cheap
hours, and ``bldgctl simulate --tariff`` reports the shift and the cost gap to the oracle."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from controller.kpis import CostWeights
from controller.sim.controllers import default_cost_params, simulate_controller
from controller.sim.house import load_house
from controller.sim.tariffs import TariffError, cheap_hour_share, day_night, load_tariff
from controller.sim.weather import load_weather


def test_day_night_keeps_the_mean_price_and_files_are_checked(tmp_path: Path) -> None:
    prices = day_night(0.2)
    assert len(prices) == 24 and np.mean(prices) == pytest.approx(0.2)
    assert prices[3] < prices[12]
    good = tmp_path / "p.txt"
    good.write_text("\n".join(str(0.1 + 0.01 * h) for h in range(24)))
    loaded = load_tariff(str(good), 0.15)
    assert isinstance(loaded, tuple) and loaded[5] == pytest.approx(0.15)
    bad = tmp_path / "bad.json"
    bad.write_text("[0.1, 0.2]")
    with pytest.raises(TariffError, match="24 or 8760"):
        load_tariff(str(bad), 0.15)
    with pytest.raises(TariffError, match="day-night"):
        load_tariff("nightly", 0.15)


def test_mpc_shifts_energy_into_cheap_hours_under_a_day_night_tariff() -> None:
    house, weather = load_house(), load_weather()
    # A residential time-of-use tariff without a demand charge (w_d = 0): with the default
    # peak price, Eq. 7 (and so κ) may prefer not to build a night-time peak.
    tou = CostWeights(w_e=day_night(0.15), w_d=0.0)
    # One θ_cost for both (the price-derived one), so the shift is the tariff term's alone
    # (without a θ_cost the simulator calibrates one per tariff: tests/test_sim_calibration.py).
    derived = default_cost_params(house, CostWeights(w_e=0.15, w_d=0.0)).to_dicts()[0]
    house = replace(house, theta_cost=derived)
    shares = {}
    for name, weights in (("flat", CostWeights(w_e=0.15, w_d=0.0)), ("tou", tou)):
        result = simulate_controller("mpc", house, weather, 20, 1.0, weights)
        power = result.p_hp_kw[0] + result.p_bh_kw[0]
        shares[name] = cheap_hour_share(np.asarray(result.t_h[:-1]), power, tou.w_e)
    assert shares["tou"] > shares["flat"] + 0.03, shares


def test_cli_reports_the_shift_and_the_gap_to_the_oracle(tmp_path: Path) -> None:
    from service.cli.main import _register, app

    _register()
    args = ["simulate", "--compare", "mpc,oracle", "--tariff", "day-night", "--days", "1",
            "--warmup-hours", "0", "--start-day", "20", "--w-d", "0",
            "--out", str(tmp_path)]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "% of the energy in the cheap hours; cost gap to the oracle" in result.output
    bad = CliRunner().invoke(app, [*args[:4], "nope", *args[5:]])
    assert bad.exit_code == 2 and "--tariff" in bad.output
