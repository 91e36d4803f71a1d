r"""How well the data determine each θ_state parameter (Gauss–Newton / Fisher approximation).

Derivations and details: docs/learning.md, "Identifiability".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.learning.jacobian import batched_jacobian
from controller.learning.state_loss import predict
from controller.model.params import STATE_NAMES, ParamBounds, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel

_N_PARAMS = len(STATE_NAMES)


@dataclass(frozen=True)
class Identifiability:
    """Per-parameter identification of θ_state for B buildings; tensors are (B, 6) or (B,).

    Attributes
    ----------
    values:
        θ_state, columns in :data:`~controller.model.params.STATE_NAMES` order, physical units.
    se:
        Standard errors in physical units (inf where not determined).
    rel_se:
        ``se / max(|θ|, 1 % of the bound range)`` (dimensionless; inf where not determined).
    identified, at_bound:
        bool flags, see docs/learning.md.
    sigma2_c2:
        (B,) residual variance σ̂² used, °C².
    n_transitions:
        (B,) number of valid transitions N.
    backup_kwh, solar_kwh_m2:
        (B,) backup-heater energy and solar irradiation over the valid transitions, the
        excitation of η and α.
    ci_low, ci_high:
        (B, 6) the stated 95 % interval in physical units, inside the bounds.
    determined:
        (B, 6) bool, false where the data do not pin the parameter down (its interval
        is then the bound range).
    variance_inflation:
        (B,) the factor v of the residual autocorrelation (1: independent residuals).
    """

    values: Tensor
    se: Tensor
    rel_se: Tensor
    identified: Tensor
    at_bound: Tensor
    sigma2_c2: Tensor
    n_transitions: Tensor
    backup_kwh: Tensor
    solar_kwh_m2: Tensor
    ci_low: Tensor | None = None
    ci_high: Tensor | None = None
    determined: Tensor | None = None
    variance_inflation: Tensor | None = None

    def summary(self, building: int = 0) -> str:
        """Plain-language sentence for one building, with data-specific reasons."""
        hints = {}
        if float(self.backup_kwh[building]) < 1e-6:
            hints["eta"] = "the backup heater never ran"
        if float(self.solar_kwh_m2[building]) < 1e-6:
            hints["alpha"] = "there was no sunshine in the data"
        return summarise(self.to_json()[building], hints)

    def to_json(self) -> list[dict[str, dict[str, Any]]]:
        """Per building ``{name: {"value", "rel_se", "identified", "at_bound"}}``.

        ``rel_se`` is ``None`` where it is infinite (the data do not determine the
        parameter), so the structure is strict JSON.
        """
        out = []
        for b in range(self.values.shape[0]):
            row: dict[str, dict[str, Any]] = {}
            for j, name in enumerate(STATE_NAMES):
                rel = float(self.rel_se[b, j])
                row[name] = {
                    "value": float(self.values[b, j]),
                    "rel_se": rel if rel < float("inf") else None,
                    "identified": bool(self.identified[b, j]),
                    "at_bound": bool(self.at_bound[b, j]),
                }
                if self.ci_low is not None and self.ci_high is not None:
                    row[name]["ci95"] = [float(self.ci_low[b, j]), float(self.ci_high[b, j])]
                if self.determined is not None:
                    row[name]["determined"] = bool(self.determined[b, j])
            out.append(row)
        return out


def identifiability(
    params: ThermalParams,
    data: HourlyData,
    *,
    window_h: int = 24,
    threshold: float = 0.5,
    bounds: ParamBounds | None = None,
    sigma_floor_c: float = 0.01,
    eig_rtol: float = 1e-12,
    bound_tol: float = 1e-3,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
    undetermined_fraction: float = 0.5,
) -> Identifiability:
    """Relative standard errors of θ_state from the Fisher approximation on ``data``.

    Parameters
    ----------
    params:
        θ_state, fields (B,) (the current estimate).
    data:
        The recent window of hourly data, (B, N).
    window_h:
        Rollout window of the residuals (transitions), as used for fitting.
    threshold:
        Largest rel_se counted as identified.
    bounds:
        Physical bounds for the at-bound flag and the scale floor (default bounds).
    sigma_floor_c, eig_rtol, bound_tol:
        Noise floor (°C), null-space tolerance relative to the largest eigenvalue, and
        at-bound tolerance as a fraction of each range.
    dt_h, cop:
        Step length (hours) and COP model.
    undetermined_fraction:
        An unclipped 95 % interval wider than this fraction of the bound range marks the
        parameter not determined.

    Returns
    -------
    Identifiability
    """
    if not threshold > 0:
        raise LearningError(f"threshold: must be positive, got {threshold}")
    bounds = bounds or ParamBounds()
    dtype = data.t_in_c.dtype
    theta = params.to(dtype).stack().detach()

    def residuals(t: Tensor) -> Tensor:
        return predict(ThermalParams.from_tensor(t), data, window_h, dt_h=dt_h, cop=cop).residual_c

    r, jac = batched_jacobian(residuals, theta)
    valid = data.valid_transitions()
    n = valid.sum(1)
    dof = (n - _N_PARAMS).to(dtype)
    sigma2 = torch.where(dof > 0, (r**2).sum(1) / dof.clamp_min(1), torch.full_like(dof, torch.inf))
    sigma2 = sigma2.clamp_min(sigma_floor_c**2)

    low, high = bounds.low_high(dtype)
    scale = torch.maximum(theta.abs(), 0.01 * (high - low))
    js = jac * scale[:, None, :]
    fisher = js.transpose(1, 2) @ js  # (B, 6, 6), scaled coordinates
    eigval, eigvec = torch.linalg.eigh(fisher)
    lam_max = eigval.amax(1, keepdim=True)
    informative = eigval > eig_rtol * lam_max.clamp_min(torch.finfo(dtype).tiny)
    # Cov_s = σ² V diag(1/λ) Vᵀ on the informative subspace; its diagonal:
    inv = torch.where(informative, 1.0 / eigval.clamp_min(torch.finfo(dtype).tiny), 0.0)
    var_scaled = sigma2[:, None] * (eigvec**2 * inv[:, None, :]).sum(2)
    in_null = ((eigvec**2) * (~informative)[:, None, :]).sum(2) > 1e-6
    vif = variance_inflation(r, valid, window_h)
    rel_se = torch.where(in_null, torch.inf, (var_scaled * vif[:, None]).sqrt())
    rel_se = torch.where(torch.isfinite(sigma2)[:, None], rel_se, torch.inf)
    se = rel_se * scale
    margin = bound_tol * (high - low)
    at_bound = (theta <= low + margin) | (theta >= high - margin)
    n_eff = n.to(dtype) / vif
    t_q = _t_quantile_975((n_eff - _N_PARAMS).clamp_min(1.0))[:, None]
    se_phys = se  # physical units
    rel_phys = se_phys / theta.abs().clamp_min(torch.finfo(dtype).tiny)
    positive = torch.tensor([n in _RATIO_NAMES for n in STATE_NAMES])[None, :]
    width = torch.where(positive, rel_phys, se_phys).clamp_max(1e6) * t_q
    lo_raw = torch.where(positive, theta * torch.exp(-width), theta - width)
    hi_raw = torch.where(positive, theta * torch.exp(width.clamp_max(50.0)), theta + width)
    # A parameter held at a bound pins the others where they compensate for it: extend
    # each interval by the linearised shift of θ_j as θ_u is released over its range.
    cov_s = sigma2[:, None, None] * vif[:, None, None] * (eigvec * inv[:, None, :]) @ eigvec.mT
    cov_uu = torch.diagonal(cov_s, dim1=1, dim2=2)
    pinned = at_bound & torch.isfinite(se) & (cov_uu > 0)
    beta = cov_s / cov_uu.clamp_min(torch.finfo(dtype).tiny)[:, None, :]  # [b, j, u]
    beta = beta * scale[:, :, None] / scale[:, None, :]  # physical units of θ_j per θ_u
    reach_lo = torch.where(pinned, low - theta, 0.0)[:, None, :]
    reach_hi = torch.where(pinned, high - theta, 0.0)[:, None, :]
    ends = torch.stack([beta * reach_lo, beta * reach_hi])  # (2, B, 6, 6)
    lo_raw = lo_raw + ends.amin(0).clamp_max(0.0).sum(2)
    hi_raw = hi_raw + ends.amax(0).clamp_min(0.0).sum(2)
    determined = (
        torch.isfinite(se)
        & ~at_bound
        & ((hi_raw.clamp(max=high) - lo_raw.clamp(min=low)) <= undetermined_fraction * (high - low))
    )
    ci_low = torch.where(determined, torch.maximum(lo_raw, low), low.expand_as(theta))
    ci_high = torch.where(determined, torch.minimum(hi_raw, high), high.expand_as(theta))
    return Identifiability(
        values=theta,
        se=se,
        rel_se=rel_se,
        identified=(rel_se <= threshold) & determined,
        at_bound=at_bound,
        sigma2_c2=sigma2,
        n_transitions=n,
        backup_kwh=(data.u_kw[:, :-1, 1] * valid).sum(1) * dt_h,
        solar_kwh_m2=(data.q_sol_wm2[:, :-1] * valid).sum(1) * dt_h / 1000.0,
        ci_low=ci_low,
        ci_high=ci_high,
        determined=determined,
        variance_inflation=vif,
    )


#: Positive, scale-like parameters: their intervals are symmetric in log space.
_RATIO_NAMES = frozenset({"C", "R_m", "R_out", "eta"})


def variance_inflation(residual_c: Tensor, valid: Tensor, window_h: int) -> Tensor:
    r"""(B,) the factor v of the module docstring from the (B, N) residuals.

    Lags pair residuals of one rollout window only (transition k is in window
    ``k // window_h``); ``valid`` (B, N) marks the residuals that count.
    """
    r = torch.where(valid, residual_c.detach(), torch.zeros_like(residual_c))
    denom = (r**2).sum(1).clamp_min(torch.finfo(r.dtype).tiny)
    N = r.shape[1]
    win = torch.arange(N) // window_h
    L = max(window_h, 1)
    total = torch.ones(r.shape[0], dtype=r.dtype)
    for lag in range(1, min(L, N)):
        same = (win[lag:] == win[:-lag])[None, :] & valid[:, lag:] & valid[:, :-lag]
        rho = (r[:, lag:] * r[:, :-lag] * same).sum(1) / denom
        total = total + 2.0 * (1.0 - lag / L) * rho
    return total.clamp_min(1.0)


def _t_quantile_975(dof: Tensor) -> Tensor:
    """97.5 % quantile of Student's t with ``dof`` degrees of freedom (Cornish–Fisher
    expansion about the normal's 1.96; within 1 % of the exact value for dof ≥ 3)."""
    z = 1.959963984540054
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    return z + g1 / dof + g2 / dof**2 + g3 / dof**3


def _join(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def summarise(row: dict[str, dict[str, Any]], hints: dict[str, str] | None = None) -> str:
    """One plain-language sentence for one building's :meth:`Identifiability.to_json` row.

    ``hints`` maps a parameter name to a specific reason it is undetermined (e.g. ``"eta":
    "the backup heater never ran"``); poorly identified parameters without one get the
    generic reason.

    Example: ``"C and eta are well identified; T_m and R_m are poorly identified from this
    data: the house has not been excited enough."``
    """
    good = [n for n in STATE_NAMES if n in row and row[n]["identified"]]
    poor = [n for n in STATE_NAMES if n in row and not row[n]["identified"]]
    bound = [n for n in STATE_NAMES if n in row and row[n]["at_bound"]]
    parts = []
    if good:
        verb = "is" if len(good) == 1 else "are"
        parts.append(
            f"{_join(good)} {verb} well identified"
            if poor
            else f"all parameters ({_join(good)}) are well identified"
        )
    if poor:
        verb = "is" if len(poor) == 1 else "are"
        hints = hints or {}
        reasons = [hints[n] for n in poor if n in hints]
        if len(reasons) < len(poor):
            reasons.append("the house has not been excited enough")
        parts.append(f"{_join(poor)} {verb} poorly identified from this data: {'; '.join(reasons)}")
    text = "; ".join(parts) if parts else "no parameters to report"
    if bound:
        verb = "sits" if len(bound) == 1 else "sit"
        text += (
            f". {_join(bound)} {verb} at a physical bound, so the value is a limit, not an estimate"
        )
    return text[0].upper() + text[1:] + "."
