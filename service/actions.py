"""The action a gateway applies: from a stored plan, or the comfort-schedule fallback.

Both the API (serving ``/action``) and the hourly cycle (storing a fallback plan when the
MPC cannot run) build actions here, so a fallback looks the same wherever it comes from.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any
from zoneinfo import ZoneInfo

from sqlalchemy.orm import Session

from controller.setpoint import SetpointConfig, hour_setpoint, round_setpoint
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.db.models import Building, Plan
from service.repo.forecasts import forecast_window
from service.repo.home import Overrides, active_hold, min_indoor_of, overrides
from service.repo.params import latest_param_version
from service.repo.plans import PlanStep, get_plan, latest_plan_covering
from service.schedule import schedule_value_c

PLAN_HOURS = 24
_ON_KW = 1e-6  # below this a planned power counts as off
_WORDS_ON_KW = 0.05  # below this a power is "off" in words (as in the plan's own reason)


@dataclass(frozen=True)
class FallbackStep:
    """One hour of the fail-safe schedule: a thermostat setpoint for [ts, ts + 1 h)."""

    ts: int
    setpoint_c: float
    backup_allowed: bool

    def as_json(self) -> dict[str, Any]:
        return {"ts": iso(self.ts), "setpoint_c": self.setpoint_c,
                "backup_allowed": self.backup_allowed}  # fmt: skip


@dataclass(frozen=True)
class Action:
    """What the gateway should do during [valid_from, valid_until) (epoch seconds)."""

    setpoint_c: float
    hvac_mode: str  # heat | off
    p_hp_kw: float | None  # None: left to the thermostat
    p_bh_kw: float | None
    backup_allowed: bool
    valid_from: int
    valid_until: int
    generated_at: int
    source: str  # mpc | fallback | hold
    reason: str
    plan: tuple[PlanStep, ...]
    param_version: int | None = None
    # What the gateway applies on its own once valid_until passes without a new action.
    fallback_schedule: tuple[FallbackStep, ...] = field(default=())

    def as_json(self) -> dict[str, Any]:
        return {
            "setpoint_c": self.setpoint_c,
            "hvac_mode": self.hvac_mode,
            "p_hp_kw": self.p_hp_kw,
            "p_bh_kw": self.p_bh_kw,
            "backup_allowed": self.backup_allowed,
            "valid_from": iso(self.valid_from),
            "valid_until": iso(self.valid_until),
            "generated_at": iso(self.generated_at),
            "source": self.source,
            "reason": self.reason,
            "param_version": self.param_version,
            "plan": [
                {"ts": iso(s.ts), "p_hp_kw": s.p_hp_kw, "p_bh_kw": s.p_bh_kw, "t_in_c": s.t_in_c}
                for s in self.plan
            ],
            "fallback_schedule": [s.as_json() for s in self.fallback_schedule],
        }


def comfort_setpoint_c(building: Building, ts: int) -> float:
    """The comfort-schedule setpoint (°C) at ``ts``, by local weekday and hour in the
    building's zone."""
    local = datetime.fromtimestamp(ts, UTC).astimezone(ZoneInfo(building.timezone))
    return schedule_value_c(building.comfort_schedule_c, local.weekday(), local.hour)


def _setpoint(building: Building, ov: Overrides | None, ts: int) -> float:
    """The fallback's setpoint at ``ts``: hold, away or schedule, never below the floor."""
    schedule = comfort_setpoint_c(building, ts)
    target = schedule if ov is None else ov.target_at(ts, schedule)[0]
    return max(target, min_indoor_of(building))


def fallback_span(at_ts: int) -> tuple[int, int]:
    """[hour, hour + 24 h) of the hour holding ``at_ts``: the window a fallback covers."""
    hour = int(at_ts) // HOUR_S * HOUR_S
    return hour, hour + PLAN_HOURS * HOUR_S


def _hour_overrides(session: Session, building: Building, at_ts: int) -> Overrides:
    start, end = fallback_span(at_ts)
    return overrides(session, building_id=building.id, start_ts=start, end_ts=end)


def fallback_schedule(
    session: Session,
    *,
    building: Building,
    at_ts: int,
    ov: Overrides | None = None,
    t_out_c: Iterable[float] | None = None,
) -> tuple[FallbackStep, ...]:
    """The next 24 hourly setpoints from the hour holding ``at_ts`` (hold, away, comfort
    schedule, each raised to the building's comfort floor ``min_indoor_c``) and whether
    backup heat is allowed (not above the balance point in the stored forecast or its
    persistence): what the gateway runs without bldgctl. The first hour's setpoint is the
    one in force at ``at_ts`` (a hold set mid-hour counts).

    ``ov``: the building's overrides from that hour on, and ``t_out_c``: the (24,) outdoor
    temperatures (°C) of its forecast window, when the caller has read them (the cycle
    reads them for a whole chunk)."""
    hour, end = fallback_span(at_ts)
    if ov is None:
        ov = _hour_overrides(session, building, at_ts)
    lockout = building.bh_lockout_above_c
    warm = [False] * PLAN_HOURS
    if lockout is not None:
        if t_out_c is None:
            fc = forecast_window(session, building_id=building.id, at_ts=hour, hours=PLAN_HOURS)
            t_out_c = fc.t_out_c
        warm = [bool(t > lockout) for t in t_out_c]  # NaN (no weather): allowed
    return tuple(
        FallbackStep(
            ts=t, setpoint_c=_setpoint(building, ov, max(t, at_ts)), backup_allowed=not warm[k]
        )
        for k, t in enumerate(range(hour, end, HOUR_S))
    )


def fallback_action(
    building: Building,
    *,
    at_ts: int,
    reason: str,
    session: Session | None = None,
    ov: Overrides | None = None,
) -> Action:
    """A reactive thermostat following the comfort schedule, for the hour holding ``at_ts``.

    Powers are left to the thermostat (None) and backup heat is allowed, as without any
    controller; no setpoint is below the comfort floor ``min_indoor_c``. The plan lists
    the schedule's setpoints for the next 24 hours (with a ``session``, holds and away
    periods applied; ``ov``: those already read). Its
    ``generated_at`` is the start of its validity, so its ETag is stable within the hour.
    """
    hour = int(at_ts) // HOUR_S * HOUR_S
    if ov is None and session is not None:
        ov = _hour_overrides(session, building, at_ts)
    steps = tuple(
        PlanStep(ts=t, p_hp_kw=None, p_bh_kw=None, t_in_c=_setpoint(building, ov, max(t, at_ts)))
        for t in range(hour, hour + PLAN_HOURS * HOUR_S, HOUR_S)
    )
    return Action(
        setpoint_c=steps[0].t_in_c,
        hvac_mode="heat",
        p_hp_kw=None,
        p_bh_kw=None,
        backup_allowed=True,
        valid_from=hour,
        valid_until=hour + HOUR_S,
        generated_at=hour,
        source="fallback",
        reason=reason,
        plan=steps,
    )


def _below_floor(steps: tuple[PlanStep, ...], min_indoor_c: float | None) -> bool:
    """The plan's first hour ends below the comfort floor (the house is recovering)."""
    if min_indoor_c is None or not steps or steps[0].t_in_c is None:
        return False
    return float(steps[0].t_in_c) < min_indoor_c - 1e-6


def action_from_plan(plan: Plan, min_indoor_c: float | None = None) -> Action:
    """The action of a stored plan row (source ``mpc`` or a stored ``fallback``).

    Backup heat is allowed where the plan runs it, and, with the building's comfort
    floor ``min_indoor_c``, whenever the hour is planned to end below the floor."""
    steps = tuple(
        PlanStep(ts=int(s["ts"]), p_hp_kw=s["p_hp_kw"], p_bh_kw=s["p_bh_kw"], t_in_c=s["t_in_c"])
        for s in plan.steps
    )
    total = (plan.p_hp_kw or 0.0) + (plan.p_bh_kw or 0.0)
    mpc = plan.source == "mpc"
    return Action(
        setpoint_c=plan.setpoint_c,
        hvac_mode="heat" if not mpc or total > _ON_KW else "off",
        p_hp_kw=plan.p_hp_kw,
        p_bh_kw=plan.p_bh_kw,
        backup_allowed=(plan.p_bh_kw or 0.0) > _ON_KW or _below_floor(steps, min_indoor_c)
        if mpc
        else True,
        valid_from=plan.hour_ts,
        valid_until=plan.hour_ts + HOUR_S,
        generated_at=plan.generated_ts,
        source=plan.source,
        reason=plan.reason,
        plan=steps,
        param_version=plan.param_version,
    )


def with_fallback_schedule(action: Action, schedule: tuple[FallbackStep, ...]) -> Action:
    """``action`` with the 24-hour ``schedule`` the gateway falls back to, and with
    ``backup_allowed`` from one source for the hour: a fallback or hold answer (the
    thermostat) allows backup heat exactly when the schedule's first hour does (not above
    ``bh_lockout_above_c``); an MPC answer when its plan uses backup heat and that hour
    allows it."""
    first = schedule[0].backup_allowed if schedule else True
    allowed = first if action.source != "mpc" else action.backup_allowed and first
    return replace(action, fallback_schedule=schedule, backup_allowed=allowed)


def carried_over_action(
    plan: Plan,
    *,
    hour_ts: int,
    min_indoor_c: float | None = None,
    u_max_kw: tuple[float, float] | None = None,
) -> Action | None:
    """The action for ``hour_ts`` taken from an earlier MPC plan's later step, if it has one.

    The setpoint is the one a thermostat needs to realise that step
    (:func:`controller.setpoint.hour_setpoint`, from the planned temperatures at its start
    and end and its powers, with the building's limits ``u_max_kw``), as for the plan's
    own first hour; without the limits, the planned end-of-hour temperature.
    """
    base = action_from_plan(plan, min_indoor_c)
    remaining = tuple(s for s in base.plan if s.ts >= hour_ts)
    if not remaining or remaining[0].ts != hour_ts:
        return None
    step = remaining[0]
    p_hp, p_bh = step.p_hp_kw, step.p_bh_kw
    total = (p_hp or 0.0) + (p_bh or 0.0)
    before = [s for s in base.plan if s.ts == hour_ts - HOUR_S]
    setpoint = step.t_in_c
    if u_max_kw is not None and before:
        setpoint = hour_setpoint(
            before[0].t_in_c, step.t_in_c, p_hp or 0.0, p_bh or 0.0, *u_max_kw,
            SetpointConfig(step_c=0.0),
        ).setpoint_c  # fmt: skip
    if min_indoor_c is not None:  # a coast-down setpoint never asks for less than the floor
        setpoint = max(setpoint, min_indoor_c)
    return replace(
        base,
        setpoint_c=setpoint,
        hvac_mode="heat" if total > _ON_KW else "off",
        p_hp_kw=p_hp,
        p_bh_kw=p_bh,
        backup_allowed=(p_bh or 0.0) > _ON_KW or _below_floor(remaining, min_indoor_c),
        valid_from=hour_ts,
        valid_until=hour_ts + HOUR_S,
        reason=(
            f"from the plan made for {iso(plan.hour_ts)}: this hour's cycle has not run yet; "
            + carried_step_words(step)
        ),
        plan=remaining,
    )


def carried_step_words(step: PlanStep) -> str:
    """The served step of a carried-over plan in words: its own powers and temperature.

    The stored plan's reason describes that plan's first hour, whose powers (the backup
    heater's above all) need not be the ones this later step serves, so it is not reused.
    """
    p_hp, p_bh = step.p_hp_kw or 0.0, step.p_bh_kw or 0.0
    hp = f"heat pump at {p_hp:.1f} kW" if p_hp >= _WORDS_ON_KW else "heat pump off"
    bh = f"backup heater at {p_bh:.1f} kW" if p_bh >= _WORDS_ON_KW else "backup off"
    return f"its step for this hour: {hp}, {bh}, {step.t_in_c:.1f} °C expected by the hour's end"


def current_action(
    session: Session, *, building: Building, at_ts: int, carry_over_h: int
) -> Action:
    """The stored plan's action for the hour holding ``at_ts``, else the fallback; either
    way with the 24-hour :func:`fallback_schedule`.

    Before the hour's own cycle has run (it runs a few minutes into the hour), the newest
    MPC plan made within ``carry_over_h`` hours (``BLDGCTL_ACTION_CARRY_OVER_H``) serves
    the hour from its later step, so a gateway does not drop to the thermostat for those
    minutes of every hour.

    A hold set after the hour's plan was made applies at once (source ``hold``: the
    thermostat at the hold's setpoint) until the next cycle plans around it.
    """
    action, _ = current_action_span(
        session, building=building, at_ts=at_ts, carry_over_h=carry_over_h
    )
    return action


def current_action_span(
    session: Session,
    *,
    building: Building,
    at_ts: int,
    carry_over_h: int,
    setpoint_step_c: float | None = None,
) -> tuple[Action, tuple[int, int]]:
    """:func:`current_action` and the span ``[lo, hi)`` (epoch s) holding ``at_ts`` over
    which, with the stored data unchanged, it returns exactly this action.

    The span lies within the hour of ``at_ts``; see :func:`constant_span` for why the
    answer can change inside an hour at all. With ``setpoint_step_c`` (°C, the setting
    ``BLDGCTL_SETPOINT_STEP_C``) the setpoints served — the hour's and the fallback
    schedule's — are rounded to that step, as thermostats take them.
    """
    action, span = _current_action_span(session, building, at_ts, carry_over_h)
    return served(action, setpoint_step_c), span


def served(action: Action, setpoint_step_c: float | None) -> Action:
    """``action`` as ``/action`` serves it: its setpoints (the hour's and the fallback
    schedule's) rounded to ``setpoint_step_c`` °C, as thermostats take them (None, 0: as
    computed)."""
    if not setpoint_step_c:
        return action
    step = float(setpoint_step_c)
    schedule = tuple(
        replace(s, setpoint_c=round_setpoint(s.setpoint_c, step, "nearest"))
        for s in action.fallback_schedule
    )
    rounded = round_setpoint(action.setpoint_c, step, "nearest")
    return replace(action, setpoint_c=rounded, fallback_schedule=schedule)


def _current_action_span(
    session: Session, building: Building, at_ts: int, carry_over_h: int
) -> tuple[Action, tuple[int, int]]:
    ov = _hour_overrides(session, building, at_ts)
    span = constant_span(building, ov, at_ts)
    plan = get_plan(session, building_id=building.id, hour_ts=at_ts)
    schedule = fallback_schedule(session, building=building, at_ts=at_ts, ov=ov)
    hold = active_hold(session, building_id=building.id, at_ts=at_ts)
    if hold is not None and (plan is None or hold.start_ts > plan.generated_ts):
        base = fallback_action(
            building, at_ts=at_ts, ov=ov,
            reason=f"hold at {hold.setpoint_c:g} °C until {iso(hold.end_ts)}: the thermostat "
            "holds it until the next hourly plan optimises around it",
        )  # fmt: skip
        held = replace(
            base, source="hold", generated_at=max(base.generated_at, int(hold.start_ts)),
        )  # fmt: skip
        return with_fallback_schedule(held, schedule), span
    if plan is not None:
        floor = min_indoor_of(building)
        return with_fallback_schedule(action_from_plan(plan, floor), schedule), span
    hour = at_ts // HOUR_S * HOUR_S
    earlier = latest_plan_covering(
        session, building_id=building.id, hour_ts=hour, max_age_h=carry_over_h
    )
    limits = (float(building.p_hp_max_kw), float(building.p_bh_max_kw))
    carried = (
        None
        if earlier is None
        else carried_over_action(
            earlier, hour_ts=hour, min_indoor_c=min_indoor_of(building), u_max_kw=limits
        )
    )
    if carried is not None:
        return with_fallback_schedule(carried, schedule), span
    if latest_param_version(session, building_id=building.id) is None:
        reason = "no plan: no parameters have been learned for this building yet"
    else:
        reason = f"no plan stored for the hour starting {iso(at_ts // HOUR_S * HOUR_S)}"
    action = fallback_action(building, at_ts=at_ts, reason=reason, ov=ov)
    return with_fallback_schedule(action, schedule), span


def constant_span(building: Building, ov: Overrides, at_ts: int) -> tuple[int, int]:
    """The span ``[lo, hi)`` holding ``at_ts``, within its UTC hour, in which nothing that
    :func:`current_action_span` reads at the exact time ``at_ts`` changes.

    Everything else it reads is a function of the hour. Within the hour, the answer reads
    ``at_ts`` itself only through the first hour's setpoint and the hold in force: the
    hold or away period covering ``at_ts`` (which changes at each override's start and
    end) and the comfort schedule's local hour (which changes inside a UTC hour in zones
    whose offset is not a whole hour, e.g. Asia/Kolkata at :30, and at an offset
    transition). Those instants are the span's possible ends.
    """
    hour = int(at_ts) // HOUR_S * HOUR_S
    end = hour + HOUR_S
    cuts = {hour, end}
    for start, stop, _ in (*ov.holds, *ov.away):
        cuts.update((int(start), int(stop)))
    zone = ZoneInfo(building.timezone)
    cuts.update(_local_hour_changes(zone, hour))
    inside = [c for c in cuts if hour <= c <= end]
    return max(c for c in inside if c <= at_ts), min(c for c in inside if c > at_ts)


def _offset_s(zone: ZoneInfo, ts: int) -> int:
    off = datetime.fromtimestamp(ts, UTC).astimezone(zone).utcoffset()
    return 0 if off is None else int(off.total_seconds())


def _local_hour_changes(zone: ZoneInfo, hour: int) -> list[int]:
    """Instants in ``(hour, hour + 1 h)`` at which the local hour in ``zone`` changes (a
    superset: the offset transition, if any, and where each offset's local hour turns)."""
    first, last = _offset_s(zone, hour), _offset_s(zone, hour + HOUR_S - 1)
    out = [hour + (-first) % HOUR_S, hour + (-last) % HOUR_S]
    if first != last:
        lo, hi = hour, hour + HOUR_S - 1  # offset(lo) == first, offset(hi) == last
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if _offset_s(zone, mid) == first else (lo, mid)
        out.append(hi)
    return [t for t in out if hour < t < hour + HOUR_S]
