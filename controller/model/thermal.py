r"""The 2R1C thermal model of the paper (Appendix B.1, Eq. 3–5), batched over buildings.

Continuous energy balance for the indoor temperature T (°C), time in hours:

.. math::

    C \frac{dT}{dt} = \frac{T_m - T}{R_m} + \frac{T_{out} - T}{R_{out}}
        + \mathrm{COP}(T_{out}) P_{HP} + \eta P_{BH} + \alpha Q_{sol}/1000

with powers in kW, C in kWh/°C, resistances in °C/kW, Q_sol in W/m² and α in m².
With :math:`a = -(1/R_m + 1/R_{out})/C` (1/h), the exact zero-order-hold solution over
Δt hours, inputs held constant, is

.. math::

    T_{k+1} = A T_k + B_{u,k} u_k + f_k, \qquad A = e^{a\Delta t}, \qquad
    g = \frac{e^{a\Delta t} - 1}{a},

    B_{u,k} = \frac{g}{C}\,[\mathrm{COP}(T_{out,k}),\ \eta], \qquad
    f_k = \frac{g}{C}\left(\frac{T_m}{R_m} + \frac{T_{out,k}}{R_{out}}
          + \frac{\alpha Q_{sol,k}}{1000}\right),

which is Eq. 5 with B_d d_k collected into the affine term f_k. B_u is recomputed at
every step from the outdoor-temperature forecast since the COP depends on it. For up to
16 buildings on the CPU the discretisation is one autograd node with its analytic
derivative (:mod:`controller.model.zoh`), the same values to the last place.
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
