r"""Box-constrained, batched, differentiable MPC of Eq. 2 over the 2R1C model.

Derivations and details: docs/model.md, "The MPC (Eq. 2)".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from controller.model.params import STATE_NAMES, CostParams, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel, LinearDynamics, discretise
from controller.solver.box_qp import MpcConvergenceError, TrackingQp, solve_box_qp

__all__ = ["MpcConvergenceError", "MpcSolution", "mpc_plan", "solve_tracking_qp"]


@dataclass(frozen=True)
class MpcSolution:
    """An optimal plan for B buildings over T steps.

    Attributes
    ----------
    x:
        (B, T) predicted indoor temperature after each step, °C.
    u:
        (B, T, 2) electrical powers in kW, heat pump first, then backup heater.
    iterations:
        Projected Newton iterations the solve took (0 when the warm start was optimal).
    converged:
        Always True: a solve that does not converge raises :class:`MpcConvergenceError`.
    """

    x: Tensor
    u: Tensor
    iterations: int
    converged: bool = True


def _check(name: str, value: Tensor, shape: tuple[int, ...], like: Tensor) -> None:
    if not isinstance(value, Tensor):
        raise ValueError(f"{name}: expected a tensor of shape {shape}, got {type(value).__name__}")
    if tuple(value.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(value.shape)}")
    if value.dtype != like.dtype or value.device != like.device:
        raise ValueError(
            f"{name}: expected dtype {like.dtype} on {like.device}, got {value.dtype} "
            f"on {value.device}"
        )


Host = np.ndarray | Tensor


def _host(value: Tensor) -> Host:
    """A CPU tensor's NumPy view (a check costs less there than in torch); on another
    device the detached tensor itself."""
    value = value.detach()
    return value.numpy() if value.device.type == "cpu" else value


def _all_finite(value: Host) -> bool:
    if isinstance(value, np.ndarray):
        return bool(np.isfinite(value).all())
    return bool(torch.isfinite(value).all())


def _check_values(host: dict[str, Host]) -> None:
    """ValueError naming the first argument with a NaN or ±inf, then for O < 0, R ≤ 0
    or u_min_kw > u_max_kw anywhere (``host``: the arguments by name, see :func:`_host`)."""
    # One check over everything in the common case; the per-argument pass names the culprit.
    values = list(host.values())
    if isinstance(values[0], np.ndarray):
        ok = _all_finite(np.concatenate([np.ravel(value) for value in values]))
    else:
        ok = _all_finite(torch.cat([torch.as_tensor(value).reshape(-1) for value in values]))
    if not ok:
        for name, value in host.items():
            if not _all_finite(value):
                raise ValueError(f"{name}: contains non-finite values")
    if bool((host["cost.O"] < 0).any()):
        raise ValueError("cost.O: must be ≥ 0")
    if bool((host["cost.R1"] <= 0).any()) or bool((host["cost.R2"] <= 0).any()):
        raise ValueError("cost.R1, cost.R2: must be > 0 (the QP must be strictly convex)")
    if bool((host["u_min_kw"] > host["u_max_kw"]).any()):
        raise ValueError("u_min_kw, u_max_kw: need u_min_kw ≤ u_max_kw everywhere")


def _bounds(name: str, value: Tensor, B: int, T: int, like: Tensor) -> Tensor:
    if isinstance(value, Tensor) and value.ndim == 2:
        _check(name, value, (B, 2), like)
        return value[:, None, :].expand(B, T, 2)
    _check(name, value, (B, T, 2), like)
    return value


def solve_tracking_qp(
    dynamics: LinearDynamics,
    x0_c: Tensor,
    cost: CostParams,
    x_target_c: Tensor,
    u_min_kw: Tensor,
    u_max_kw: Tensor,
    *,
    u_lin: Tensor | None = None,
    u_init: Tensor | None = None,
    tol: float = 1e-9,
    max_iter: int = 100,
) -> MpcSolution:
    """Solve Eq. 2 with box constraints for B buildings on given LTV dynamics.

    Parameters
    ----------
    dynamics:
        A (B, T), Bu (B, T, 2) in °C/kW, f (B, T) in °C.
    x0_c:
        (B,) indoor temperature now, °C.
    cost:
        θ_cost: O ≥ 0 (1/°C²), R1, R2 > 0 (1/kW²), each (B,).
    x_target_c:
        (B, T) target for x[k+1], the temperature at the end of step k, °C.
    u_min_kw, u_max_kw:
        (B, 2) or time-varying (B, T, 2) power bounds in kW, heat pump first.
    u_lin:
        Optional (B, T, 2) linear cost s_k on the controls, in 1/kW.
    u_init:
        Optional (B, T, 2) warm start, e.g. the previous plan shifted by one step.
    tol:
        Convergence tolerance in kW (see :func:`controller.solver.box_qp.solve_box_qp`).
    max_iter:
        Maximum number of projected Newton iterations.

    Returns
    -------
    MpcSolution
        The optimal x (B, T) and u (B, T, 2), differentiable w.r.t. every input.

    Raises
    ------
    ValueError
        For a malformed, non-finite or infeasible input (named in the message).
    MpcConvergenceError
        When the iterations do not converge within ``max_iter``.
    """
    A = dynamics.A
    if not isinstance(A, Tensor) or A.ndim != 2 or A.shape[1] < 1 or A.shape[0] < 1:
        raise ValueError("dynamics.A: expected a tensor of shape (B, T) with B, T ≥ 1")
    B, T = A.shape
    if not A.is_floating_point():
        raise ValueError(f"dynamics.A: expected a floating-point tensor, got {A.dtype}")
    _check("dynamics.A", A, (B, T), A)
    _check("dynamics.Bu", dynamics.Bu, (B, T, 2), A)
    _check("dynamics.f", dynamics.f, (B, T), A)
    _check("x0_c", x0_c, (B,), A)
    _check("x_target_c", x_target_c, (B, T), A)
    for name in ("O", "R1", "R2"):
        _check(f"cost.{name}", getattr(cost, name), (B,), A)
    lo = _bounds("u_min_kw", u_min_kw, B, T, A)
    hi = _bounds("u_max_kw", u_max_kw, B, T, A)
    named = {
        "dynamics.A": A,
        "dynamics.Bu": dynamics.Bu,
        "dynamics.f": dynamics.f,
        "x0_c": x0_c,
        "x_target_c": x_target_c,
        "cost.O": cost.O,
        "cost.R1": cost.R1,
        "cost.R2": cost.R2,
        "u_min_kw": lo,
        "u_max_kw": hi,
    }
    if u_lin is not None:
        _check("u_lin", u_lin, (B, T, 2), A)
        named["u_lin"] = u_lin
    if u_init is not None:
        _check("u_init", u_init, (B, T, 2), A)
        named["u_init"] = u_init
    _check_values({name: _host(value) for name, value in named.items()})
    s = torch.zeros_like(dynamics.Bu) if u_lin is None else u_lin
    if not tol > 0:
        raise ValueError(f"tol: must be positive, got {tol}")
    if max_iter < 0:
        raise ValueError(f"max_iter: must be ≥ 0, got {max_iter}")

    problem = TrackingQp(
        A=A,
        b=dynamics.Bu,
        f=dynamics.f,
        x0=x0_c,
        O=cost.O,
        R=torch.stack([cost.R1, cost.R2], dim=1),
        r=x_target_c,
        s=s,
        lo=lo,
        hi=hi,
    )
    result = solve_box_qp(problem, u_init=u_init, tol=tol, max_iter=max_iter)
    return MpcSolution(x=result.x, u=result.u, iterations=result.iterations, converged=True)


def mpc_plan(
    params: ThermalParams,
    cost: CostParams,
    x0_c: Tensor,
    t_out_c: Tensor,
    q_sol_wm2: Tensor,
    x_target_c: Tensor,
    u_min_kw: Tensor,
    u_max_kw: Tensor,
    dt_h: float = 1.0,
    *,
    cop: CopModel = DEFAULT_COP,
    u_lin: Tensor | None = None,
    u_init: Tensor | None = None,
    tol: float = 1e-9,
    max_iter: int = 100,
) -> MpcSolution:
    """Discretise the 2R1C model on the forecast and solve the MPC (Eq. 2, 5).

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    cost:
        θ_cost, each field (B,).
    x0_c:
        (B,) indoor temperature now, °C.
    t_out_c, q_sol_wm2:
        (B, T) forecast outdoor temperature (°C) and solar irradiance (W/m²) per step.
    x_target_c:
        (B, T) target for the temperature at the end of each step, °C.
    u_min_kw, u_max_kw:
        (B, 2) or (B, T, 2) power bounds in kW, heat pump first.
    dt_h:
        Step length in hours.
    cop, u_lin, u_init, tol, max_iter:
        As in :func:`controller.model.thermal.discretise` and :func:`solve_tracking_qp`.

    Returns
    -------
    MpcSolution
        Differentiable w.r.t. θ_state, θ_cost, x0, the forecasts, targets and bounds.
    """
    B = params.batch_size
    for name, value in (("t_out_c", t_out_c), ("q_sol_wm2", q_sol_wm2)):
        if not isinstance(value, Tensor) or value.ndim != 2 or value.shape[0] != B:
            shape = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            raise ValueError(f"{name}: expected shape (B={B}, T), got {shape}")
        if not _all_finite(_host(value)):
            raise ValueError(f"{name}: contains non-finite values")
    if t_out_c.shape != q_sol_wm2.shape:
        raise ValueError(
            f"q_sol_wm2: expected the shape of t_out_c {tuple(t_out_c.shape)}, "
            f"got {tuple(q_sol_wm2.shape)}"
        )
    if not all(_all_finite(_host(getattr(params, n))) for n in STATE_NAMES):
        raise ValueError("params: contains non-finite values")
    dynamics = discretise(params, t_out_c, q_sol_wm2, dt_h, cop)
    return solve_tracking_qp(
        dynamics,
        x0_c,
        cost,
        x_target_c,
        u_min_kw,
        u_max_kw,
        u_lin=u_lin,
        u_init=u_init,
        tol=tol,
        max_iter=max_iter,
    )
