"""Identifiability: Fisher standard errors, null spaces, bounds, the JSON and the words."""

from __future__ import annotations

import json

import numpy as np
import torch
from numpy.testing import assert_allclose

from controller.learning import HourlyData, identifiability, predict, summarise
from controller.learning.synthetic import Weather, random_actions, random_weather, simulate_data
from controller.model.params import STATE_NAMES, ThermalParams

HOURS = 24 * 5
TRUE = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)
IDX = {n: j for j, n in enumerate(STATE_NAMES)}


def _data(*, solar: bool = True, backup: bool = True, noise_c: float = 0.05) -> HourlyData:
    weather = random_weather(1, HOURS, seed=6)
    if not solar:
        weather = Weather(weather.t_out_c, torch.zeros_like(weather.q_sol_wm2))
    u = random_actions(1, HOURS, seed=6, p_hp_max_kw=1.5, p_bh_on=0.3)
    if not backup:
        u[..., 1] = 0.0
    return simulate_data(TRUE, weather, u, noise_c=noise_c, seed=6)


def test_well_excited_data_give_small_relative_errors() -> None:
    rep = identifiability(TRUE, _data())
    assert rep.identified.all()
    assert (rep.rel_se < 0.1).all()
    assert not rep.at_bound.any()
    assert int(rep.n_transitions[0]) == HOURS - 1


def test_matches_an_independent_finite_difference_fisher() -> None:
    data = _data()
    rep = identifiability(TRUE, data)
    theta = TRUE.stack()[0].numpy()

    def resid(t: np.ndarray) -> np.ndarray:
        p = ThermalParams.from_tensor(torch.as_tensor(t, dtype=torch.float64)[None])
        return predict(p, data, 24).residual_c[0].numpy()

    r = resid(theta)
    jac = np.empty((r.size, 6))
    for j in range(6):
        h = 1e-6 * max(abs(theta[j]), 1.0)
        e = np.zeros(6)
        e[j] = h
        jac[:, j] = (resid(theta + e) - resid(theta - e)) / (2 * h)
    sigma2 = r @ r / (r.size - 6)
    # The windows' residuals are correlated: Bartlett-weighted autocorrelation within
    # each 24-transition window inflates the variance.
    win = np.arange(r.size) // 24
    vif = 1.0
    for lag in range(1, 24):
        same = win[lag:] == win[:-lag]
        vif += 2 * (1 - lag / 24) * float((r[lag:] * r[:-lag])[same].sum() / (r @ r))
    assert vif > 1.2  # independent residuals would give 1
    cov = sigma2 * max(vif, 1.0) * np.linalg.inv(jac.T @ jac)
    ref = np.sqrt(np.diag(cov)) / np.abs(theta)
    assert_allclose(rep.rel_se[0].numpy(), ref, rtol=1e-5)
    assert_allclose(float(rep.variance_inflation[0]), vif, rtol=1e-9)
    assert_allclose(float(rep.sigma2_c2[0]), sigma2, rtol=1e-10)


def test_alpha_without_sun_and_eta_without_backup_are_not_identified() -> None:
    rep = identifiability(TRUE, _data(solar=False, backup=False))
    for name in ("alpha", "eta"):
        assert not bool(rep.identified[0, IDX[name]])
        assert torch.isinf(rep.rel_se[0, IDX[name]])
    for name in ("C", "R_m", "R_out", "T_m"):
        assert bool(rep.identified[0, IDX[name]]), name
    row = rep.to_json()[0]
    assert row["alpha"]["rel_se"] is None and row["eta"]["rel_se"] is None
    json.dumps(rep.to_json(), allow_nan=False)  # strict JSON
    text = rep.summary()
    assert "eta and alpha are poorly identified" in text
    assert "backup heater never ran" in text and "no sunshine" in text


def test_poorly_excited_house_is_flagged() -> None:
    weather = random_weather(1, HOURS, seed=6)
    u = torch.zeros(1, HOURS, 2, dtype=torch.float64)
    u[..., 0] = 0.8  # a heat pump that never modulates
    data = simulate_data(TRUE, weather, u, noise_c=0.05, seed=6)
    rep = identifiability(TRUE, data)
    poor = [n for n in STATE_NAMES if not bool(rep.identified[0, IDX[n]])]
    assert "C" in poor and "R_m" in poor
    assert "the house has not been excited enough" in rep.summary()


def test_parameter_at_bound_is_reported() -> None:
    at = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.05, alpha=0.0)
    rep = identifiability(at, _data())
    flags = dict(zip(STATE_NAMES, rep.at_bound[0].tolist(), strict=True))
    assert flags == {
        "C": False,
        "R_m": False,
        "R_out": False,
        "T_m": False,
        "eta": True,
        "alpha": True,
    }
    assert "eta and alpha sit at a physical bound" in rep.summary()


def test_noise_floor_keeps_noiseless_data_honest() -> None:
    rep = identifiability(TRUE, _data(noise_c=0.0))
    assert_allclose(rep.sigma2_c2.numpy(), 0.01**2)
    assert (rep.rel_se > 0).all()


def test_batched_equals_single() -> None:
    data = _data()
    both = HourlyData(*(torch.cat([getattr(data, f)] * 2) for f in data.__dataclass_fields__))
    p2 = ThermalParams.from_tensor(torch.cat([TRUE.stack(), 1.1 * TRUE.stack()]))
    rep2 = identifiability(p2, both)
    rep1 = identifiability(TRUE, data)
    assert_allclose(rep2.rel_se[0].numpy(), rep1.rel_se[0].numpy(), rtol=1e-12)


def test_summarise_words() -> None:
    row = {
        "C": {"identified": True, "at_bound": False},
        "eta": {"identified": True, "at_bound": False},
        "T_m": {"identified": False, "at_bound": False},
        "R_m": {"identified": False, "at_bound": False},
    }
    assert summarise(row) == (
        "C and eta are well identified; R_m and T_m are poorly identified from this data: "
        "the house has not been excited enough."
    )
