r"""Fitting the 2R1C and the two-node model by multi-step prediction from filtered states,
and choosing between them per building on held-out hours.

Both structures are fitted by the same criterion: the squared errors of open-loop
predictions ``horizon_h`` hours ahead, each started from the augmented Kalman filter's
state at a start hour (the filter has seen the readings up to that hour only), minimised
by Levenberg–Marquardt over bounded raw coordinates (every parameter stays inside its
physical range by construction) with a weak prior toward the start. The structure is
chosen on the last ``holdout_h`` hours, which the fit has not seen: the two-node model
only when it predicts them better by more than ``margin``.

Derivations and details: docs/model.md, "Identification and the choice of structure".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.two_node import (
    C_M_BOUNDS_KWH_PER_C,
    FilterConfig,
    TwoNodeError,
    TwoNodeParams,
    heldout_mse,
    multistep_errors,
)
from controller.model.params import BoundedParameterisation, ParamBounds, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel

_N_BASE = 6  # raw coordinates of θ_state; the 7th is C_m


@dataclass(frozen=True)
class StructureConfig:
    """Options of :func:`fit_structure` and :func:`choose_structure`.

    Attributes
    ----------
    horizon_h, stride_h:
        Prediction horizon of the criterion and hours between its start hours.
    iterations:
        Levenberg–Marquardt iterations.
    prior_weight:
        Weight of the squared raw-coordinate distance from the start (per coordinate,
        relative to one squared °C residual).
    holdout_h:
        Newest hours held out for the choice (at most a third of the data).
    margin:
        Relative held-out improvement the two-node model needs to be chosen.
    c_m_starts:
        Starting C_m as multiples of the air capacitance C (the best fit is kept).
    bounds, c_m_bounds:
        Physical ranges of θ_state and of C_m (kWh/°C).
    filter:
        The filter's noise model.
    """

    horizon_h: int = 24
    stride_h: int = 6
    iterations: int = 12
    prior_weight: float = 1e-3
    holdout_h: int = 72
    margin: float = 0.1
    c_m_starts: tuple[float, ...] = (5.0, 40.0)
    bounds: ParamBounds = field(default_factory=ParamBounds)
    c_m_bounds: tuple[float, float] = C_M_BOUNDS_KWH_PER_C
    filter: FilterConfig = field(default_factory=FilterConfig)

    def __post_init__(self) -> None:
        if self.horizon_h < 1 or self.stride_h < 1 or self.iterations < 0 or self.holdout_h < 1:
            raise TwoNodeError(
                "StructureConfig: horizon_h, stride_h, holdout_h ≥ 1, iterations ≥ 0"
            )
        low, high = self.c_m_bounds
        if not 0 < low < high or not self.c_m_starts:
            raise TwoNodeError("StructureConfig: need 0 < c_m_bounds low < high and a C_m start")


def _to_params(raw: Tensor, structure: str, cfg: StructureConfig) -> TwoNodeParams:
    base = BoundedParameterisation(cfg.bounds).to_params(raw[:, :_N_BASE])
    if structure == "2R1C":
        return TwoNodeParams(base, torch.zeros_like(base.C))
    low, high = (torch.log(torch.tensor(v, dtype=raw.dtype)) for v in cfg.c_m_bounds)
    c_m = torch.exp(low + (high - low) * torch.sigmoid(raw[:, _N_BASE]))
    return TwoNodeParams(base, 1.0 / c_m)


def _c_m_raw(c_m: Tensor, cfg: StructureConfig) -> Tensor:
    low, high = (torch.log(torch.tensor(v, dtype=c_m.dtype)) for v in cfg.c_m_bounds)
    frac = ((torch.log(c_m) - low) / (high - low)).clamp(1e-6, 1 - 1e-6)
    return torch.logit(frac)


@dataclass(frozen=True)
class StructureFit:
    """A fitted structure for B buildings.

    ``params`` (B,); ``loss_c2`` (B,) the fitted criterion (mean squared multi-step error);
    ``identifiability``: per building, per parameter its value, Gauss–Newton standard
    error and relative standard error (``docs/model.md``).
    """

    structure: str
    params: TwoNodeParams
    loss_c2: Tensor
    identifiability: list[dict[str, dict[str, float | None]]]


def _residuals(
    raw: Tensor, structure: str, data: HourlyData, starts: Tensor, raw0: Tensor,
    cfg: StructureConfig, dt_h: float, cop: CopModel,
) -> Tensor:  # fmt: skip
    params = _to_params(raw, structure, cfg)
    err, _ = multistep_errors(params, data, starts, cfg.horizon_h, cfg.filter, dt_h=dt_h, cop=cop)
    prior = (cfg.prior_weight**0.5) * (raw - raw0)
    return torch.cat([err.reshape(raw.shape[0], -1), prior], dim=1)


def _levenberg_marquardt(
    residual: Callable[[Tensor], Tensor], raw0: Tensor, free: int, iterations: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Batched LM with forward-difference Jacobians (all perturbations in one batch).
    Returns the raw optimum (B, P), its residuals and the Jacobian there (B, M, free)."""
    B, P = raw0.shape
    step = 1e-5
    eye = torch.eye(P, dtype=raw0.dtype)[:free]

    def jacobian(raw: Tensor, r: Tensor) -> Tensor:
        shifted = (raw[:, None, :] + step * eye[None]).reshape(B * free, P)
        r_shift = residual_batch(shifted).reshape(B, free, -1)
        return ((r_shift - r[:, None, :]) / step).transpose(1, 2)

    def residual_batch(raw: Tensor) -> Tensor:
        return residual(raw)

    raw = raw0.clone()
    r = residual(raw)
    cost = (r**2).sum(1)
    lam = torch.full((B,), 1e-2, dtype=raw0.dtype)
    J = jacobian(raw, r)
    for _ in range(iterations):
        JtJ = J.transpose(1, 2) @ J
        g = (J.transpose(1, 2) @ r[..., None])[..., 0]
        damp = torch.diag_embed(torch.diagonal(JtJ, dim1=1, dim2=2) + 1e-9)
        delta = -torch.linalg.solve(JtJ + lam[:, None, None] * damp, g)
        cand = raw.clone()
        cand[:, :free] = raw[:, :free] + delta.clamp(-3.0, 3.0)
        rc = residual(cand)
        cc = (rc**2).sum(1)
        better = torch.isfinite(cc) & (cc < cost)
        raw = torch.where(better[:, None], cand, raw)
        r = torch.where(better[:, None], rc, r)
        cost = torch.where(better, cc, cost)
        lam = torch.where(better, lam / 3.0, lam * 4.0).clamp(1e-7, 1e7)
        if bool(better.any()):
            J = jacobian(raw, r)
    return raw, r, J


def _repeat(data: HourlyData, times: int) -> HourlyData:
    idx = torch.arange(data.batch_size).repeat_interleave(times)
    return data.select(idx)


def fit_structure(
    data: HourlyData,
    init: ThermalParams,
    structure: str,
    config: StructureConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
    init_c_m: Tensor | None = None,
) -> StructureFit:
    """Fit ``structure`` (``"2R1C"`` or ``"two-node"``) to ``data`` (B, N) from ``init``.

    For the two-node model ``init.T_m`` is the start of the mass temperature at hour 0
    and C_m starts at ``init_c_m`` (B,) kWh/°C if given, else at every multiple of C in
    ``config.c_m_starts`` (the lowest criterion wins).

    Parameters
    ----------
    data:
        (B, N) hourly readings and inputs to fit.
    init:
        (B,) θ_state to start from (for the two-node model ``T_m`` is the mass
        temperature at hour 0, °C).
    structure:
        ``"2R1C"`` or ``"two-node"``.
    config:
        Options; defaults to :class:`StructureConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    init_c_m:
        (B,) starting mass capacitance C_m, kWh/°C (two-node only; default: the
        multiples ``config.c_m_starts`` of C).

    Raises
    ------
    TwoNodeError
        For an unknown structure or too few hours for one prediction.
    """
    cfg = config or StructureConfig()
    if structure not in ("2R1C", "two-node"):
        raise TwoNodeError(f"structure: expected '2R1C' or 'two-node', got {structure!r}")
    B, N = data.t_in_c.shape
    starts = torch.arange(0, max(0, N - 2), cfg.stride_h)
    if starts.numel() == 0:
        raise TwoNodeError(f"data: {N} hours leave no prediction start")
    dtype = data.t_in_c.dtype
    base_raw = BoundedParameterisation(cfg.bounds).to_raw(init.to(dtype)).detach()
    if structure == "two-node" and init_c_m is None:
        multiples = torch.tensor(cfg.c_m_starts, dtype=dtype)
        c_m0 = (init.C.to(dtype)[:, None] * multiples[None, :]).reshape(-1)
    else:
        c_m0 = init.C.to(dtype) * 10.0 if init_c_m is None else init_c_m.to(dtype)
    K = c_m0.shape[0] // B
    raw0 = torch.cat([base_raw.repeat_interleave(K, 0), _c_m_raw(c_m0, cfg)[:, None]], dim=1)
    free = _N_BASE + 1 if structure == "two-node" else _N_BASE
    rep = _repeat(data, K)

    def residual(raw: Tensor) -> Tensor:
        times = raw.shape[0] // rep.batch_size
        d = rep if times == 1 else _repeat(rep, times)
        r0 = raw0 if times == 1 else raw0.repeat_interleave(times, 0)
        return _residuals(raw, structure, d, starts, r0, cfg, dt_h, cop)

    with torch.no_grad():
        raw, r, J = _levenberg_marquardt(residual, raw0, free, cfg.iterations)
        cost = (r**2).sum(1).reshape(B, K)
        best = cost.argmin(1) + torch.arange(B) * K
        raw, r, J = raw[best], r[best], J[best]
        params = _to_params(raw, structure, cfg)
        _, valid = multistep_errors(
            params, data, starts, cfg.horizon_h, cfg.filter, dt_h=dt_h, cop=cop
        )
        count = valid.sum((1, 2)).clamp(min=1)
        n_err = valid[0].numel()
        loss = (r[:, :n_err] ** 2).sum(1) / count
        ident = _identifiability(raw, r[:, :n_err], J[:, :n_err], count, structure, cfg)
    return StructureFit(structure, params, loss, ident)


def _identifiability(
    raw: Tensor, r: Tensor, J: Tensor, count: Tensor, structure: str, cfg: StructureConfig
) -> list[dict[str, dict[str, float | None]]]:
    """Gauss–Newton standard errors through the bounded map (delta method, diagonal)."""
    B, free = raw.shape[0], J.shape[2]
    sigma2 = (r**2).sum(1) / (count - free).clamp(min=1)
    JtJ = J.transpose(1, 2) @ J
    cov = sigma2[:, None, None] * torch.linalg.pinv(JtJ, hermitian=True)
    h = 1e-6
    values = _values(raw, structure, cfg)
    names = list(values)
    out: list[dict[str, dict[str, float | None]]] = [{} for _ in range(B)]
    for j, name in enumerate(names[:free]):
        bumped = raw.clone()
        bumped[:, j] += h
        slope = (_values(bumped, structure, cfg)[name] - values[name]) / h
        se = slope.abs() * torch.diagonal(cov, dim1=1, dim2=2)[:, j].clamp(min=0).sqrt()
        for b in range(B):
            v, s = float(values[name][b]), float(se[b])
            out[b][name] = {"value": v, "std": s, "rel_std": s / abs(v) if v != 0 else None}
    return out


def _values(raw: Tensor, structure: str, cfg: StructureConfig) -> dict[str, Tensor]:
    p = _to_params(raw, structure, cfg)
    values = {n: getattr(p.base, n) for n in ("C", "R_m", "R_out", "T_m", "eta", "alpha")}
    if structure == "two-node":
        values["C_m"] = 1.0 / p.inv_c_m
    return values


@dataclass(frozen=True)
class StructureChoice:
    """The chosen structure per building and why.

    Attributes
    ----------
    params:
        (B,) the chosen model, refitted on all the data.
    structure:
        Per building ``"2R1C"`` or ``"two-node"``.
    heldout_mse_c2:
        Per building the held-out multi-step MSE of each structure (°C², None: nothing
        to compare).
    reason:
        Per building, the choice in words.
    identifiability:
        Per building, that of the chosen model (see :class:`StructureFit`).
    """

    params: TwoNodeParams
    structure: list[str]
    heldout_mse_c2: list[dict[str, float | None]]
    reason: list[str]
    identifiability: list[dict[str, dict[str, float | None]]]

    def to_json(self, b: int) -> dict[str, Any]:
        """Building ``b``'s choice as JSON-ready data (C_m in kWh/°C, None for a 2R1C)."""
        return {
            "structure": self.structure[b],
            "C_m": self.params.c_m_kwh_per_c[b],
            "heldout_mse_c2": self.heldout_mse_c2[b],
            "reason": self.reason[b],
        }


def _finite_or_none(value: Tensor) -> float | None:
    v = float(value)
    return v if v == v and abs(v) != float("inf") else None


def choose_structure(
    data: HourlyData,
    init: ThermalParams,
    config: StructureConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> StructureChoice:
    """Fit both structures on all but the newest hours, compare their held-out multi-step
    MSE, refit the chosen one on all hours. ``init`` (B,) starts both fits.

    Parameters
    ----------
    data:
        (B, N) hourly readings and inputs; the newest min(``config.holdout_h``, N // 3)
        hours are held out for the choice.
    init:
        (B,) θ_state that starts both fits (the two-node fit's ``T_m`` starts at the first
        observed indoor reading, °C, within its bounds).
    config:
        Options; defaults to :class:`StructureConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Raises
    ------
    TwoNodeError
        When the data are too few to hold out any hours.
    """
    cfg = config or StructureConfig()
    B, N = data.t_in_c.shape
    hold = min(cfg.holdout_h, N // 3)
    if hold < 2:
        raise TwoNodeError(f"data: {N} hours are too few to hold out any")
    train = data.take_hours(0, N - hold)
    kw: dict[str, Any] = {"dt_h": dt_h, "cop": cop}
    # The two-node model's T_m is the mass temperature at hour 0: it starts at the air's
    # (a 2R1C's constant T_m is a compromise over the whole history).
    low, high = cfg.bounds.ranges["T_m"]
    rows = init.to_dicts()
    for b, row in enumerate(rows):
        seen = data.mask[b].nonzero()
        if seen.numel():
            row["T_m"] = min(max(float(data.t_in_c[b, int(seen[0, 0])]), low), high)
    init_two = ThermalParams.from_dicts(rows, dtype=data.t_in_c.dtype)
    fits = {
        "2R1C": fit_structure(train, init, "2R1C", cfg, **kw),
        "two-node": fit_structure(train, init_two, "two-node", cfg, **kw),
    }
    held = {
        s: heldout_mse(f.params, data, N - hold, cfg.horizon_h, 1, cfg.filter, **kw).mse_c2
        for s, f in fits.items()
    }
    one, two = held["2R1C"], held["two-node"]
    pick_two = torch.isfinite(two) & (~torch.isfinite(one) | (two < (1 - cfg.margin) * one))
    structures = ["two-node" if bool(p) else "2R1C" for p in pick_two]
    errors = [{s: _finite_or_none(held[s][b]) for s in held} for b in range(B)]
    reasons = []
    for b, s in enumerate(structures):
        e1, e2 = errors[b]["2R1C"], errors[b]["two-node"]
        reasons.append(
            f"{s}: held-out {cfg.horizon_h}-hour prediction error over the last {hold} h "
            f"{_fmt(e1)} °C² (2R1C) against {_fmt(e2)} °C² (two-node); the two-node model "
            f"is chosen only when better by more than {cfg.margin:.0%}"
        )
    # Refit each building's choice on all the data, from its training fit.
    refit: dict[str, StructureFit] = {}
    for s in ("2R1C", "two-node"):
        idx = [b for b in range(B) if structures[b] == s]
        if not idx:
            continue
        start = fits[s].params.select(idx)
        c_m = 1.0 / start.inv_c_m if s == "two-node" else None
        refit[s] = fit_structure(data.select(idx), start.base, s, cfg, init_c_m=c_m, **kw)
    base_rows: list[dict[str, float]] = [{} for _ in range(B)]
    inv = torch.zeros(B, dtype=data.t_in_c.dtype)
    ident: list[dict[str, dict[str, float | None]]] = [{} for _ in range(B)]
    for s, f in refit.items():
        idx = [b for b in range(B) if structures[b] == s]
        rows = f.params.base.to_dicts()
        for i, b in enumerate(idx):
            base_rows[b] = rows[i]
            inv[b] = f.params.inv_c_m[i]
            ident[b] = f.identifiability[i]
    params = TwoNodeParams(ThermalParams.from_dicts(base_rows), inv)
    return StructureChoice(params, structures, errors, reasons, ident)


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"
