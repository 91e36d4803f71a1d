"""Batched physical and cost parameters, their bounds and parameterisations.

Every tensor has the building as its first dimension: a fleet of one is a batch of one.

Derivations and details: docs/model.md, "Parameters".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import torch
from torch import Tensor

STATE_NAMES: tuple[str, ...] = ("C", "R_m", "R_out", "T_m", "eta", "alpha")
STATE_UNITS: dict[str, str] = {
    "C": "kWh/°C",
    "R_m": "°C/kW",
    "R_out": "°C/kW",
    "T_m": "°C",
    "eta": "1",
    "alpha": "m²",
}
COST_NAMES: tuple[str, ...] = ("O", "R1", "R2")

# Parameters whose plausible range spans orders of magnitude are mapped in log space.
_LOG_SCALED = frozenset({"C", "R_m", "R_out"})


class ParameterError(ValueError):
    """Parameters that are malformed or physically impossible."""


def _as_batch(value: float | Sequence[float] | Tensor, dtype: torch.dtype) -> Tensor:
    t = torch.as_tensor(value, dtype=dtype)
    return t.reshape(1) if t.ndim == 0 else t


@dataclass(frozen=True)
class ThermalParams:
    """θ_state for B buildings; every field is a tensor of shape (B,)."""

    C: Tensor
    R_m: Tensor
    R_out: Tensor
    T_m: Tensor
    eta: Tensor
    alpha: Tensor

    def __post_init__(self) -> None:
        shapes = {tuple(getattr(self, n).shape) for n in STATE_NAMES}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ParameterError(f"ThermalParams: every field must have shape (B,), got {shapes}")

    @property
    def batch_size(self) -> int:
        """Number of buildings B."""
        return int(self.C.shape[0])

    @classmethod
    def create(
        cls,
        *,
        C: float | Sequence[float] | Tensor,
        R_m: float | Sequence[float] | Tensor,
        R_out: float | Sequence[float] | Tensor,
        T_m: float | Sequence[float] | Tensor,
        eta: float | Sequence[float] | Tensor,
        alpha: float | Sequence[float] | Tensor,
        dtype: torch.dtype = torch.float64,
    ) -> ThermalParams:
        """Build from scalars (a batch of one) or equal-length sequences.

        Parameters
        ----------
        C:
            Thermal capacitance, kWh/°C.
        R_m, R_out:
            Resistances to the thermal mass and to outdoors, °C/kW.
        T_m:
            Thermal-mass temperature, °C.
        eta:
            Backup-heater efficiency.
        alpha:
            Solar aperture, m² (kW of gain per kW/m² of irradiance).
        dtype:
            Dtype of the tensors.
        """
        values = [_as_batch(v, dtype) for v in (C, R_m, R_out, T_m, eta, alpha)]
        batch = max(v.shape[0] for v in values)
        values = [v.expand(batch).clone() if v.shape[0] == 1 else v for v in values]
        return cls(*values)

    @classmethod
    def from_tensor(cls, stacked: Tensor) -> ThermalParams:
        """From a (B, 6) tensor whose columns follow :data:`STATE_NAMES`."""
        if stacked.ndim != 2 or stacked.shape[1] != len(STATE_NAMES):
            raise ParameterError(f"expected shape (B, 6), got {tuple(stacked.shape)}")
        return cls(*stacked.unbind(dim=1))

    @classmethod
    def from_dicts(
        cls, rows: Sequence[Mapping[str, float]], dtype: torch.dtype = torch.float64
    ) -> ThermalParams:
        """From one mapping per building with the keys of :data:`STATE_NAMES`."""
        missing = [n for row in rows for n in STATE_NAMES if n not in row]
        if missing:
            raise ParameterError(f"θ_state: missing field(s) {sorted(set(missing))}")
        data = [[float(row[n]) for n in STATE_NAMES] for row in rows]
        return cls.from_tensor(torch.tensor(data, dtype=dtype))

    def stack(self) -> Tensor:
        """The (B, 6) tensor with columns in :data:`STATE_NAMES` order."""
        return torch.stack([getattr(self, n) for n in STATE_NAMES], dim=1)

    def to_dicts(self) -> list[dict[str, float]]:
        """One plain ``{name: value}`` dict per building."""
        rows = self.stack().detach().cpu().tolist()
        return [dict(zip(STATE_NAMES, row, strict=True)) for row in rows]

    def detach(self) -> ThermalParams:
        """The parameters cut from the autograd graph."""
        return ThermalParams(*(getattr(self, n).detach() for n in STATE_NAMES))

    def to(self, dtype: torch.dtype) -> ThermalParams:
        """The parameters in ``dtype``."""
        return ThermalParams(*(getattr(self, n).to(dtype) for n in STATE_NAMES))

    def select(self, index: Tensor | slice | Sequence[int]) -> ThermalParams:
        """The parameters of a subset of buildings."""
        return ThermalParams(*(getattr(self, n)[index] for n in STATE_NAMES))


@dataclass(frozen=True)
class CostParams:
    """θ_cost for B buildings: O, R1, R2, each a positive tensor of shape (B,)."""

    O: Tensor  # noqa: E741 (the paper's name)
    R1: Tensor
    R2: Tensor

    @property
    def batch_size(self) -> int:
        """Number of buildings B."""
        return int(self.O.shape[0])

    @classmethod
    def create(
        cls,
        *,
        O: float | Sequence[float] | Tensor,  # noqa: E741
        R1: float | Sequence[float] | Tensor,
        R2: float | Sequence[float] | Tensor,
        dtype: torch.dtype = torch.float64,
    ) -> CostParams:
        """θ_cost of B buildings from scalars, sequences or (B,) tensors (a scalar or length-1
        value is broadcast to the batch).

        Parameters
        ----------
        O:
            Comfort weight, 1/°C².
        R1, R2:
            Heat-pump and backup-heater power weights, 1/kW².
        dtype:
            Dtype of the tensors.
        """
        values = [_as_batch(v, dtype) for v in (O, R1, R2)]
        batch = max(v.shape[0] for v in values)
        values = [v.expand(batch).clone() if v.shape[0] == 1 else v for v in values]
        return cls(*values)

    @classmethod
    def from_raw(cls, raw: Tensor) -> CostParams:
        """From a (B, 3) unconstrained tensor: θ_cost = exp(raw), positive by construction."""
        if raw.ndim != 2 or raw.shape[1] != len(COST_NAMES):
            raise ParameterError(f"expected shape (B, 3), got {tuple(raw.shape)}")
        return cls(*torch.exp(raw).unbind(dim=1))

    def to_raw(self) -> Tensor:
        """The (B, 3) tensor log θ_cost, the inverse of :meth:`from_raw`."""
        return torch.log(self.stack())

    def stack(self) -> Tensor:
        """(B, 3) tensor of O, R1, R2."""
        return torch.stack([self.O, self.R1, self.R2], dim=1)

    def to_dicts(self) -> list[dict[str, float]]:
        """One ``{"O", "R1", "R2"}`` mapping of floats per building."""
        rows = self.stack().detach().cpu().tolist()
        return [dict(zip(COST_NAMES, row, strict=True)) for row in rows]

    @classmethod
    def from_dicts(
        cls, rows: Sequence[Mapping[str, float]], dtype: torch.dtype = torch.float64
    ) -> CostParams:
        """θ_cost from one ``{"O", "R1", "R2"}`` mapping per building."""
        data = [[float(row[n]) for n in COST_NAMES] for row in rows]
        return cls(*torch.tensor(data, dtype=dtype).unbind(dim=1))

    def detach(self) -> CostParams:
        """The parameters cut from the autograd graph."""
        return CostParams(self.O.detach(), self.R1.detach(), self.R2.detach())

    def select(self, index: Tensor | slice | Sequence[int]) -> CostParams:
        """The buildings ``index`` selects."""
        return CostParams(self.O[index], self.R1[index], self.R2[index])


def _default_bounds() -> dict[str, tuple[float, float]]:
    # Wide enough for a small flat to a large leaky house; narrow enough to exclude the
    # paper's failures (η < 0, α < 0, C in the thousands).
    return {
        "C": (0.3, 60.0),
        "R_m": (0.05, 30.0),
        "R_out": (0.3, 60.0),
        "T_m": (5.0, 35.0),
        "eta": (0.05, 1.05),
        "alpha": (0.0, 40.0),
    }


@dataclass(frozen=True)
class ParamBounds:
    """Closed physical range [low, high] of each θ_state parameter (configurable)."""

    ranges: dict[str, tuple[float, float]] = field(default_factory=_default_bounds)

    def __post_init__(self) -> None:
        for name in STATE_NAMES:
            if name not in self.ranges:
                raise ParameterError(f"bounds: missing range for {name}")
            low, high = self.ranges[name]
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ParameterError(f"bounds.{name}: need finite low < high, got {low}, {high}")
            if name in _LOG_SCALED and low <= 0:
                raise ParameterError(f"bounds.{name}: lower bound must be > 0, got {low}")
        eta_low, eta_high = self.ranges["eta"]
        if eta_low <= 0 or eta_high > 1.05:
            raise ParameterError("bounds.eta: must lie within (0, 1.05]")
        if self.ranges["alpha"][0] < 0:
            raise ParameterError("bounds.alpha: lower bound must be ≥ 0")

    def low_high(self, dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
        """Lower and upper bounds as (6,) tensors in :data:`STATE_NAMES` order."""
        low = torch.tensor([self.ranges[n][0] for n in STATE_NAMES], dtype=dtype)
        high = torch.tensor([self.ranges[n][1] for n in STATE_NAMES], dtype=dtype)
        return low, high

    def contains(self, params: ThermalParams) -> Tensor:
        """(B,) bool: every parameter finite and inside its closed range."""
        values = params.stack()
        low, high = self.low_high(values.dtype)
        inside = (values >= low) & (values <= high) & torch.isfinite(values)
        return inside.all(dim=1)

    def violations(self, params: ThermalParams) -> list[list[str]]:
        """Per building, the human-readable list of parameters outside their bounds."""
        out: list[list[str]] = []
        for row in params.to_dicts():
            bad = []
            for name in STATE_NAMES:
                low, high = self.ranges[name]
                value = row[name]
                if not (math.isfinite(value) and low <= value <= high):
                    unit = STATE_UNITS[name]
                    bad.append(f"{name}={value:.4g} outside [{low:g}, {high:g}] {unit}")
            out.append(bad)
        return out

    def to_dict(self) -> dict[str, list[float]]:
        """``[low, high]`` of every θ_state component, by name."""
        return {n: [float(self.ranges[n][0]), float(self.ranges[n][1])] for n in STATE_NAMES}


class Parameterisation(Protocol):
    """A smooth map between unconstrained raw tensors (B, 6) and θ_state."""

    def to_params(self, raw: Tensor) -> ThermalParams:
        """Physical θ_state from the (B, 6) raw vector."""

    def to_raw(self, params: ThermalParams) -> Tensor:
        """The (B, 6) raw vector of physical θ_state (the inverse of :meth:`to_params`)."""


@dataclass(frozen=True)
class BoundedParameterisation:
    r"""θ = low + (high − low)·σ(raw) per parameter, so no gradient step can leave the bounds.

    C, R_m and R_out span orders of magnitude and are mapped in log space,
    :math:`\theta = \exp(\log l + (\log h - \log l)\,\sigma(r))`, which keeps the raw
    gradients of comparable size across parameters.
    """

    bounds: ParamBounds = field(default_factory=ParamBounds)
    # Keeps to_raw finite for values sitting exactly on a bound.
    eps: float = 1e-6

    def _limits(self, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
        low, high = self.bounds.low_high(dtype)
        is_log = torch.tensor([n in _LOG_SCALED for n in STATE_NAMES])
        low_t = torch.where(is_log, torch.log(low.clamp_min(1e-300)), low)
        high_t = torch.where(is_log, torch.log(high), high)
        return low_t, high_t, is_log

    def to_params(self, raw: Tensor) -> ThermalParams:
        """Physical θ_state from (B, 6) logits: a sigmoid into each bound's range (in log space
        for the log-scaled components), the closed bounds kept exact.
        """
        low_t, high_t, is_log = self._limits(raw.dtype)
        scaled = low_t + (high_t - low_t) * torch.sigmoid(raw)
        values = torch.where(is_log, torch.exp(scaled), scaled)
        # exp(log h) can round one ulp above h: keep the closed bounds exact.
        low, high = self.bounds.low_high(raw.dtype)
        values = torch.minimum(torch.maximum(values, low), high)
        return ThermalParams.from_tensor(values)

    def to_raw(self, params: ThermalParams) -> Tensor:
        """(B, 6) logits of θ_state (clamped ``eps`` inside the bounds)."""
        values = params.stack()
        low_t, high_t, is_log = self._limits(values.dtype)
        transformed = torch.where(is_log, torch.log(values.clamp_min(1e-300)), values)
        frac = ((transformed - low_t) / (high_t - low_t)).clamp(self.eps, 1 - self.eps)
        return torch.logit(frac)


@dataclass(frozen=True)
class UnconstrainedParameterisation:
    """The paper's parameterisation: raw tensors are the parameters themselves.

    Kept so that its failure (η < 0, α < 0, huge C at low loss) can be reproduced; it is
    never used to publish parameters.
    """

    def to_params(self, raw: Tensor) -> ThermalParams:
        """Physical θ_state from the (B, 6) raw vector, which holds it unchanged."""
        return ThermalParams.from_tensor(raw)

    def to_raw(self, params: ThermalParams) -> Tensor:
        """The (B, 6) stacked θ_state."""
        return params.stack()


def parameterisation(
    kind: Literal["bounded", "unconstrained"], bounds: ParamBounds | None = None
) -> Parameterisation:
    """The parameterisation named ``kind``."""
    if kind == "bounded":
        return BoundedParameterisation(bounds or ParamBounds())
    if kind == "unconstrained":
        return UnconstrainedParameterisation()
    raise ParameterError(f"parameterisation: unknown kind {kind!r}")
