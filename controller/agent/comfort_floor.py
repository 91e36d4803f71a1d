"""The comfort floor: no plan predicts the house below ``min_indoor_c``.

Eq. 7 prices discomfort linearly, so a cheap discomfort price (or a forecast cold spell
with the heat pump at its limit) can make the cheapest plan let a home cool far below its
target. A home sets a floor (default 16 °C) below which no plan may predict it. The MPC
tracks the target raised to the floor (:func:`floor_target`); after the solve,
:func:`enforce_floor` rolls the plan out on the model and raises power wherever a
predicted temperature is below the floor, the heat pump first (latest step first), then
the backup heater. Where even full power cannot keep the house above the floor, the
repaired plan recovers as fast as the equipment allows: never a reason to fail.

Derivations and details: docs/learning.md, "The comfort floor".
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
