"""A simulated two-node house for the two-node model's tests: weather, data, a run."""

from __future__ import annotations

import numpy as np
import torch

from controller.learning.data import HourlyData
from controller.learning.two_node import TwoNodeParams, discretise_two_node
from controller.model.cop import StaffellCop

COP = StaffellCop()


def weather(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    hours = np.arange(n)
    t_out = 2.0 + 6 * np.sin(2 * np.pi * hours / 24) + rng.normal(0, 1, n)
    q_sol = np.clip(500 * np.sin(2 * np.pi * (hours - 6) / 24), 0, None)
    return t_out, q_sol


def hourly_data(
    t_in: np.ndarray, t_out: np.ndarray, q_sol: np.ndarray, u: np.ndarray
) -> HourlyData:
    return HourlyData.create(
        t_in_c=torch.tensor(t_in), t_out_c=torch.tensor(t_out), q_sol_wm2=torch.tensor(q_sol),
        u_kw=torch.tensor(u),
    )  # fmt: skip


def simulate(params: TwoNodeParams, hours: int, gains_kw: float, seed: int = 0,
              noise_c: float = 0.05) -> tuple[HourlyData, np.ndarray]:  # fmt: skip
    """Hourly data of a true two-node house under random heating; true states (B, N, 2)."""
    rng = np.random.default_rng(seed)
    B = params.batch_size
    t_out, q_sol = weather(hours, seed)
    t = torch.tensor(np.broadcast_to(t_out, (B, hours)).copy())
    q = torch.tensor(np.broadcast_to(q_sol, (B, hours)).copy())
    dyn = discretise_two_node(params, t, q, 1.0, COP)
    u = np.stack([rng.uniform(0, 2.5, (B, hours)), rng.uniform(0, 1, (B, hours)) ** 3], -1)
    z = torch.stack([params.base.T_m + 1.0, params.base.T_m], 1)
    zs = []
    for k in range(hours):
        zs.append(z)
        z = dyn.step(z, k, torch.tensor(u[:, k]), torch.full((B,), gains_kw, dtype=torch.float64))
    states = torch.stack(zs, 1).numpy()
    t_in = states[..., 0] + rng.normal(0, noise_c, (B, hours))
    data = hourly_data(t_in, np.broadcast_to(t_out, (B, hours)).copy(),
                 np.broadcast_to(q_sol, (B, hours)).copy(), u)  # fmt: skip
    return data, states
