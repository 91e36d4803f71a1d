r"""The 2R1C thermal model of the paper (Appendix B.1, Eq. 3–5), batched over buildings.

Derivations and details: docs/model.md, "The 2R1C model".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from controller.model import zoh as zoh_module
from controller.model.cop import StaffellCop
from controller.model.params import ThermalParams

CopModel = Callable[[Tensor], Tensor]
DEFAULT_COP: CopModel = StaffellCop()


@dataclass(frozen=True)
class LinearDynamics:
    """Discrete scalar-state LTV dynamics ``x[k+1] = A[k]·x[k] + B[k]·u[k] + f[k]``.

    Attributes
    ----------
    A:
        (B, T) state transition per step (dimensionless, in (0, 1) for a passive house).
    Bu:
        (B, T, 2) input gains in °C per kW held over the step (heat pump, backup heater).
    f:
        (B, T) affine disturbance term in °C.
    """

    A: Tensor
    Bu: Tensor
    f: Tensor

    @property
    def horizon(self) -> int:
        """Number of steps T."""
        return int(self.A.shape[1])


def discretise(
    params: ThermalParams,
    t_out_c: Tensor,
    q_sol_wm2: Tensor,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> LinearDynamics:
    """Exact ZOH discretisation of Eq. 3 over Δt for a (B, T) disturbance forecast.

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    t_out_c, q_sol_wm2:
        (B, T) outdoor temperature (°C) and global solar irradiance (W/m²) per step.
    dt_h:
        Step length in hours (any positive value).
    cop:
        COP model, a callable mapping °C to a positive COP of the same shape.

    Returns
    -------
    LinearDynamics
        A (B, T), Bu (B, T, 2) and f (B, T).
    """
    if dt_h <= 0:
        raise ValueError(f"dt_h: must be positive, got {dt_h}")
    cop_k = cop(t_out_c)
    theta = (params.C, params.R_m, params.R_out, params.T_m, params.alpha, params.eta)
    if zoh_module.applies(theta, t_out_c, q_sol_wm2, cop_k):
        # One autograd node (controller.model.zoh): a few buildings' backward is otherwise
        # largely the walk through the thirty nodes of the plain operations.
        A_k, Bu_k, f_k = zoh_module.zoh(*theta, t_out_c, q_sol_wm2, cop_k, dt_h)
        return LinearDynamics(A=A_k, Bu=Bu_k, f=f_k)
    A_k, Bu_k, f_k, *_ = zoh_module.zoh_values(*theta, t_out_c, q_sol_wm2, cop_k, dt_h)
    return LinearDynamics(A=A_k, Bu=Bu_k, f=f_k)


def rollout(dynamics: LinearDynamics, x0_c: Tensor, u_kw: Tensor) -> Tensor:
    """Indoor temperature after each step under the inputs ``u_kw``.

    Parameters
    ----------
    dynamics:
        Discrete dynamics over T steps.
    x0_c:
        (B,) initial indoor temperature, °C.
    u_kw:
        (B, T, 2) heat-pump and backup-heater electrical power, kW.

    Returns
    -------
    Tensor
        (B, T) temperatures x[1..T] in °C.
    """
    drive = (dynamics.Bu * u_kw).sum(-1) + dynamics.f  # (B, T)
    xs = []
    x = x0_c
    for k in range(dynamics.horizon):
        x = dynamics.A[:, k] * x + drive[:, k]
        xs.append(x)
    return torch.stack(xs, dim=1)


def simulate_hours(
    params: ThermalParams,
    x0_c: Tensor,
    u_kw: Tensor,
    t_out_c: Tensor,
    q_sol_wm2: Tensor,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> Tensor:
    """Discretise and roll out in one call; shapes as in :func:`rollout`.

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    x0_c:
        (B,) indoor temperature at the start, °C.
    u_kw:
        (B, T, 2) heat-pump and backup-heater powers, kW.
    t_out_c, q_sol_wm2:
        (B, T) outdoor temperature (°C) and solar irradiance (W/m²).
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    Tensor
        (B, T+1) indoor temperature, °C, x0 first.
    """
    return rollout(discretise(params, t_out_c, q_sol_wm2, dt_h, cop), x0_c, u_kw)
