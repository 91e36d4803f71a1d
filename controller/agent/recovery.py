r"""Learning that recovers: re-identification when the online updates cannot repair a model
that predicts the house poorly (``docs/model.md``, "Recovery").

When the hourly guard keeps rejecting updates while the model in use predicts the newest
day badly (:func:`controller.agent.hourly.update_state` asks for the fallback), the house has
changed in a way small steps cannot follow: a new occupant's habits, a renovation, a mass
that the 2R1C cannot represent. :func:`reidentify` then refits from scratch: both
structures (:mod:`controller.learning.structure`), on each of several windows of the newest
hours (old data of a house that changed mislead), from the model in use, and keeps, per
building, the candidate with the lowest held-out multi-step error. It succeeds when that
error is at most the guard's ``max_mse_c2``; falling back is what remains when it does
not, and the reason names the step that failed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from controller.agent.config import AgentConfig
from controller.agent.hourly import StateUpdate, update_state
from controller.learning.data import HourlyData
from controller.learning.structure import StructureConfig, fit_structure
from controller.learning.two_node import STRUCTURES, TwoNodeError, TwoNodeParams, heldout_mse
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel

# A start in the middle of the physical ranges, for when the model in use is far off.
NEUTRAL_START: dict[str, float] = {
    "C": 3.0, "R_m": 1.5, "R_out": 5.0, "T_m": 20.0, "eta": 0.95, "alpha": 2.0,
}  # fmt: skip


@dataclass(frozen=True)
class RecoveryConfig:
    """Windows (newest hours) tried, the least training hours a window needs, and the
    newest hours every candidate is judged on."""

    windows_h: tuple[int, ...] = (48, 96, 240)
    min_hours: int = 24
    holdout_h: int = 24
    structure: StructureConfig = field(default_factory=StructureConfig)


@dataclass(frozen=True)
class Recovery:
    """Outcome of :func:`reidentify` for B buildings.

    Attributes
    ----------
    recovered:
        (B,) bool: a model that predicts the held-out hours well enough was found.
    params:
        (B,) the best candidate (also where not recovered, for the record).
    structure, window_h, heldout_mse_c2:
        Per building the best candidate's structure, window and held-out error (°C²).
    reason:
        Per building, in words: what was found, or which step failed and why.
    choice:
        Per building the JSON of the best :class:`~controller.learning.structure.StructureChoice`.
    """

    recovered: Tensor
    params: TwoNodeParams
    structure: list[str]
    window_h: list[int]
    heldout_mse_c2: list[float | None]
    reason: list[str]
    choice: list[dict[str, object]]


def reidentify(
    data: HourlyData,
    current: ThermalParams,
    max_mse_c2: float,
    config: RecoveryConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> Recovery:
    """Refit both structures on windows of the newest hours and keep the best candidate.

    Every candidate is fitted on its window less the newest ``holdout_h`` hours and judged
    on those hours (the same hours for all, as the guard judges the model in use); the
    winner is refitted on its whole window.

    Parameters
    ----------
    data:
        (B, N) the whole history available.
    current:
        (B,) θ_state in use, the start of the fits.
    max_mse_c2:
        Held-out multi-step MSE (°C²) a candidate must not exceed (the guard's threshold).
    config:
        Windows, hours held out and fit options; defaults to :class:`RecoveryConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    cfg = config or RecoveryConfig()
    B, N = data.t_in_c.shape
    dtype = data.t_in_c.dtype
    hold = cfg.holdout_h
    if cfg.min_hours + hold > N:
        need = cfg.min_hours + hold
        return _failed(current, [f"too little history ({N} h of {need} h)"] * B, dtype)
    windows = sorted({min(w, N) for w in cfg.windows_h if min(w, N) >= cfg.min_hours + hold})
    best_err = torch.full((B,), float("inf"), dtype=dtype)
    best: list[tuple[str, int, TwoNodeParams] | None] = [None] * B
    failures: list[str] = []
    kw: dict[str, Any] = {"dt_h": dt_h, "cop": cop}
    sc = cfg.structure
    for w in windows:
        part = data.take_hours(N - w, None)
        train = part.take_hours(0, w - hold)
        for structure in STRUCTURES:
            try:
                fit = fit_structure(train, current, structure, sc, **kw)
                err = heldout_mse(fit.params, part, w - hold, hold, 1, sc.filter, **kw).mse_c2
            except TwoNodeError as exc:
                failures.append(f"window {w} h, {structure}: {exc}")
                continue
            for b in range(B):
                if bool(torch.isfinite(err[b])) and float(err[b]) < float(best_err[b]):
                    best_err[b] = err[b]
                    best[b] = (structure, w, fit.params.select([b]))
    base_rows: list[dict[str, float]] = []
    inv: list[float] = []
    structures: list[str] = []
    window_h: list[int] = []
    errors: list[float | None] = []
    reasons: list[str] = []
    jsons: list[dict[str, object]] = []
    for b in range(B):
        found = best[b]
        if found is None:
            why = "; ".join(failures) or "no candidate predicted the held-out hours"
            reasons.append(f"re-identification failed at the fit: {why}")
            base_rows.append(current.select([b]).to_dicts()[0])
            inv.append(0.0)
            structures.append("2R1C")
            window_h.append(0)
            errors.append(None)
            jsons.append({})
            continue
        structure, w, start = found
        mse = float(best_err[b])
        c_m = None if structure == "2R1C" else 1.0 / start.inv_c_m
        refit = fit_structure(
            data.select([b]).take_hours(N - w, None), start.base, structure, sc,
            init_c_m=c_m, **kw,
        ).params  # fmt: skip
        base_rows.append(refit.base.to_dicts()[0])
        inv.append(float(refit.inv_c_m[0]))
        structures.append(structure)
        window_h.append(w)
        errors.append(mse)
        jsons.append(
            {"structure": structure, "C_m": refit.c_m_kwh_per_c[0], "window_h": w,
             "heldout_mse_c2": mse, "heldout_h": hold}
        )  # fmt: skip
        if mse <= max_mse_c2:
            reasons.append(
                f"re-identified on the newest {w} h: {structure}, the newest {hold} h "
                f"predicted at {mse:.3g} °C² before refitting on them (at most {max_mse_c2:g})"
            )
        else:
            reasons.append(
                f"re-identification failed at the held-out check: the best refit "
                f"({structure}, newest {w} h) predicts the newest {hold} h at {mse:.3g} °C², "
                f"over {max_mse_c2:g}"
            )
    params = TwoNodeParams(
        ThermalParams.from_dicts(base_rows, dtype=dtype), torch.tensor(inv, dtype=dtype)
    )
    recovered = torch.isfinite(best_err) & (best_err <= max_mse_c2)
    return Recovery(recovered, params, structures, window_h, errors, reasons, jsons)


def _failed(current: ThermalParams, reasons: list[str], dtype: torch.dtype) -> Recovery:
    B = current.batch_size
    return Recovery(
        recovered=torch.zeros(B, dtype=torch.bool),
        params=TwoNodeParams.two_r_one_c(current.to(dtype)),
        structure=["2R1C"] * B,
        window_h=[0] * B,
        heldout_mse_c2=[None] * B,
        reason=[f"re-identification failed at the data: {r}" for r in reasons],
        choice=[{} for _ in range(B)],
    )


@dataclass(frozen=True)
class HourLearning:
    """One hour's learning for B buildings of either structure.

    Attributes
    ----------
    params:
        (B,) the model to plan with from now on.
    rejections:
        (B,) the run of counted rejections (0 after an acceptance or a re-identification).
    fallback:
        (B,) bool: learning failed and re-identification did not recover; fall back.
    reason:
        Per building what happened, in words (for a fallback: which step failed).
    recovered:
        (B,) bool: re-identified this hour.
    update:
        The 2R1C buildings' guarded online update (None when there are none).
    recovery:
        The re-identification, when one ran (its buildings are those that asked for it,
        in order).
    """

    params: TwoNodeParams
    rejections: Tensor
    fallback: Tensor
    reason: list[str]
    recovered: Tensor
    update: StateUpdate | None
    recovery: Recovery | None


def learn_hour(
    last: TwoNodeParams,
    history: HourlyData,
    window_h: int,
    rejections: Tensor,
    config: AgentConfig | None = None,
    recovery_config: RecoveryConfig | None = None,
    *,
    cop: CopModel = DEFAULT_COP,
) -> HourLearning:
    """Guarded online learning, and re-identification where it cannot repair the model.

    2R1C buildings get the hourly guarded update of :func:`controller.agent.hourly.update_state`
    on the newest ``window_h`` hours. Two-node buildings keep their parameters between
    re-identifications; the guard's test is the same (the newest day, predicted from the
    filter run over the history, worse than ``rejection_max_mse_c2`` counts). Where the
    run reaches ``max_rejections``, :func:`reidentify` refits on the whole ``history``;
    only where it fails does the hour fall back.

    Parameters
    ----------
    last:
        The model in use, each field (B,) (1/C_m = 0: a 2R1C building).
    history:
        (B, N) the whole hourly history available, newest hour last.
    window_h:
        Newest hours the 2R1C buildings' online update learns from.
    rejections:
        (B,) int: the run of counted rejections before this hour.
    config:
        Options of the agent (guard thresholds, ``max_rejections``); defaults to
        :class:`~controller.agent.config.AgentConfig`.
    recovery_config:
        Options of the re-identification; defaults to :class:`RecoveryConfig`.
    cop:
        COP model of the heat pump.
    """
    cfg = config or AgentConfig()
    B, N = history.t_in_c.shape
    window = history.take_hours(max(0, N - window_h), None)
    one = [b for b in range(B) if float(last.inv_c_m[b]) == 0.0]
    two = [b for b in range(B) if float(last.inv_c_m[b]) > 0.0]
    base_rows = last.base.to_dicts()
    count = rejections.clone()
    reasons = ["" for _ in range(B)]
    upd = None
    if one:
        upd = update_state(last.base.select(one), window.select(one), rejections[one], cfg, cop=cop)
        rows = upd.params.to_dicts()
        for i, b in enumerate(one):
            base_rows[b] = rows[i]
            count[b] = upd.rejections[i]
            reasons[b] = upd.result.reasons[i]
            # An accepted step that still leaves the newest day predicted poorly repairs
            # nothing: it continues the run instead of ending it.
            still_poor = not float(upd.result.loss_after[i]) <= cfg.rejection_max_mse_c2
            if bool(upd.result.accepted[i]) and still_poor:
                count[b] = rejections[b] + 1
    if two:
        # The filter runs over the whole history (the mass is slow to observe), the newest
        # ``holdout_h`` hours are predicted from its state as the guard predicts them.
        held = min(cfg.online.holdout_h, N - 1)
        mse = heldout_mse(
            last.select(two), history.select(two), N - held, held, 1, dt_h=cfg.dt_h, cop=cop
        ).mse_c2
        for i, b in enumerate(two):
            poor = not float(mse[i]) <= cfg.rejection_max_mse_c2
            count[b] = count[b] + 1 if poor else 0
            reasons[b] = f"two-node model: the newest {held} h predicted at {float(mse[i]):.3g} °C²"
    params = TwoNodeParams(ThermalParams.from_dicts(base_rows, dtype=history.t_in_c.dtype),
                           last.inv_c_m.clone())  # fmt: skip
    ask = [b for b in range(B) if int(count[b]) >= cfg.max_rejections]
    fallback = torch.zeros(B, dtype=torch.bool)
    recovered = torch.zeros(B, dtype=torch.bool)
    rec = None
    if ask:
        rec = reidentify(history.select(ask), params.base.select(ask), cfg.rejection_max_mse_c2,
                         recovery_config, dt_h=cfg.dt_h, cop=cop)  # fmt: skip
        rows = params.base.to_dicts()
        inv = params.inv_c_m.clone()
        new_rows = rec.params.base.to_dicts()
        for i, b in enumerate(ask):
            prefix = (
                f"learning rejected {int(count[b])} times in a row while the model predicts poorly"
            )
            if bool(rec.recovered[i]):
                rows[b], inv[b] = new_rows[i], rec.params.inv_c_m[i]
                count[b] = 0
                recovered[b] = True
                reasons[b] = f"{prefix}; {rec.reason[i]}"
            else:
                fallback[b] = True
                reasons[b] = f"{prefix}; {rec.reason[i]}"
        params = TwoNodeParams(ThermalParams.from_dicts(rows, dtype=history.t_in_c.dtype), inv)
    return HourLearning(params, count, fallback, reasons, recovered, upd, rec)
