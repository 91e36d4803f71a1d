"""Random, well-posed MPC cases (batched over buildings) and their solve."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor

from controller import (
    CostParams,
    MpcSolution,
    ParamBounds,
    ThermalParams,
    mpc_plan,
)

DT = torch.float64


T = 24


@dataclass
class Case:
    """One batch of MPC inputs (the arguments of mpc_plan)."""

    params: ThermalParams
    cost: CostParams
    x0: Tensor
    t_out: Tensor
    q_sol: Tensor
    target: Tensor
    lo: Tensor
    hi: Tensor

    def horizon(self, start: int, stop: int) -> Case:
        """The same houses with the forecasts and targets of steps start..stop-1."""
        window = slice(start, stop)
        return replace(
            self,
            t_out=self.t_out[:, window],
            q_sol=self.q_sol[:, window],
            target=self.target[:, window],
        )


def random_case(B: int, seed: int, T: int = T, dtype: torch.dtype = DT) -> Case:
    """Random plausible houses, costs, weather and bounds (mostly some bound active)."""
    g = torch.Generator().manual_seed(seed)

    def uniform(lo: float, hi: float, *shape: int) -> Tensor:
        return (lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=DT)).to(dtype)

    low, high = ParamBounds().low_high(DT)
    frac = torch.rand(B, 6, generator=g, dtype=DT)
    state = low + (high - low) * frac
    state[:, :3] = torch.exp(low[:3].log() + (high[:3].log() - low[:3].log()) * frac[:, :3])
    params = ThermalParams.from_tensor(state.to(dtype))
    cost = CostParams(
        O=torch.exp(uniform(-1, 4, B)),
        R1=torch.exp(uniform(-4, 1, B)),
        R2=torch.exp(uniform(-4, 1, B)),
    )
    t_out = uniform(-15, 15, B, 1) + uniform(-5, 5, B, T)
    q_sol = uniform(0, 600, B, T)
    return Case(
        params=params,
        cost=cost,
        x0=uniform(14, 24, B),
        t_out=t_out,
        q_sol=q_sol,
        target=uniform(18, 23, B, 1) + uniform(-1, 1, B, T),
        lo=torch.zeros(B, 2, dtype=dtype),
        hi=torch.stack([uniform(0.5, 6, B), uniform(0.0, 8, B)], 1),
    )


def solve_case(case: Case, **kwargs: Any) -> MpcSolution:
    return mpc_plan(
        case.params,
        case.cost,
        case.x0,
        case.t_out,
        case.q_sol,
        case.target,
        case.lo,
        case.hi,
        **kwargs,
    )
