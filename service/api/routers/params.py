"""``…/params``: what the controller learned, with units, bounds and identifiability, the
hours left out of learning (``excluded_hours``: COP anomalies, defrost;
:mod:`service.api.params_exclusions`), and (``in_words``) how long it has learned, how
confident it is, what is poorly identified and what was left out."""

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request
from sqlalchemy import select
from sqlalchemy.orm import Session

from controller.learning.two_node import C_M_BOUNDS_KWH_PER_C
from controller.model.params import STATE_NAMES, STATE_UNITS, ParamBounds
from service.api.auth import OPERATOR_ONLY
from service.api.deps import MAX_INT32, Access, SessionDep, building_access
from service.api.paging import relative_url
from service.api.params_exclusions import exclusions_in_words, learning_exclusions
from service.api.problem import ProblemError
from service.core.timeutil import iso
from service.db.models import ParamVersion
from service.repo.params import latest_param_version, list_param_versions

COST_UNITS = {"O": "1/°C²", "R1": "1/kW²", "R2": "1/kW²"}


def version_json(v: ParamVersion) -> dict[str, Any]:
    """A parameter version with units and bounds of each θ_state parameter."""
    ranges = ParamBounds().ranges
    return {
        "version": v.version,
        "updated_at": iso(v.created_ts),
        "reason": v.reason,
        "theta_state": {
            n: {"value": v.theta_state[n], "unit": STATE_UNITS[n], "bounds": list(ranges[n])}
            for n in STATE_NAMES
        },
        "theta_cost": None
        if v.theta_cost is None
        else {n: {"value": x, "unit": COST_UNITS[n]} for n, x in v.theta_cost.items()},
        "identifiability": v.identifiability,
        "losses": v.losses,
        "model": model_json(v),
    }


def model_json(v: ParamVersion) -> dict[str, Any]:
    """The structure (2R1C or two-node), C_m with unit and bounds, why the structure was
    chosen (held-out errors) and the latest estimate of the mass temperature."""
    stored = (v.losses or {}).get("model") if isinstance(v.losses, dict) else None
    stored = stored if isinstance(stored, dict) else {}
    c_m = v.theta_state.get("C_m")
    mass = stored.get("t_mass_c")
    return {
        "structure": "two-node" if c_m else "2R1C",
        "C_m": None
        if not c_m
        else {"value": c_m, "unit": "kWh/°C", "bounds": list(C_M_BOUNDS_KWH_PER_C)},
        "why": stored.get("reason") or "2R1C: no structure choice recorded",
        "heldout_mse_c2": stored.get("heldout_mse_c2"),
        "t_mass_c": mass if c_m else v.theta_state["T_m"],
        "t_mass_std_c": stored.get("t_mass_std_c") if c_m else None,
        "disturbance_kw": stored.get("disturbance_kw"),
    }


def _confidence(entry: dict[str, Any]) -> str:
    """The confidence of one parameter in words, with its stated 95 % interval (``ci95``,
    :mod:`controller.learning.identifiability`) when the version has one."""
    rel = entry.get("rel_se")
    ci = entry.get("ci95")
    interval = f"; 95 % interval {ci[0]:.3g}–{ci[1]:.3g}" if isinstance(ci, list) else ""
    if entry.get("at_bound"):
        return f"at a physical bound: a limit, not an estimate{interval}"
    if rel is None or entry.get("determined") is False:
        where = f" (anywhere in its bounds {ci[0]:.3g}–{ci[1]:.3g})" if isinstance(ci, list) else ""
        return f"not determined by the data yet{where}"
    level = "high" if rel <= 0.1 else "fair" if entry.get("identified") else "low"
    return f"{level} (±{100 * rel:.0f} %{interval})"


def _first_fit(session: Session, v: ParamVersion) -> ParamVersion | None:
    return session.scalar(
        select(ParamVersion)
        .where(ParamVersion.building_id == v.building_id, ParamVersion.reason == "initial-fit")
        .order_by(ParamVersion.version)
        .limit(1)
    )


def params_in_words(
    session: Session, v: ParamVersion, exclusions: dict[str, Any] | None = None
) -> dict[str, Any]:
    """How long the model has learned, how confident it is per θ_state parameter, what is
    still poorly identified (from the version's identifiability) and which hours were left
    out of learning (``exclusions``: :func:`learning_exclusions`, read when None), in words."""
    first = _first_fit(session, v)
    if exclusions is None:
        exclusions = learning_exclusions(session, v, first)
    if first is None or v.learned_until_ts is None:
        learning = "not learning yet: these parameters were set by an operator"
    else:
        hours = (first.losses or {}).get("hours")
        fit_until = first.learned_until_ts or v.learned_until_ts
        since = (v.learned_until_ts - fit_until) / 3600
        span = f"{since:.0f} hours" if since < 48 else f"{since / 24:.1f} days"
        learning = (
            f"learning: first fit on {hours or 'the'} hours of history up to {iso(fit_until)}, "
            f"then {span} of hourly updates (data until {iso(v.learned_until_ts)})"
        )
    ident = v.identifiability or {}
    confidence = {n: _confidence(ident[n]) for n in STATE_NAMES if isinstance(ident.get(n), dict)}
    poor = [
        n for n in STATE_NAMES if isinstance(ident.get(n), dict) and not ident[n].get("identified")
    ]
    return {
        "learning": learning,
        "confidence": confidence or None,
        "poorly_identified": poor,
        "summary": ident.get("summary") or "no identifiability analysis yet",
        "excluded_from_learning": exclusions_in_words(exclusions),
    }


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "params"])
    access_dep = Annotated[Access, Depends(building_access(OPERATOR_ONLY, single=single))]

    @router.get("/params")
    def read_params(access: access_dep, session: SessionDep) -> dict[str, Any]:
        """The current parameter version."""
        v = latest_param_version(session, building_id=access.building.id)
        if v is None:
            raise ProblemError(404, "no parameters have been learned for this building yet")
        excluded = learning_exclusions(session, v, _first_fit(session, v))
        return {
            **version_json(v),
            "excluded_hours": excluded,
            "in_words": params_in_words(session, v, excluded),
        }

    @router.get("/params/history")
    def read_history(
        request: Request, access: access_dep, session: SessionDep,
        limit: Annotated[int, Query(ge=1, le=500)] = 50,
        before: Annotated[
            int | None, Query(ge=1, le=MAX_INT32, description="Cursor: a version.")
        ] = None,
    ) -> dict[str, Any]:  # fmt: skip
        """Every parameter version, newest first, paged by ``next``."""
        rows = list_param_versions(
            session, building_id=access.building.id, before_version=before, limit=limit + 1
        )
        next_url = None
        if len(rows) > limit:
            rows = rows[:limit]
            next_url = relative_url(request, before=rows[-1].version)  # not from Host
        return {"versions": [version_json(v) for v in rows], "next": next_url}

    return router
