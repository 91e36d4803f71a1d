"""Savings against the previous controller: the calibrated simulation of
controller.savings (exact on its own model, accurate in closed loop on a house it does not
model exactly) and GET /v1/buildings/{id}/savings (phases, shape, roles, w_c)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from functools import lru_cache
from typing import Any

import numpy as np
import pytest
import torch
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.kpis import CostWeights
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, discretise
from controller.savings import (
    MeteredSteps,
    calibrate_heat,
    figures,
    parameter_members,
    savings_pct_band,
    simulate_baseline,
)
from controller.sim.closed_loop import ClosedLoopResult, Environment, run_closed_loop
from controller.sim.controllers import build_controller
from controller.sim.house import load_house
from controller.sim.savings import estimate_run, steps_of_run
from controller.sim.simulator import TrueHouse
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import load_weather
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.settings import Settings
from service.repo.params import add_param_version
from service.repo.plans import save_plan
from service.repo.telemetry import add_samples
from tests.helpers.api import BUILDING, auth

THETA = {"C": 3.0, "R_m": 1.5, "R_out": 4.0, "T_m": 20.0, "eta": 0.99, "alpha": 3.0}
W = CostWeights(w_e=0.15, w_c=0.2, w_d=0.8)


def _model_run(q_kw: np.ndarray, hours: int, seed: int = 0) -> MeteredSteps:
    """The thermostat on the one-node model itself with a known hourly heat q (no noise)."""
    rng = np.random.default_rng(seed)
    n = hours * 12
    t_out = 2.0 + 4.0 * np.sin(np.arange(n) * 2 * np.pi / 288) + rng.normal(0, 0.2, n)
    q_sol = np.clip(400 * np.sin((np.arange(n) % 288 - 72) * np.pi / 144), 0, None)
    params = ThermalParams.from_dicts([THETA])
    lin = discretise(params, torch.as_tensor(t_out)[None], torch.as_tensor(q_sol)[None],
                     5 / 60, DEFAULT_COP)  # fmt: skip
    a, bu, f = lin.A.numpy()[0], lin.Bu.numpy()[0], lin.f.numpy()[0]
    g = bu[:, 1] / THETA["eta"]
    target = np.where((np.arange(n) // 12) % 24 >= 6, 21.0, 18.0)
    thermo = ThermostatController(np.array([[3.0, 6.0]]))
    t, temps, p = 20.0, np.zeros(n), np.zeros((n, 2))
    for k in range(n):
        temps[k] = t
        hp, bh = thermo.act_on(np.array([t]), float(target[k]))
        p[k] = hp[0], bh[0]
        t = a[k] * t + bu[k] @ p[k] + f[k] + g[k] * q_kw[k // 12]
    return MeteredSteps(
        t_in_c=temps, t_out_c=t_out, q_sol_wm2=q_sol, p_hp_kw=p[:, 0], p_bh_kw=p[:, 1],
        target_c=target, away=np.zeros(n, dtype=bool), price_usd_per_kwh=np.full(n, 0.15),
        day=np.arange(n) // 288,
    )  # fmt: skip


def test_calibration_recovers_the_unmodelled_heat() -> None:
    hours = 48
    q = 0.3 + 0.2 * np.sin(np.arange(hours) * 2 * np.pi / 24)
    steps = _model_run(q, hours)
    got = calibrate_heat(steps, ThermalParams.from_dicts([THETA]))[0]
    # The boundary readings are 3-sample means: a small error where the temperature bends.
    assert np.median(np.abs(got[1:-1] - q[1:-1])) < 0.05


def test_on_its_own_model_the_baseline_is_the_metered_thermostat() -> None:
    hours = 72
    q = 0.3 + 0.2 * np.sin(np.arange(hours) * 2 * np.pi / 24)
    steps = _model_run(q, hours, seed=1)
    base = simulate_baseline(steps, ThermalParams.from_dicts([THETA]), (3.0, 6.0))
    everything = np.ones(steps.n_steps, dtype=bool)
    metered = figures(steps, steps.p_hp_kw, steps.p_bh_kw, steps.t_in_c, everything, 0.8)
    est = figures(steps, base.p_hp_kw, base.p_bh_kw, base.t_in_c, everything, 0.8)
    assert est.energy_kwh[0] == pytest.approx(metered.energy_kwh[0], rel=0.01)
    # The daily peaks hinge on when a backup stage trips: a few per cent.
    assert est.bill_usd[0] == pytest.approx(metered.bill_usd[0], rel=0.03)


def test_bill_demand_charge_band_and_away() -> None:
    steps = _model_run(np.full(24, 0.3), 24)
    all_ = np.ones(steps.n_steps, dtype=bool)
    p = (steps.p_hp_kw, steps.p_bh_kw, steps.t_in_c)
    energy_only = figures(steps, *p, all_, 0.0)
    with_peak = figures(steps, *p, all_, 1.0)
    peak = float(np.max((steps.p_hp_kw + steps.p_bh_kw).reshape(24, 12).mean(axis=1)))
    assert with_peak.bill_usd[0] - energy_only.bill_usd[0] == pytest.approx(peak)
    assert energy_only.bill_usd[0] == pytest.approx(0.15 * energy_only.energy_kwh[0])
    wide = figures(steps, *p, all_, 0.0, comfort_band_c=10.0)
    assert wide.discomfort_degc_h[0] == 0.0 < energy_only.discomfort_degc_h[0]
    # Away: being warmer than the target costs nothing.
    warm = MeteredSteps(**{**steps.__dict__, "target_c": np.full(steps.n_steps, 10.0),
                           "away": np.ones(steps.n_steps, dtype=bool)})  # fmt: skip
    assert figures(warm, *p, all_, 0.0).discomfort_degc_h[0] == 0.0


def test_parameter_members_and_band() -> None:
    params, labels = parameter_members(THETA, {"C": 0.1, "R_out": None, "alpha": float("inf")})
    assert labels == ("nominal", "C+", "C-")
    assert params.C.tolist() == pytest.approx([3.0, 3.3, 2.7])
    lo, hi = savings_pct_band(100.0, 80.0, 5.0) or (0.0, 0.0)
    assert lo < 20.0 < hi
    assert savings_pct_band(0.0, 1.0, 0.0) is None


@lru_cache(maxsize=1)
def _runs() -> tuple[ClosedLoopResult, ClosedLoopResult, Any]:
    house = load_house()
    truth = TrueHouse.from_houses([house])
    env = Environment(load_weather(), house.schedule)
    thermo = run_closed_loop(truth, env, ThermostatController(truth.u_max_kw), 15, 7)
    mpc = run_closed_loop(truth, env, build_controller("mpc", [house], truth, env, W), 19, 3)
    return thermo, mpc, house


def test_closed_loop_estimate_is_within_3_points_of_the_true_saving() -> None:
    thermo, mpc, house = _runs()
    # The true baseline: the same house under the thermostat on the same days (19–21).
    t_steps = steps_of_run(thermo, W)
    same_days = t_steps.day >= t_steps.day[0] + 4
    true_bill = figures(t_steps, t_steps.p_hp_kw, t_steps.p_bh_kw, t_steps.t_in_c, same_days,
                        W.w_d).bill_usd[0]  # fmt: skip
    est = estimate_run(mpc, W, house.theta_state, (house.p_hp_max_kw, house.p_bh_max_kw),
                       {"C": 0.05, "R_out": 0.05})  # fmt: skip
    actual = float(est.actual.bill_usd[0])
    true_pct = 100 * (true_bill - actual) / true_bill
    assert true_pct > 5  # the MPC saves, so the estimate has something to find
    assert abs(est.savings_pct - true_pct) < 3.0
    assert est.savings_pct_band is not None
    lo, hi = est.savings_pct_band
    assert lo <= est.savings_pct <= hi


# --- the API -------------------------------------------------------------------------

EPOCH = 1_672_531_200  # 2023-01-01 00:00 UTC: the simulation clock's origin, in UTC
BASE = "/v1/buildings/house-1"


def _ts(t_h: float) -> int:
    return EPOCH + round(t_h * 3600)


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock(_ts(22 * 24))


@pytest.fixture
def app(settings: Settings, clock: ManualClock) -> Iterator[FastAPI]:
    application = create_app(settings, clock=clock)
    yield application
    application.state.engine.dispose()


def _post(app: FastAPI, result: ClosedLoopResult, until_h: float | None = None) -> None:
    tel = result.telemetry
    rows = [
        (_ts(t), float(tel.t_in_c[0, k]), float(tel.t_out_c[0, k]), float(tel.q_sol_wm2[0, k]),
         float(tel.p_hp_kw[0, k]), float(tel.p_bh_kw[0, k]), False)
        for k, t in enumerate(result.t_h[:-1]) if until_h is None or t < until_h
    ]  # fmt: skip
    with app.state.sessionmaker() as s:
        add_samples(s, building_id="house-1", samples=rows, received_ts=rows[-1][0])
        s.commit()


@pytest.fixture
def keys(client: TestClient, app: FastAPI, make_key: Callable[..., str]) -> dict[str, str]:
    op = make_key("operator")
    body = {**BUILDING, "timezone": "UTC", "p_hp_max_kw": 3.0, "p_bh_max_kw": 6.0}
    assert client.post("/v1/buildings", json=body, headers=auth(op)).status_code == 201
    return {"operator": op, "homeowner": make_key("homeowner", "house-1"),
            "gateway": make_key("gateway", "house-1")}  # fmt: skip


def _learn_and_take_over(app: FastAPI) -> None:
    thermo, mpc, _ = _runs()
    _post(app, thermo, until_h=19 * 24 - 24)  # days 15–18 (clock days 14–17): thermostat
    _post(app, mpc)  # days 19–21: bldgctl
    with app.state.sessionmaker() as s:
        ident = {"C": {"rel_se": 0.05}, "R_out": {"rel_se": 0.05}, "summary": "test"}
        add_param_version(s, building_id="house-1", theta_state=THETA, reason="test",
                          identifiability=ident)  # fmt: skip
        save_plan(s, building_id="house-1", hour_ts=_ts(18 * 24), source="mpc", setpoint_c=21.0,
                  p_hp_kw=1.0, p_bh_kw=0.0, steps=[], reason="test")  # fmt: skip
        s.commit()


def test_savings_report_phases_shape_and_roles(
    client: TestClient, app: FastAPI, keys: dict[str, str]
) -> None:
    home = auth(keys["homeowner"])
    frm, to = "2023-01-15T00:00:00Z", "2023-01-22T00:00:00Z"
    r = client.get(f"{BASE}/savings", params={"from": frm, "to": to}, headers=home)
    assert r.status_code == 409  # no learned model yet
    _learn_and_take_over(app)
    r = client.get(f"{BASE}/savings", params={"from": frm, "to": to}, headers=home)
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["building_id"], body["period"], body["currency"]) == ("house-1", "day", "USD")
    assert "IPMVP Option D" in body["method"]
    periods = body["periods"]
    assert [p["start"][:10] for p in periods] == [f"2023-01-{d}" for d in range(15, 22)]
    assert periods[0]["start"] == "2023-01-15T00:00:00+00:00"
    assert [p["phase"] for p in periods] == ["baseline_history"] * 4 + ["controlled"] * 3
    assert all(p["baseline"] is None and p["savings_pct"] is None for p in periods[:4])
    for p in periods[4:]:
        assert set(p["baseline"]) == {"bill_usd", "energy_kwh", "backup_kwh",
                                      "discomfort_degc_h"}  # fmt: skip
        lo, hi = p["savings_pct_band"]
        assert lo <= p["savings_pct"] <= hi
        assert p["savings_usd"] == pytest.approx(p["baseline"]["bill_usd"] - p["bill_usd"],
                                                 abs=0.02)  # fmt: skip
    totals = body["totals"]
    assert totals["bill_usd"] == pytest.approx(sum(p["bill_usd"] for p in periods[4:]), abs=0.05)
    assert body["bias_corrected"] and body["history_error"]["days"] >= 2
    # The estimate is that of the closed-loop test: within 3 points of the true saving.
    thermo, _, _ = _runs()
    t_steps = steps_of_run(thermo, W)
    same_days = t_steps.day >= t_steps.day[0] + 4
    true_bill = figures(t_steps, t_steps.p_hp_kw, t_steps.p_bh_kw, t_steps.t_in_c, same_days,
                        W.w_d).bill_usd[0]  # fmt: skip
    true_pct = 100 * (true_bill - totals["bill_usd"]) / true_bill
    assert abs(totals["savings_pct"] - true_pct) < 3.0
    # A new discomfort price re-prices nothing.
    assert client.put(f"{BASE}/discomfort-price", json={"w_c_usd_per_degc_h": 2.0},
                      headers=home).status_code == 200  # fmt: skip
    again = client.get(f"{BASE}/savings", params={"from": frm, "to": to}, headers=home).json()
    assert again["totals"] == totals
    # A window after the takeover: controlled days only, the same figures per day.
    later = client.get(f"{BASE}/savings", params={"from": "2023-01-20T00:00:00Z", "to": to},
                       headers=home).json()  # fmt: skip
    assert [p["phase"] for p in later["periods"]] == ["controlled"] * 2
    assert later["periods"][0]["bill_usd"] == periods[5]["bill_usd"]
    assert later["periods"][0]["baseline"]["bill_usd"] == pytest.approx(
        periods[5]["baseline"]["bill_usd"], rel=0.03
    )
    # Months: one period holding both phases.
    month = client.get(f"{BASE}/savings", params={"from": frm, "to": to, "period": "month"},
                       headers=auth(keys["operator"])).json()  # fmt: skip
    assert [p["phase"] for p in month["periods"]] == ["mixed"]
    assert month["periods"][0]["start"] == "2023-01-01T00:00:00+00:00"
    assert month["totals"]["savings_usd"] == pytest.approx(totals["savings_usd"], abs=0.05)


def test_no_band_without_standard_errors_or_history(
    client: TestClient, app: FastAPI, keys: dict[str, str]
) -> None:
    _, mpc, _ = _runs()
    _post(app, mpc)  # controlled days only: no thermostat history
    with app.state.sessionmaker() as s:
        add_param_version(s, building_id="house-1", theta_state=THETA, reason="operator")
        save_plan(s, building_id="house-1", hour_ts=_ts(18 * 24), source="mpc", setpoint_c=21.0,
                  p_hp_kw=1.0, p_bh_kw=0.0, steps=[], reason="test")  # fmt: skip
        s.commit()
    params = {"from": "2023-01-19T00:00:00Z", "to": "2023-01-22T00:00:00Z"}
    body = client.get(f"{BASE}/savings", params=params, headers=auth(keys["homeowner"])).json()
    assert not body["bias_corrected"] and body["history_error"] is None
    assert body["totals"]["savings_pct"] is not None and body["totals"]["savings_pct_band"] is None


def test_savings_refusals(client: TestClient, keys: dict[str, str]) -> None:
    home = auth(keys["homeowner"])
    assert client.get(f"{BASE}/savings", headers=auth(keys["gateway"])).status_code == 403
    backwards = {"from": "2023-01-20T00:00:00Z", "to": "2023-01-19T00:00:00Z"}
    r = client.get(f"{BASE}/savings", params=backwards, headers=home)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "from"
    r = client.get(f"{BASE}/savings", params={"period": "week"}, headers=home)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "period"
    r = client.get(f"{BASE}/savings", params={"from": "2023-01-20"}, headers=home)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "from"


def test_simulate_reports_the_estimate_next_to_the_true_thermostat_run(tmp_path: Any) -> None:
    import json

    from typer.testing import CliRunner

    from service.cli.main import _register, app

    _register()
    out = tmp_path / "cmp"
    args = ["simulate", "--compare", "thermostat,mpc", "--days", "3", "--start-day", "19"]
    result = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert result.exit_code == 0, result.output
    item = json.loads((out / "comparison.json").read_text())["savings_estimate"]["mpc"]
    assert item["true_pct"] > 5 and abs(item["estimated_pct"] - item["true_pct"]) < 3.0
    assert "savings of mpc's bill: estimated" in result.stderr


def test_the_api_imports_no_simulator() -> None:
    """The savings router keeps the daemon's start-up free of the simulator (pvlib)."""
    import subprocess
    import sys

    code = "import sys, service.api.app; print('pvlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
