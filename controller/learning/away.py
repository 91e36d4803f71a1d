r"""Calibration plans with one-sided discomfort on away steps, as the hourly plan has.

A home's hourly problem (:class:`controller.agent.problem.HourProblem`) marks the steps that
end in an away period (``away_steps``): there only being colder than the target costs, in
Eq. 7 (``below_only`` of :func:`controller.reward.reward_eq7`) and in the MPC's tracking
cost (:mod:`controller.solver.one_sided`). θ_cost calibration (paper and shaped form) plans and
scores the same problem, so it must do the same: otherwise it tunes θ_cost for a plan
that holds the away target both ways, which is not the plan the home gets.

Derivations and details: docs/learning.md, "Away hours in calibration".
"""

from __future__ import annotations

import torch
from torch import Tensor

from controller.learning.errors import LearningError
from controller.learning.problems import PlanningProblems
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel
from controller.mpc import MpcSolution, mpc_plan
from controller.solver.one_sided import one_sided_objective, solve_one_sided

__all__ = ["away_steps_of", "plan_tracking"]


def away_steps_of(problems: PlanningProblems) -> Tensor | None:
    """(P, T) bool away steps of a problem batch (``away_steps`` of a home problem), or
    None when it has none (a history problem, or no step away)."""
    steps = problems.away_steps
    if steps is None or not bool(steps.any()):
        return None
    target = problems.x_target_c
    if tuple(steps.shape) != tuple(target.shape):
        raise LearningError(
            f"away_steps: expected shape {tuple(target.shape)}, got {tuple(steps.shape)}"
        )
    return steps.to(torch.bool)


def plan_tracking(
    params: ThermalParams,
    cost: CostParams,
    x0_c: Tensor,
    t_out_c: Tensor,
    q_sol_wm2: Tensor,
    target_c: Tensor,
    u_min_kw: Tensor,
    u_max_kw: Tensor,
    away: Tensor | None,
    *,
    u_lin: Tensor | None = None,
    u_init: Tensor | None = None,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> MpcSolution:
    """The MPC plan of P problems (θ already one per problem), one-sided on ``away``.

    Parameters
    ----------
    params, cost:
        θ_state and θ_cost, each field (P,).
    x0_c:
        (P,) indoor temperature at the start, °C.
    t_out_c, q_sol_wm2:
        (P, T) forecast outdoor temperature (°C) and solar irradiance (W/m²).
    target_c:
        (P, T) target for the temperature at the end of each step, °C.
    u_min_kw, u_max_kw:
        (P, 2) or (P, T, 2) power bounds, kW.
    away:
        (P, T) bool: steps where only being colder than the target costs; None: none.
    u_lin:
        Optional (P, T, 2) linear cost on the controls, 1/kW.
    u_init:
        Optional (P, T, 2) warm start, kW.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    MpcSolution
        As :func:`controller.mpc.mpc_plan`; raises what it raises (the callers turn it
        into :class:`LearningError`).
    """

    def rows(index: Tensor, one_sided: bool) -> tuple[Tensor, Tensor, int]:
        p, c = params.select(index), cost.select(index)
        lo, hi, r = u_min_kw[index], u_max_kw[index], target_c[index]
        s = None if u_lin is None else u_lin[index]
        start = None if u_init is None else u_init[index]

        def tracking(target: Tensor, warm: Tensor | None) -> tuple[Tensor, Tensor, int]:
            sol = mpc_plan(
                p, c, x0_c[index], t_out_c[index], q_sol_wm2[index], target, lo, hi, dt_h,
                cop=cop, u_lin=s, u_init=warm,
            )  # fmt: skip
            return sol.x, sol.u, sol.iterations

        if not one_sided or away is None:
            return tracking(r, start)
        steps = away[index]
        weights = torch.stack([c.R1, c.R2], dim=1).detach()
        o_weight, s_fixed = c.O.detach(), None if s is None else s.detach()

        def objective(x_c: Tensor, u_kw: Tensor) -> Tensor:
            return one_sided_objective(x_c, u_kw, r.detach(), steps, o_weight, weights, s_fixed)

        res = solve_one_sided(tracking, r, steps, objective=objective, u_init=start)
        return res.x, res.u, res.iterations

    everyone = torch.arange(x0_c.shape[0])
    if away is None:
        x, u, its = rows(everyone, False)
        return MpcSolution(x, u, its)
    some = away.any(1)
    if bool(some.all()):
        x, u, its = rows(everyone, True)
        return MpcSolution(x, u, its)
    groups = [(some.nonzero()[:, 0], True), ((~some).nonzero()[:, 0], False)]
    parts = [rows(index, one_sided) for index, one_sided in groups]
    # Concatenate and undo the grouping (autograd-friendly, no in-place writes).
    back = torch.argsort(torch.cat([index for index, _ in groups]))
    x = torch.cat([part[0] for part in parts])[back]
    u = torch.cat([part[1] for part in parts])[back]
    return MpcSolution(x, u, max(part[2] for part in parts))
