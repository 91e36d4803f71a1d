"""The MPC batch of planning problems (:class:`PlanningProblems`): a leaf of the
learning layer that planning, calibration, shaping and the away passes all take."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from controller.learning.windows import Windows

__all__ = ["PlanningProblems"]


@dataclass(frozen=True)
class PlanningProblems:
    """P planning problems (the MPC batch) and the building each belongs to.

    Attributes
    ----------
    building:
        (P,) int64 building index.
    x0_c:
        (P,) start temperature, °C.
    t_out_c, q_sol_wm2, x_target_c:
        (P, T) forecast and comfort target for the temperature after each step.
    u_min_kw, u_max_kw:
        (P, 2) power bounds, kW.
    away_steps:
        (P, T) bool: steps ending in an away period, where only being colder than the
        target costs (one-sided discomfort); None: no step is away.
    """

    building: Tensor
    x0_c: Tensor
    t_out_c: Tensor
    q_sol_wm2: Tensor
    x_target_c: Tensor
    u_min_kw: Tensor
    u_max_kw: Tensor
    away_steps: Tensor | None = None

    @classmethod
    def from_windows(cls, windows: Windows, u_max_kw: Tensor) -> PlanningProblems:
        """Problems from history windows: observed start states and days as forecasts.

        ``u_max_kw`` is (B, 2); the minimum is 0.
        """
        hi = torch.as_tensor(u_max_kw, dtype=windows.x0_c.dtype)[windows.building]
        return cls(
            building=windows.building,
            x0_c=windows.x0_c,
            t_out_c=windows.t_out_c,
            q_sol_wm2=windows.q_sol_wm2,
            x_target_c=windows.x_target_c,
            u_min_kw=torch.zeros_like(hi),
            u_max_kw=hi,
        )

    def select(self, index: Tensor) -> PlanningProblems:
        """The problems at ``index`` (an int64 index or a bool mask over P), every field."""
        fields = dataclasses.fields(PlanningProblems)
        parts = {f.name: None if (v := getattr(self, f.name)) is None else v[index] for f in fields}
        return PlanningProblems(**parts)  # type: ignore[arg-type]  # only away_steps may be None

    @staticmethod
    def concat(batches: Sequence[PlanningProblems]) -> PlanningProblems:
        """One batch of the problems of ``batches``, in order (``building`` kept as given);
        ``away_steps`` is None unless every batch has it."""
        parts: dict[str, Tensor | None] = {}
        for f in dataclasses.fields(PlanningProblems):
            values = [getattr(b, f.name) for b in batches]
            present = [v for v in values if v is not None]
            parts[f.name] = torch.cat(present) if len(present) == len(values) else None
        return PlanningProblems(**parts)  # type: ignore[arg-type]

    @property
    def count(self) -> int:
        """Number of planning problems (windows over all buildings)."""
        return int(self.building.shape[0])
