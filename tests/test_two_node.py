"""The two-node model and its augmented Kalman filter against independent references."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from numpy.testing import assert_allclose

from controller.learning.two_node import (
    FilterConfig,
    TwoNodeError,
    TwoNodeParams,
    discretise_two_node,
    estimate_now,
    kalman_filter,
    rollout_two_node,
)
from controller.model.params import ThermalParams
from controller.model.thermal import discretise
from controller.sim.simulator import TrueHouse
from tests.helpers.two_node import COP, hourly_data, simulate, weather


def _params(c_m: list[float | None]) -> TwoNodeParams:
    base = ThermalParams.create(
        C=[2.0, 5.0, 1.2][: len(c_m)],
        R_m=[1.5, 0.8, 3.0][: len(c_m)],
        R_out=[4.0, 9.0, 2.5][: len(c_m)],
        T_m=[19.0, 21.0, 17.5][: len(c_m)],
        eta=[0.95, 0.99, 0.9][: len(c_m)],
        alpha=[3.0, 6.0, 1.0][: len(c_m)],
    )
    inv = torch.tensor([0.0 if c is None else 1.0 / c for c in c_m], dtype=torch.float64)
    return TwoNodeParams(base, inv)


@pytest.mark.parametrize("dt_h", [1.0, 5.0 / 60.0])
def test_discretisation_matches_the_simulators_exact_steps(dt_h: float) -> None:
    params = _params([20.0, 150.0, 4.0])
    t_out, q_sol = weather(30)
    truth = TrueHouse(
        params=params.base, cop=COP, u_max_kw=np.full((3, 2), 5.0),
        internal_gains_kw=np.zeros((3, 24)), noise_std_c=np.zeros(3),
        inv_c_m=params.inv_c_m.numpy(), seeds=(0, 1, 2),
    )  # fmt: skip
    ref = truth.dynamics(t_out, q_sol, np.zeros((3, 30)), dt_h)
    t = torch.tensor(np.broadcast_to(t_out, (3, 30)).copy())
    q = torch.tensor(np.broadcast_to(q_sol, (3, 30)).copy())
    dyn = discretise_two_node(params, t, q, dt_h, COP)
    assert_allclose(dyn.Ad.numpy(), ref.Ad, rtol=1e-12, atol=1e-14)
    G = dyn.b[:, None, :, None] * dyn.heat_per_kw[:, :, None, :]
    assert_allclose(G.numpy(), ref.G, rtol=1e-12, atol=1e-14)
    h = dyn.b[:, None, :] * dyn.drive_kw[..., None]
    assert_allclose(h.numpy(), ref.h, rtol=1e-12, atol=1e-12)


def test_discretisation_matches_scipy_expm_and_quadrature() -> None:
    params = _params([20.0, 150.0])
    dyn = discretise_two_node(
        params, torch.zeros(2, 1, dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64)
    )
    p = params.base
    for i in range(2):
        c, rm, ro, cm = (float(v[i]) for v in (p.C, p.R_m, p.R_out, 1 / params.inv_c_m))
        a_c = np.array([[-(1 / rm + 1 / ro) / c, 1 / (rm * c)], [1 / (rm * cm), -1 / (rm * cm)]])
        assert_allclose(dyn.Ad[i].numpy(), scipy.linalg.expm(a_c), rtol=1e-12)
        # Γ e1 / C = ∫ expm(A_c s) ds e1 / C by the trapezoidal rule on a fine grid.
        s = np.linspace(0.0, 1.0, 4001)
        col = np.array([scipy.linalg.expm(a_c * si)[:, 0] for si in s])
        gamma = np.trapezoid(col, s, axis=0) / c
        assert_allclose(dyn.b[i].numpy(), gamma, rtol=1e-7)


def test_constant_mass_is_the_2r1c_exactly() -> None:
    params = _params([None, None])
    t_out, q_sol = weather(24)
    t = torch.tensor(np.stack([t_out, t_out + 3]))
    q = torch.tensor(np.stack([q_sol, 0.5 * q_sol]))
    two = discretise_two_node(params, t, q, 1.0, COP)
    one = discretise(params.base, t, q, 1.0, COP)
    assert_allclose(two.Ad[:, 0, 0].numpy(), one.A[:, 0].numpy(), rtol=1e-12)
    assert_allclose(two.Ad[:, 1].numpy(), np.tile([0.0, 1.0], (2, 1)), atol=1e-15)
    Bu = two.b[:, None, 0:1] * two.heat_per_kw
    assert_allclose(Bu.numpy(), one.Bu.numpy(), rtol=1e-12)
    f = two.Ad[:, 0, 1:2] * params.base.T_m[:, None] + two.b[:, 0:1] * two.drive_kw
    assert_allclose(f.numpy(), one.f.numpy(), rtol=1e-11)


def test_one_kalman_step_by_hand() -> None:
    """Prior P0, one reading, one prediction: the textbook formulas written out."""
    params = _params([30.0])
    cfg = FilterConfig(r_c2=0.04, q_air_c2=0.01, q_mass_c2=0.003, q_d_kw2=0.002,
                       p0_mass_c2=4.0, p0_d_kw2=0.25)  # fmt: skip
    t_out, q_sol = np.array([[1.0, 2.0]]), np.array([[100.0, 0.0]])
    u = np.array([[[1.0, 0.5], [0.0, 0.0]]])
    data = hourly_data(np.array([[20.3, 20.9]]), t_out, q_sol, u)
    res = kalman_filter(params, data, cfg)
    dyn = discretise_two_node(params, data.t_out_c, data.q_sol_wm2, 1.0, COP)
    F = np.zeros((3, 3))
    F[:2, :2] = dyn.Ad[0].numpy()
    F[:2, 2] = dyn.b[0].numpy()
    F[2, 2] = 1.0
    Q = np.diag([0.01, 0.003, 0.002])
    H = np.array([[1.0, 0.0, 0.0]])
    # Hour 0: the first reading initialises T (variance r); T_m at θ_state T_m; d = 0.
    s = np.array([20.3, 19.0, 0.0])
    P = np.diag([0.04, 4.0, 0.25])
    K = P @ H.T / (H @ P @ H.T + 0.04)
    s = s + (K * (20.3 - s[0])).ravel()
    P = (np.eye(3) - K @ H) @ P
    assert_allclose(res.posterior[0, 0].numpy(), s, rtol=1e-12)
    assert_allclose(res.covariance[0, 0].numpy(), P, rtol=1e-12, atol=1e-15)
    heat = (
        float(COP(torch.tensor(1.0, dtype=torch.float64))) * 1.0
        + 0.95 * 0.5
        + 1.0 / 4.0
        + 3.0 * 0.1
    )
    s = F @ s + np.r_[dyn.b[0].numpy() * heat, 0.0]
    P = F @ P @ F.T + Q
    # Hour 1: the update with the second reading.
    innov = 20.9 - s[0]
    S = P[0, 0] + 0.04
    K = P[:, 0] / S
    s1 = s + K * innov
    P1 = P - np.outer(K, P[0])
    assert_allclose(res.innovation[0].numpy(), [0.0, innov], atol=1e-12)
    assert_allclose(res.posterior[0, 1].numpy(), s1, rtol=1e-12)
    assert_allclose(res.covariance[0, 1].numpy(), P1, rtol=1e-10, atol=1e-14)


def test_filter_recovers_the_unmeasured_mass_and_a_constant_gain() -> None:
    params = _params([40.0, 200.0])
    # The true mass starts 3 °C away from the filter's prior.
    truth = TwoNodeParams(
        ThermalParams.from_dicts([{**params.base.to_dicts()[0], "T_m": 16.0}] * 2),
        params.inv_c_m[[0, 0]],
    )
    model = TwoNodeParams(params.base.select([0, 0]), params.inv_c_m[[0, 0]])
    data, states = simulate(truth, 240, gains_kw=0.6)
    est = estimate_now(model, data)
    res = kalman_filter(model, data)
    late = slice(120, None)
    mass_err = res.posterior[0, late, 1].numpy() - states[0, late, 1]
    assert np.sqrt(np.mean(mass_err**2)) < 0.3
    assert abs(float(est.d_kw[0]) - 0.6) < 0.15
    # Without the disturbance state the mass estimate absorbs the gain and is biased.
    plain = kalman_filter(model, data, FilterConfig(disturbance=False))
    plain_err = plain.posterior[0, late, 1].numpy() - states[0, late, 1]
    assert np.sqrt(np.mean(plain_err**2)) > 2 * np.sqrt(np.mean(mass_err**2))


def test_rollout_and_errors() -> None:
    params = _params([20.0])
    f64 = torch.float64
    dyn = discretise_two_node(params, torch.zeros(1, 3, dtype=f64), torch.zeros(1, 3, dtype=f64))
    z = rollout_two_node(
        dyn, torch.tensor([[20.0, 20.0]], dtype=f64), torch.zeros(1, 3, 2, dtype=f64)
    )
    assert z.shape == (1, 3, 2)
    assert bool((z[0, :, 0] < 20.0).all())
    with pytest.raises(TwoNodeError, match="inv_c_m"):
        TwoNodeParams(params.base, torch.tensor([-1.0], dtype=torch.float64))
    with pytest.raises(TwoNodeError, match="t_out_c"):
        discretise_two_node(params, torch.zeros(2, 3, dtype=f64), torch.zeros(2, 3, dtype=f64))
