r"""What homes and heat pumps need in the hourly plan: lockouts, a power cap, a minimum
modulation, a comfort band and hourly electricity prices.

All of it is per-building data of the planning problem (:class:`HourProblem`, built by
:func:`controller.agent.hourly.hour_problem`), batched over B buildings, so the service's cycle,
the fleet's batched cycle and the simulator plan with the same rules.

Lockouts (time-varying bounds). From the forecast outdoor temperature
:math:`T_{out,k}`, :math:`\bar u_{k,HP} = 0` where :math:`T_{out,k} < T_{HP,min}` (below
the heat pump's minimum operating temperature) and :math:`\bar u_{k,BH} = 0` where
:math:`T_{out,k} > T_{bal}` (above the balance point the heat pump covers the load).

Derivations and details: docs/learning.md, "The hour's problem".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from controller.learning import PlanningProblems
from controller.learning.away import away_steps_of, plan_tracking
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel, simulate_hours
from controller.reward import reward_eq7

#: κ multipliers tried every hour (0: ignore the tariff's shape).
KAPPA_GRID: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0)
BAND_MARGIN_C = 0.2
_TINY_KW = 1e-4  # a planned power below this is off
_PASSES = 4


@dataclass(frozen=True)
class HourProblem(PlanningProblems):
    """A building's hourly planning problem with the home's rules, B buildings.

    Beyond :class:`~controller.learning.PlanningProblems` (whose ``u_min_kw``,
    ``u_max_kw`` are here (B, T, 2) with the lockouts and the cap, and whose
    ``x_target_c`` is what the MPC tracks: the comfort target shifted into the band):

    Attributes
    ----------
    comfort_target_c:
        (B, T) the target Eq. 7 scores against (hold, away or comfort schedule), °C.
    band_c:
        (B,) comfort band half-width, °C (0: none).
    price_usd_per_kwh:
        (B, T) energy price of each step, $/kWh.
    w_c, w_d:
        (B,) discomfort ($/°C/h) and peak ($/kW) prices of Eq. 7.
    hp_min_kw:
        (B,) minimum heat-pump modulation, kW (0: none).
    power_cap_kw:
        (B,) household cap on P_HP + P_BH, kW (inf: none).
    min_indoor_c:
        (B,) comfort floor, °C: no plan predicts below it (:mod:`controller.agent.comfort_floor`;
        None: none).
    u_floor_max_kw:
        (B, T, 2) the bounds the floor's repair may plan up to (backup heat regardless of
        the balance point), kW.
    """

    comfort_target_c: Tensor | None = None
    band_c: Tensor | None = None
    price_usd_per_kwh: Tensor | None = None
    w_c: Tensor | None = None
    w_d: Tensor | None = None
    hp_min_kw: Tensor | None = None
    power_cap_kw: Tensor | None = None
    min_indoor_c: Tensor | None = None
    u_floor_max_kw: Tensor | None = None

    @property
    def has_tariff(self) -> Tensor:
        """(B,) bool: the price changes over the horizon."""
        if self.price_usd_per_kwh is None:
            return torch.zeros(self.count, dtype=torch.bool)
        p = self.price_usd_per_kwh
        return (p.amax(1) - p.amin(1)) > 1e-9


def equipment_bounds(
    t_out_c: Tensor,
    u_max_kw: Tensor,
    *,
    hp_lockout_below_c: Tensor,
    bh_lockout_above_c: Tensor,
    power_cap_kw: Tensor,
) -> tuple[Tensor, Tensor]:
    """The power bounds the equipment allows in each step.

    Parameters
    ----------
    t_out_c:
        (B, T) forecast outdoor temperature, °C.
    u_max_kw:
        (B, 2) heat-pump and backup-heater limits, kW.
    hp_lockout_below_c, bh_lockout_above_c:
        (B,) lockout temperatures, °C (NaN: no lockout).
    power_cap_kw:
        (B,) cap on P_HP + P_BH, kW (inf: no cap).

    Returns
    -------
    tuple of Tensor
        (lo, hi), each (B, T, 2) kW.
    """
    B, T = t_out_c.shape
    hi = u_max_kw[:, None, :].expand(B, T, 2).clone()
    hp_off = t_out_c < hp_lockout_below_c[:, None]  # NaN compares False: no lockout
    bh_off = t_out_c > bh_lockout_above_c[:, None]
    hi[..., 0] = torch.where(hp_off, 0.0, hi[..., 0])
    hi[..., 1] = torch.where(bh_off, 0.0, hi[..., 1])
    hi = torch.minimum(hi, power_cap_kw[:, None, None].to(hi.dtype))
    return torch.zeros_like(hi), hi


def band_target(target_c: Tensor, band_c: Tensor) -> Tensor:
    """(B, T) what the MPC tracks: the band's lower edge plus :data:`BAND_MARGIN_C`."""
    return target_c - torch.clamp(band_c - BAND_MARGIN_C, min=0.0)[:, None]


def price_linear_cost(
    price_usd_per_kwh: Tensor, cost: CostParams, u_max_kw: Tensor, w_d: Tensor
) -> Tensor:
    """(B, T, 2) linear control cost s for κ = 1 (docs/learning.md), in 1/kW.

    Parameters
    ----------
    price_usd_per_kwh:
        (B, T) hourly tariff, $/kWh.
    cost:
        θ_cost, each field (B,).
    u_max_kw:
        (B, 2) heat-pump and backup-heater limits, kW.
    w_d:
        (B,) demand price, $/kW.
    """
    T = price_usd_per_kwh.shape[1]
    mean = price_usd_per_kwh.mean(1)
    level = torch.clamp(mean.abs() + w_d / T, min=1e-6)
    r = torch.stack([cost.R1, cost.R2], dim=1)
    sigma = r * u_max_kw / (2.0 * level[:, None])
    return (price_usd_per_kwh - mean[:, None])[:, :, None] * sigma[:, None, :]


def plan_reward(problem: HourProblem, x_c: Tensor, u_kw: Tensor, dt_h: float = 1.0) -> Tensor:
    """(B,) Eq. 7 reward ($) of plans under the problem's hourly prices and band.

    Parameters
    ----------
    problem:
        The hour's problem, one per building.
    x_c:
        (B, T) planned temperatures at the end of each step, °C.
    u_kw:
        (B, T, 2) planned powers, kW.
    dt_h:
        Step length, hours.
    """
    target = problem.comfort_target_c if problem.comfort_target_c is not None else None
    B = problem.count
    zeros = torch.zeros(B, dtype=x_c.dtype)
    return reward_eq7(
        x_c, u_kw, problem.x_target_c if target is None else target,
        w_c=problem.w_c if problem.w_c is not None else zeros + 0.2,
        w_e=problem.price_usd_per_kwh if problem.price_usd_per_kwh is not None else zeros + 0.15,
        w_d=problem.w_d if problem.w_d is not None else zeros + 0.8,
        band_c=problem.band_c if problem.band_c is not None else zeros, dt_h=dt_h,
        below_only=away_steps_of(problem),
    )  # fmt: skip


def _solve(
    params: ThermalParams,
    cost: CostParams,
    problem: PlanningProblems,
    lo: Tensor,
    hi: Tensor,
    u_lin: Tensor | None,
    u_init: Tensor | None,
    dt_h: float,
    cop: CopModel,
) -> tuple[Tensor, Tensor, int]:
    """x (B, T), u (B, T, 2) and QP iterations of the plan, one-sided on away steps
    (:func:`controller.learning.away.plan_tracking`: only the buildings with away steps
    are re-solved, so one home away does not multiply a whole fleet's solves)."""
    sol = plan_tracking(
        params, cost, problem.x0_c, problem.t_out_c, problem.q_sol_wm2, problem.x_target_c,
        lo, hi, away_steps_of(problem), u_lin=u_lin, u_init=u_init, dt_h=dt_h, cop=cop,
    )  # fmt: skip
    return sol.x, sol.u, sol.iterations


def _bounds3(problem: PlanningProblems) -> tuple[Tensor, Tensor]:
    B, T = problem.t_out_c.shape
    lo, hi = problem.u_min_kw, problem.u_max_kw
    if lo.ndim == 2:
        lo = lo[:, None, :].expand(B, T, 2)
    if hi.ndim == 2:
        hi = hi[:, None, :].expand(B, T, 2)
    return lo.clone(), hi.clone()


def choose_kappa(
    params: ThermalParams,
    cost: CostParams,
    problem: HourProblem,
    *,
    u_init: Tensor | None = None,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
    grid: Sequence[float] = KAPPA_GRID,
) -> tuple[Tensor, Tensor]:
    """κ with the best Eq. 7 reward over ``grid`` and the linear cost it gives. One MPC solve of
    K·B problems.

    Parameters
    ----------
    params, cost:
        θ_state and θ_cost, each field (B,).
    problem:
        This hour's problem, one per building.
    u_init:
        Optional (B, T, 2) warm start, kW.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    grid:
        The K candidate values of κ.

    Returns
    -------
    tuple of Tensor
        κ (B,) and the (B, T, 2) linear cost in 1/kW (zeros where the price is flat).
    """
    B = problem.count
    assert problem.price_usd_per_kwh is not None
    lo, hi = _bounds3(problem)
    nominal = hi.amax(1)
    w_d = problem.w_d if problem.w_d is not None else torch.zeros(B, dtype=lo.dtype)
    base = price_linear_cost(problem.price_usd_per_kwh, cost, nominal, w_d)
    K = len(grid)
    idx = torch.arange(B).repeat(K)
    kap = torch.as_tensor(list(grid), dtype=base.dtype).repeat_interleave(B)
    rep = HourProblem(*(_take(getattr(problem, f.name), idx) for f in fields(HourProblem)))  # type: ignore[arg-type]
    with torch.no_grad():
        x, u, _ = _solve(
            params.select(idx), cost.select(idx), rep, lo[idx], hi[idx],
            base[idx] * kap[:, None, None], None if u_init is None else u_init[idx], dt_h, cop,
        )  # fmt: skip
        reward = plan_reward(rep, x, u, dt_h).reshape(K, B)
    best = torch.as_tensor(list(grid), dtype=base.dtype)[reward.argmax(0)]
    best = torch.where(problem.has_tariff, best, torch.zeros_like(best))
    return best, base * best[:, None, None]


def _take(value: Tensor | None, idx: Tensor) -> Tensor | None:
    return None if value is None else value[idx]


def _tiny_hp(u_hp: Tensor, hp_min: Tensor) -> Tensor:
    return (u_hp > _TINY_KW) & (u_hp < hp_min[:, None] - 1e-9)


def _rounded_hp(u_hp: Tensor, hp_min: Tensor, hi_hp: Tensor) -> Tensor:
    """0 or the minimum, whichever is nearer (0 where the minimum is above the bound)."""
    up = (u_hp >= 0.5 * hp_min[:, None]) & (hp_min[:, None] <= hi_hp + 1e-9)
    return torch.where(up, hp_min[:, None].expand_as(u_hp), torch.zeros_like(u_hp))


def enforce_equipment(
    params: ThermalParams,
    cost: CostParams,
    problem: HourProblem,
    u_lin: Tensor | None,
    *,
    u_init: Tensor | None = None,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[Tensor, Tensor, int]:
    """Plan with the cap and the minimum modulation holding in every hour.

    Parameters
    ----------
    params, cost:
        θ_state and θ_cost, each field (B,).
    problem:
        This hour's problem, one per building.
    u_lin:
        Optional (B, T, 2) linear cost on the controls, 1/kW.
    u_init:
        Optional (B, T, 2) warm start, kW.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple
        x (B, T) °C, u (B, T, 2) kW and the solver iterations of the last solve.
    """
    B = problem.count
    lo, hi = _bounds3(problem)
    dtype = lo.dtype
    hp_min = problem.hp_min_kw if problem.hp_min_kw is not None else torch.zeros(B, dtype=dtype)
    cap = (
        problem.power_cap_kw
        if problem.power_cap_kw is not None
        else torch.full((B,), float("inf"), dtype=dtype)
    )
    x, u, iterations = _solve(params, cost, problem, lo, hi, u_lin, u_init, dt_h, cop)
    for _ in range(_PASSES):
        tiny = _tiny_hp(u[..., 0], hp_min)
        over = u.sum(-1) > cap[:, None] + 1e-6
        if not bool(tiny.any() or over.any()):
            return x, u, iterations
        fixed = _rounded_hp(u[..., 0], hp_min, hi[..., 0])
        lo[..., 0] = torch.where(tiny, fixed, lo[..., 0])
        hi[..., 0] = torch.where(tiny, fixed, hi[..., 0])
        room = torch.clamp(cap[:, None] - torch.maximum(u[..., 0], lo[..., 0]), min=0.0)
        hi[..., 1] = torch.where(over, torch.minimum(hi[..., 1], room), hi[..., 1])
        lo = torch.minimum(lo, hi)
        x, u, iterations = _solve(params, cost, problem, lo, hi, u_lin, u, dt_h, cop)
    # Last resort: project, then roll the model out under the projected powers.
    u = u.clone()
    hp = u[..., 0]
    hp = torch.where(_tiny_hp(hp, hp_min), _rounded_hp(hp, hp_min, hi[..., 0]), hp)
    hp = torch.minimum(hp, cap[:, None])
    bh = torch.minimum(u[..., 1], torch.clamp(cap[:, None] - hp, min=0.0))
    u = torch.stack([hp, bh], dim=-1)
    x = simulate_hours(params, problem.x0_c, u, problem.t_out_c, problem.q_sol_wm2, dt_h, cop)
    return x, u, iterations


def _cat(values: Sequence[Tensor | None]) -> Tensor | None:
    """The batch of per-building values; None where any building has none."""
    present = [v for v in values if v is not None]
    return torch.cat(present) if len(present) == len(values) else None


def stack_problems(problems: Sequence[PlanningProblems]) -> PlanningProblems:
    """One batch from per-building problems (each a batch of its own), keeping every home
    field; ``building`` is renumbered 0…B−1. Bounds are broadcast to (B, T, 2)."""
    if not problems:
        raise ValueError("problems: need at least one")
    if not all(isinstance(p, HourProblem) for p in problems):
        parts = {
            f.name: _cat([getattr(p, f.name) for p in problems]) for f in fields(PlanningProblems)
        }
        parts["building"] = torch.arange(sum(p.count for p in problems))
        return PlanningProblems(**parts)  # type: ignore[arg-type]
    out: dict[str, Tensor | None] = {}
    for f in fields(HourProblem):
        values = [getattr(p, f.name) for p in problems]
        if f.name in ("u_min_kw", "u_max_kw"):
            values = [_bounds3(p)[0 if f.name == "u_min_kw" else 1] for p in problems]
        out[f.name] = _cat(values)
    out["building"] = torch.arange(sum(p.count for p in problems))
    return HourProblem(**out)  # type: ignore[arg-type]
