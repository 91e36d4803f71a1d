r"""Planning from an estimated state with the two-node model and an offset-free disturbance.

The MPC kernel (:mod:`controller.solver.box_qp`) is a scalar-state QP. The two-node model's air
row, along a known mass trajectory :math:`T_{m,k}` and with the estimated disturbance
:math:`\hat d`, is a scalar LTV system of exactly the 2R1C's form, so the whole planning
pipeline of :func:`controller.agent.hourly.plan` (tariff weight, away periods, equipment rules)
runs on *equivalent* 2R1C parameters and an equivalent drive (``docs/model.md``, "Planning
with the mass node"). The mass trajectory follows from the plan itself: plan, roll the
two-node model out under the planned powers, replan along the new mass trajectory, until
it moves by less than ``mass_tol_c`` (a few passes; the mass is slow). The returned
temperatures are the two-node model's rollout of the returned powers.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
from torch import Tensor

from controller.agent.config import AgentConfig, AgentError, AgentModel
from controller.agent.hourly import HourPlan, plan
from controller.agent.problem import HourProblem
from controller.learning.planning import PlanningProblems
from controller.learning.two_node import (
    Estimate,
    TwoNodeParams,
    discretise_two_node,
    rollout_two_node,
)
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel

# Aperture of the equivalent model's drive channel, m² (any positive value: the drive is
# scaled by it).
_UNIT_APERTURE_M2 = 1.0


def equivalent_problem(
    params: TwoNodeParams,
    estimate: Estimate,
    problem: PlanningProblems,
    mass_c: Tensor,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[ThermalParams, PlanningProblems]:
    r"""2R1C parameters and a problem whose discretisation is the two-node air row.

    With the air row :math:`T_{k+1} = A_{00} T_k + A_{01} T_{m,k} + b_0 (q_k + \hat d)`,
    the equivalent parameters have :math:`e^{a'\Delta t} = A_{00}`, gain
    :math:`\gamma' = b_0`, the same R_out and η, T_m' = 0, α' = 1 m², and the irradiance
    channel carries :math:`Q'_k = 1000\,(A_{01} T_{m,k}/b_0 + \alpha Q_{sol,k}/1000 +
    \hat d)` W/m².

    Parameters
    ----------
    params:
        The model, (B,) each.
    estimate:
        The filter's estimate now (only ``d_kw`` is used here).
    problem:
        This hour's problem; its ``t_out_c`` and ``q_sol_wm2`` (B, T) are the forecast.
    mass_c:
        (B, T) mass temperature at the start of each step, °C.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    dyn = discretise_two_node(params, problem.t_out_c, problem.q_sol_wm2, dt_h, cop)
    a00, a01, b0 = dyn.Ad[:, 0, 0], dyn.Ad[:, 0, 1], dyn.b[:, 0]
    a = torch.log(a00) / dt_h
    c_eq = (a00 - 1.0) / (a * b0)
    p = params.base
    inv_r_m = -a * c_eq - 1.0 / p.R_out
    eq = ThermalParams(
        C=c_eq,
        R_m=1.0 / inv_r_m,
        R_out=p.R_out.clone(),
        T_m=torch.zeros_like(p.T_m),
        eta=p.eta.clone(),
        alpha=torch.full_like(p.alpha, _UNIT_APERTURE_M2),
    )
    drive_kw = (
        a01[:, None] * mass_c / b0[:, None]
        + p.alpha[:, None] * problem.q_sol_wm2 / 1000.0
        + estimate.d_kw[:, None]
    )
    q_eq = 1000.0 * drive_kw / _UNIT_APERTURE_M2
    return eq, replace(problem, q_sol_wm2=q_eq)


def plan_estimated(
    model: AgentModel,
    params: TwoNodeParams,
    estimate: Estimate,
    problem: PlanningProblems | HourProblem,
    config: AgentConfig | None = None,
    *,
    u_init: Tensor | None = None,
    cop: CopModel = DEFAULT_COP,
    passes: int = 4,
    mass_tol_c: float = 1e-3,
) -> HourPlan:
    """Plan this hour from the estimated mass temperature and disturbance.

    ``model`` supplies θ_cost (its θ_state is not used: ``params`` is the model);
    ``problem.x0_c`` is the air temperature now. Returns x (B, T): the two-node rollout
    of the planned u (B, T, 2) from (x0, T_m estimate) with the disturbance held.

    Parameters
    ----------
    model:
        The agent's model of B buildings; only its θ_cost is used.
    params:
        The two-node model (or 2R1C, 1/C_m = 0), (B,) each.
    estimate:
        The filter's estimate now: mass temperature (°C) and disturbance (kW), (B,) each.
    problem:
        This hour's planning problem, one per building: ``x0_c`` (B,) the air temperature
        now (°C), the forecast ``t_out_c``, ``q_sol_wm2`` (B, T).
    config:
        Options; defaults to :class:`~controller.agent.config.AgentConfig`.
    u_init:
        (B, T, 2) warm start of the first pass's QP, kW (default: none).
    cop:
        COP model of the heat pump.
    passes:
        Most plan-and-rollout passes along the mass trajectory, ≥ 1.
    mass_tol_c:
        The passes stop once the mass trajectory moves by less than this, °C.

    Raises
    ------
    AgentError
        As :func:`controller.agent.hourly.plan`, or for an estimate that is not finite.
    """
    cfg = config or AgentConfig()
    if passes < 1:
        raise AgentError(f"passes: need ≥ 1, got {passes}")
    if not (
        bool(torch.isfinite(estimate.t_mass_c).all()) and bool(torch.isfinite(estimate.d_kw).all())
    ):
        raise AgentError("the state estimate is not finite")
    B, T = problem.t_out_c.shape
    dyn = discretise_two_node(params, problem.t_out_c, problem.q_sol_wm2, cfg.dt_h, cop)
    z0 = torch.stack([problem.x0_c, estimate.t_mass_c], dim=1)
    mass = estimate.t_mass_c[:, None].expand(B, T).clone()
    result: HourPlan | None = None
    warm = u_init
    for _ in range(passes):
        eq, eq_problem = equivalent_problem(params, estimate, problem, mass, cfg.dt_h, cop)
        result = plan(AgentModel(eq, model.calibration), eq_problem, cfg, u_init=warm, cop=cop)
        z = rollout_two_node(dyn, z0, result.u_kw, estimate.d_kw)
        new_mass = torch.cat([z0[:, 1:], z[:, :-1, 1]], dim=1)
        moved = float((new_mass - mass).abs().max())
        mass, warm = new_mass, result.u_kw
        if not math.isfinite(moved):
            raise AgentError("the two-node rollout of the plan is not finite")
        if moved < mass_tol_c:
            break
    assert result is not None
    x = rollout_two_node(dyn, z0, result.u_kw, estimate.d_kw)[..., 0]
    return HourPlan(x, result.u_kw, result.iterations, result.kappa)
