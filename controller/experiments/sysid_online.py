"""The online phase of the Fig. 1 experiment: plan, act, observe, learn, every hour.

See :mod:`controller.experiments.sysid` for the experiment; this module holds the loop
that runs one parameterisation's batch of conditions through the online hours.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from controller.experiments.common import HourlyInputs
from controller.experiments.sysid_config import Kind, ProgressCallback, SysIdExperimentConfig
from controller.learning import Exploration, HourlyData, state_loss
from controller.model.params import CostParams, ParamBounds, ThermalParams, parameterisation
from controller.model.thermal import CopModel, discretise
from controller.mpc import MpcConvergenceError, mpc_plan

FloatArray = NDArray[np.float64]


def l_sysid(theta: Tensor, theta_true: Tensor, bounds: ParamBounds) -> Tensor:
    """(..., ) range-normalised SysID loss of θ (..., 6) against θ_true (6,)."""
    low, high = bounds.low_high(theta.dtype)
    return (((theta - theta_true) / (high - low)) ** 2).sum(-1)


def thermostat_action(x_c: Tensor, target_c: Tensor, u_max: Tensor) -> Tensor:
    """The history's reactive rule: heat pump proportional to the error ``target_c - x_c``
    (full power at 1 °C), backup at full power beyond 1 °C; (B, 2) kW within ``u_max``.
    """
    err = target_c - x_c
    hp = torch.clamp(u_max[:, 0] * err, min=0.0)
    hp = torch.minimum(hp, u_max[:, 0])
    bh = torch.where(err > 1.0, u_max[:, 1], torch.zeros_like(err))
    return torch.stack([hp, bh], dim=-1)


def plannable(theta: Tensor) -> Tensor:
    """(B,) bool: finite, with positive C, R_m and R_out (a passive, stable model)."""
    finite = torch.isfinite(theta).all(1)
    positive = (theta[:, :3] > 0).all(1)
    return finite & positive


def reporter(progress: ProgressCallback | None, kind: Kind, total: int) -> Callable[[int], None]:
    """A ``done → progress(kind, done, total)`` callback; a no-op without ``progress``."""

    def report(done: int) -> None:
        if progress is not None:
            progress(kind, done, total)

    return report


def online_phase(
    kind: Kind,
    init: Tensor,
    cost: CostParams,
    truth: ThermalParams,
    history: HourlyData,
    x_end: Tensor,
    inputs: HourlyInputs,
    u_max: Tensor,
    noise: Tensor,
    cfg: SysIdExperimentConfig,
    cop: CopModel,
    progress: Callable[[int], None],
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.int64]]:
    """The online phase of one parameterisation: hourly guarded updates on the simulated
    house, from the end of the history on.

    Parameters
    ----------
    kind:
        The parameterisation (``"bounded"`` or ``"unconstrained"``).
    init:
        (B, 6) raw θ_state the phase starts from.
    cost:
        θ_cost the house is planned with, each field (B,).
    truth:
        The simulated houses' true θ_state, each field (B,).
    history:
        (B, N) hourly history before the phase.
    x_end:
        (B,) indoor temperature at the end of the history, °C.
    inputs:
        The online hours' weather and targets.
    u_max:
        (B, 2) power limits, kW.
    noise:
        Sensor noise added to each hour's indoor temperature, °C (B, hours).
    cfg:
        The experiment's options.
    cop:
        COP model of the heat pump.
    progress:
        Called with the number of hours done.

    Returns
    -------
    tuple of ndarray
        Per hour: θ_state, its SysID loss against the truth, its state loss (NaN where it
        cannot plan), whether it lies inside the bounds, and the per-hour fallback count.
    """
    dtype = init.dtype
    B = init.shape[0]
    H_hist, H_on = history.hours, 24 * cfg.online_days
    param = parameterisation(kind, cfg.bounds)
    raw = param.to_raw(ThermalParams.from_tensor(init)).detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([raw], lr=cfg.lr)
    explore = Exploration(cfg.explore_sigma_kw, cfg.explore_half_life_h, cfg.seed)
    t_out = torch.as_tensor(inputs.t_out_c, dtype=dtype)
    q_sol = torch.as_tensor(inputs.q_sol_wm2, dtype=dtype)
    target = torch.as_tensor(inputs.target_c, dtype=dtype)
    true_dyn = discretise(truth, t_out[None], q_sol[None], 1.0, cop)
    n_rows = H_hist + H_on + 1
    # Measured temperatures and applied powers: the shared history, then each condition's own.
    t_in = torch.zeros(B, n_rows, dtype=dtype)
    t_in[:, :H_hist] = history.t_in_c
    u_all = torch.zeros(B, n_rows, 2, dtype=dtype)
    u_all[:, :H_hist] = history.u_kw
    x_true = x_end.expand(B).clone()
    t_in[:, H_hist] = x_true + noise[:, H_hist]
    theta_true = truth.stack()[0]
    low, high = cfg.bounds.low_high(dtype)
    records: dict[str, list[Tensor]] = {"theta": [], "l_sysid": [], "l_state": [], "inside": []}
    fallback = torch.zeros(B, dtype=torch.int64)

    def record(n: int) -> None:
        theta = param.to_params(raw.detach()).stack()
        window = _window(t_in, u_all, t_out, q_sol, n, cfg.window_h)
        with torch.no_grad():
            one = state_loss(ThermalParams.from_tensor(theta), window, 1, cop=cop)
        records["theta"].append(theta)
        records["l_sysid"].append(l_sysid(theta, theta_true, cfg.bounds))
        records["l_state"].append(torch.where(plannable(theta), one, torch.nan))
        finite = torch.isfinite(theta).all(1)
        records["inside"].append(finite & ((theta >= low) & (theta <= high)).all(1))

    record(H_hist)
    for k in range(H_on):
        n = H_hist + k
        theta = param.to_params(raw.detach()).stack()
        x_meas = t_in[:, n]
        u = thermostat_action(x_meas, target[n + 1].expand(B), u_max)
        ok = plannable(theta)
        if bool(ok.any()):
            idx = ok.nonzero()[:, 0]
            try:
                with torch.no_grad():
                    plan = mpc_plan(
                        ThermalParams.from_tensor(theta[idx]),
                        cost.select(idx),
                        x_meas[idx],
                        t_out[n : n + 24].expand(len(idx), 24),
                        q_sol[n : n + 24].expand(len(idx), 24),
                        target[n + 1 : n + 25].expand(len(idx), 24),
                        torch.zeros(len(idx), 2, dtype=dtype),
                        u_max[idx],
                        1.0,
                        cop=cop,
                    )
                planned = plan.u[:, 0]
                good = torch.isfinite(planned).all(1)
                u[idx[good]] = planned[good]
                ok[idx[~good]] = False
            except (MpcConvergenceError, ValueError):
                ok[:] = False
        fallback += (~ok).to(torch.int64)
        u[1] = explore.perturb(u[1], torch.zeros(2, dtype=dtype), u_max[1], k)
        u_all[:, n] = u
        drive = (true_dyn.Bu[0, n] * u).sum(-1) + true_dyn.f[0, n]
        x_true = true_dyn.A[0, n] * x_true + drive
        t_in[:, n + 1] = x_true + noise[:, n + 1]
        window = _window(t_in, u_all, t_out, q_sol, n + 1, cfg.window_h)
        for _ in range(cfg.steps_per_hour):
            loss = state_loss(param.to_params(raw), window, cfg.rollout_h, cop=cop)
            finite = torch.isfinite(loss)
            opt.zero_grad()
            # A condition whose model blew up must not poison the others' gradients.
            torch.where(finite, loss, torch.zeros_like(loss)).sum().backward()
            assert raw.grad is not None
            raw.grad = torch.nan_to_num(raw.grad, nan=0.0, posinf=0.0, neginf=0.0)
            opt.step()
        record(n + 1)
        progress(k + 1)
    stacked = {k: torch.stack(v).numpy() for k, v in records.items()}
    return (
        stacked["theta"],
        stacked["l_sysid"],
        stacked["l_state"],
        stacked["inside"],
        fallback.numpy(),
    )


def _window(
    t_in: Tensor, u: Tensor, t_out: Tensor, q_sol: Tensor, last: int, window_h: int
) -> HourlyData:
    """The ``window_h`` transitions ending at row ``last`` (its action is not used)."""
    first = max(last - window_h, 0)
    B = t_in.shape[0]
    rows = slice(first, last + 1)
    return HourlyData.create(
        t_in_c=t_in[:, rows],
        t_out_c=t_out[rows].expand(B, -1),
        q_sol_wm2=q_sol[rows].expand(B, -1),
        u_kw=u[:, rows],
    )
