"""The cycle's fallback action and fail-safe schedule from overrides and weather already
read for a whole chunk, so that writing a chunk's outcomes needs no per-building query.

These compose :func:`service.actions.fallback_action` (the comfort schedule of the hour
holding ``at_ts``, no session: no overrides) with
:meth:`~service.repo.home.Overrides.target_at`, exactly as
:func:`service.actions.fallback_action` and :func:`service.actions.fallback_schedule`
do with a session; ``tests/test_cycle_bulk.py`` checks both against those functions.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from controller.resample import HOUR_S
from service.actions import Action, FallbackStep, fallback_action
from service.db.models import Building
from service.repo.home import Overrides
from service.repo.plans import PlanStep

PLAN_HOURS = 24


def fallback_with(building: Building, *, at_ts: int, reason: str, ov: Overrides) -> Action:
    """:func:`service.actions.fallback_action` with a session, given the overrides of
    [hour, hour + 24 h) of the hour holding ``at_ts``: each step's setpoint is the
    hold or away target in force at ``max(step, at_ts)``, else the comfort schedule."""
    base = fallback_action(building, at_ts=at_ts, reason=reason)
    if not ov.holds and not ov.away:
        return base
    steps = tuple(
        PlanStep(s.ts, s.p_hp_kw, s.p_bh_kw, ov.target_at(max(s.ts, at_ts), s.t_in_c)[0])
        for s in base.plan
    )
    return replace(base, plan=steps, setpoint_c=steps[0].t_in_c)


def schedule_with(
    building: Building, *, at_ts: int, ov: Overrides, t_out_c: NDArray[np.float64] | None
) -> tuple[FallbackStep, ...]:
    """:func:`service.actions.fallback_schedule` given the hour's overrides and, when the
    building has a backup lockout, the outdoor temperature (24,) of its forecast window
    (persistence included; NaN: no weather, backup allowed)."""
    steps = fallback_with(building, at_ts=at_ts, reason="", ov=ov).plan
    lockout = building.bh_lockout_above_c
    warm = [False] * PLAN_HOURS
    if lockout is not None:
        assert t_out_c is not None
        warm = [bool(t > lockout) for t in t_out_c]
    return tuple(
        FallbackStep(ts=s.ts, setpoint_c=s.t_in_c, backup_allowed=not warm[k])
        for k, s in enumerate(steps)
    )


def hour_span(at_ts: int) -> tuple[int, int]:
    """[hour, hour + 24 h) of the hour holding ``at_ts``: what the fallback reads."""
    hour = int(at_ts) // HOUR_S * HOUR_S
    return hour, hour + PLAN_HOURS * HOUR_S
