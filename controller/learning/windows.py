"""Fully observed planning windows cut from hourly history, batched as (window, building).

An imitation or calibration step solves one MPC per window: the window that starts at
hour s has L transitions s → s+L, its initial state is the observed ``t_in_c[s]``, its
forecast the observed disturbances of hours s … s+L−1, and its observed actions
``u_kw[s : s+L]``. Only windows whose L+1 rows are all observed are used, so a gap
never reaches the MPC.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError


@dataclass(frozen=True)
class Windows:
    """P windows (the MPC batch); every tensor's first dimension is P.

    Attributes
    ----------
    building:
        (P,) int64 index of the building each window belongs to.
    start:
        (P,) int64 first hour of each window.
    x0_c:
        (P,) observed temperature at the window start, °C.
    t_out_c, q_sol_wm2:
        (P, L) disturbances over the window.
    x_obs_c:
        (P, L) observed temperature after each step, °C.
    u_obs_kw:
        (P, L, 2) observed powers, kW.
    x_target_c:
        (P, L) comfort target for the temperature after each step, °C.
    """

    building: Tensor
    start: Tensor
    x0_c: Tensor
    t_out_c: Tensor
    q_sol_wm2: Tensor
    x_obs_c: Tensor
    u_obs_kw: Tensor
    x_target_c: Tensor

    @property
    def count(self) -> int:
        """Number of windows (over all buildings)."""
        return int(self.building.shape[0])


def cut_windows(
    data: HourlyData, x_target_c: Tensor, length_h: int = 24, stride_h: int = 24
) -> Windows:
    """All fully observed windows of ``length_h`` transitions, every ``stride_h`` hours.

    Parameters
    ----------
    data:
        Hourly series (B, N).
    x_target_c:
        (B, N) comfort target for the temperature at the start of each hour, °C; the
        target of step k of a window is that of the hour the step ends in.
    length_h, stride_h:
        Window length (transitions) and spacing (hours).

    Raises
    ------
    LearningError
        If a building has no fully observed window.
    """
    if length_h < 1 or stride_h < 1:
        raise LearningError(f"window: need length_h, stride_h ≥ 1, got {length_h}, {stride_h}")
    target = torch.as_tensor(x_target_c, dtype=data.t_in_c.dtype)
    if tuple(target.shape) != tuple(data.t_in_c.shape):
        raise LearningError(
            f"x_target_c: shape {tuple(target.shape)} does not match "
            f"data {tuple(data.t_in_c.shape)}"
        )
    if not bool(torch.isfinite(target).all()):
        raise LearningError("x_target_c: contains non-finite values")
    starts = torch.arange(0, data.hours - length_h, stride_h)
    if starts.numel() == 0:
        raise LearningError(f"data: {data.hours} hours are too few for one {length_h}-hour window")
    rows = starts[:, None] + torch.arange(length_h + 1)  # (W, L+1)
    complete = data.mask[:, rows].all(-1)  # (B, W)
    empty = ~complete.any(1)
    if bool(empty.any()):
        b = int(empty.nonzero()[0, 0])
        raise LearningError(f"data: building {b} has no fully observed {length_h}-hour window")
    building, w = complete.nonzero(as_tuple=True)
    start = starts[w]
    steps = start[:, None] + torch.arange(length_h)  # (P, L)
    after = steps + 1
    return Windows(
        building=building,
        start=start,
        x0_c=data.t_in_c[building, start],
        t_out_c=data.t_out_c[building[:, None], steps],
        q_sol_wm2=data.q_sol_wm2[building[:, None], steps],
        x_obs_c=data.t_in_c[building[:, None], after],
        u_obs_kw=data.u_kw[building[:, None], steps],
        x_target_c=target[building[:, None], after],
    )


def per_building_mean(values: Tensor, building: Tensor, batch: int) -> Tensor:
    """(B,) mean of the (P,) ``values`` over each building's windows."""
    total = torch.zeros(batch, dtype=values.dtype).index_add(0, building, values)
    count = torch.zeros(batch, dtype=values.dtype).index_add(0, building, torch.ones_like(values))
    return total / count
