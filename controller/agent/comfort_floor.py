r"""The comfort floor: no plan predicts the house below ``min_indoor_c``.

Eq. 7 prices discomfort linearly, so a cheap discomfort price (or a forecast cold spell
with the heat pump at its limit) can make the cheapest plan let a home cool far below
its target. A home sets a floor :math:`\underline T` (default 16 °C) below which no plan
may predict it. It enters the plan twice:

* the MPC tracks :math:`\max(x_{target,k}, \underline T)` (an away or hold target below
  the floor is raised to it; :func:`floor_target`);
* after the solve, a verification step (:func:`enforce_floor`) rolls the plan out on the
  model and, wherever a predicted temperature :math:`x_{k+1}` is below the floor, raises
  power until it is not: first the heat pump, latest step first (the cheapest heat: the
  least time to leak away), from step k back to step 0, then the backup heater in the
  same order. With :math:`x_{k+1} = A_k x_k + B_{u,k} u_k + f_k`, a power increase
  :math:`\delta` at step :math:`j \le k` raises :math:`x_{k+1}` by
  :math:`\delta\,B_{u,j}\prod_{i=j+1}^{k} A_i` (and every later temperature, since
  :math:`A_i > 0` and :math:`B_u \ge 0`), so repairing the steps in time order never
  breaks an earlier one. The heat pump is raised within its bound and the household cap,
  and never into :math:`(0, P_{min})` (minimum modulation: a raise from off goes to at
  least :math:`P_{min}`, or not at all). The backup heater is raised up to the bound
  given as ``u_floor_max_kw``: that bound ignores the balance-point lockout, because
  backup heat is allowed whenever the house is or is predicted to be below the floor.

When even full power from now on cannot keep the house above the floor (it starts far
below it, or the equipment is too small for the forecast cold), the repaired plan runs
at full power where that helps, i.e. it recovers as fast as the equipment allows; the
floor is then as close as the physics permits, never a reason to fail.
"""

from __future__ import annotations

import torch
from torch import Tensor

from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel, discretise, rollout

#: Default comfort floor of a home, °C.
DEFAULT_MIN_INDOOR_C = 16.0
#: The repair aims this far above the floor, so that float round-off never dips below it.
FLOOR_MARGIN_C = 1e-3


def floor_target(x_target_c: Tensor, min_indoor_c: Tensor) -> Tensor:
    """(B, T) the target raised to the floor (B,) wherever it is below it, °C."""
    return torch.maximum(x_target_c, min_indoor_c.to(x_target_c.dtype)[:, None])


def enforce_floor(
    params: ThermalParams,
    x0_c: Tensor,
    t_out_c: Tensor,
    q_sol_wm2: Tensor,
    x_c: Tensor,
    u_kw: Tensor,
    min_indoor_c: Tensor,
    u_floor_max_kw: Tensor,
    *,
    power_cap_kw: Tensor | None = None,
    hp_min_kw: Tensor | None = None,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[Tensor, Tensor]:
    r"""Raise a plan's powers until no predicted temperature is below the floor.

    Parameters
    ----------
    params:
        θ_state (B,), the model the plan was made with.
    x0_c:
        (B,) indoor temperature now, °C.
    t_out_c, q_sol_wm2:
        (B, T) forecast, °C and W/m².
    x_c, u_kw:
        (B, T) the plan's predicted temperature at the end of each step (°C) and its
        (B, T, 2) powers (kW: heat pump, backup). Whatever ``x_c`` holds beyond the
        roll-out of ``u_kw`` on ``params`` (an estimated disturbance, say) is kept as an
        additive offset of each step.
    min_indoor_c:
        (B,) the floor, °C (−inf: none).
    u_floor_max_kw:
        (B, T, 2) the most power the repair may plan, kW: the equipment's limits with
        the heat-pump lockout and the cap, but backup heat allowed regardless of the
        balance point.
    power_cap_kw, hp_min_kw:
        (B,) household cap on :math:`P_{HP}+P_{BH}` (inf: none) and minimum heat-pump
        modulation (0: none), kW.
    dt_h, cop:
        Step length (hours) and COP model.

    Returns
    -------
    x_c, u_kw:
        (B, T) the predicted temperatures at the end of each step (°C) and the repaired
        (B, T, 2) powers (kW); the inputs themselves when the plan respects the floor.
    """
    floor = min_indoor_c.to(x_c.dtype)
    if not bool((x_c < floor[:, None] - 1e-9).any()):
        return x_c, u_kw
    dyn = discretise(params, t_out_c, q_sol_wm2, dt_h, cop)
    u = u_kw.detach().clone()
    offset = x_c.detach() - rollout(dyn, x0_c, u)
    x = x_c.detach().clone()
    B, T = x.shape
    cap = (
        torch.full((B,), float("inf"), dtype=x.dtype) if power_cap_kw is None else power_cap_kw
    ).to(x.dtype)
    hp_min = (torch.zeros(B, dtype=x.dtype) if hp_min_kw is None else hp_min_kw).to(x.dtype)
    hi = torch.minimum(u_floor_max_kw.to(x.dtype), cap[:, None, None])
    A, Bu = dyn.A.detach(), dyn.Bu.detach()
    aim = floor + FLOOR_MARGIN_C
    for k in range(T):
        deficit = aim - x[:, k]
        if not bool((deficit > FLOOR_MARGIN_C).any()):
            continue
        for source in (0, 1):  # heat pump first, then backup
            gain = torch.ones(B, dtype=x.dtype)  # ∏_{i=j+1}^{k} A_i
            for j in range(k, -1, -1):
                need = deficit > 1e-12
                if not bool(need.any()):
                    break
                g = gain * Bu[:, j, source]
                room = torch.minimum(
                    hi[:, j, source] - u[:, j, source], cap - u[:, j].sum(-1)
                ).clamp_min(0.0)
                add = torch.where(
                    need & (g > 1e-12), deficit / g.clamp_min(1e-12), torch.zeros_like(g)
                )
                add = torch.minimum(add, room)
                if source == 0:  # minimum modulation: from off, at least P_min or nothing
                    off = u[:, j, 0] <= 1e-9
                    lift = off & (add > 0) & (add < hp_min)
                    add = torch.where(lift, torch.where(room >= hp_min, hp_min, 0.0), add)
                u[:, j, source] = u[:, j, source] + add
                deficit = deficit - add * g
                gain = gain * A[:, j]
        x = rollout(dyn, x0_c, u) + offset
    return x, u
