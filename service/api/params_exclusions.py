"""Hours left out of learning, for ``…/params``: COP anomalies and defrost hours.

The hourly cycle excludes heat-pump hours whose one-step innovation is a rare cold-side
outlier with too little of COP·P_HP delivered (:mod:`controller.learning.anomalies`) from
the first fit and from each online update, and counts them in its run record
(``learning.online_update.anomalous_hours``: those of the update's window;
``initial_fit.anomalous_hours``, copied into the initial-fit version's ``losses``). Hours
with a defrost cycle (a sample's ``defrost`` flag) are never observed by learning at all.

Only per-update counts are stored; the windows of consecutive updates overlap, so a total
of distinct anomalous hours cannot be summed from them and is not reported. Defrost hours
are counted exactly from the hourly telemetry up to the version's ``learned_until``.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.core.timeutil import iso
from service.db.models import CycleRun, ParamVersion, TelemetryHourly

#: Newest run records searched for the last online update (a fallback hour has none).
RUNS_SCANNED = 48


def _last_update(session: Session, building_id: str) -> dict[str, Any] | None:
    rows = session.execute(
        select(CycleRun.hour_ts, CycleRun.learning)
        .where(CycleRun.building_id == building_id)
        .order_by(CycleRun.hour_ts.desc())
        .limit(RUNS_SCANNED)
    ).all()
    for hour_ts, learning in rows:
        update = (learning or {}).get("online_update")
        if isinstance(update, dict) and isinstance(update.get("anomalous_hours"), int):
            return {
                "hour": iso(hour_ts),
                "status": update.get("status"),
                "anomalous_hours": update["anomalous_hours"],
            }
    return None


def learning_exclusions(
    session: Session, v: ParamVersion, first_fit: ParamVersion | None
) -> dict[str, Any]:
    """Hours excluded from learning for the building of version ``v``.

    Returns ``last_update`` (``hour``, ``status`` and ``anomalous_hours`` of the newest
    online update in the run records, or None), ``initial_fit`` (``anomalous_hours`` and
    ``hours`` of the first fit, from ``first_fit``'s losses, or None) and
    ``defrost_hours`` (hours with a defrost cycle up to ``v.learned_until_ts``, None when
    not learning).
    """
    initial = None
    losses = (first_fit.losses or {}) if first_fit is not None else {}
    if isinstance(losses.get("anomalous_hours"), int):
        initial = {"anomalous_hours": losses["anomalous_hours"], "hours": losses.get("hours")}
    defrost = None
    if v.learned_until_ts is not None:
        defrost = int(
            session.scalar(
                select(func.count())
                .select_from(TelemetryHourly)
                .where(
                    TelemetryHourly.building_id == v.building_id,
                    TelemetryHourly.hour_ts <= v.learned_until_ts,
                    TelemetryHourly.defrost.is_(True),
                )
            )
            or 0
        )
    return {
        "last_update": _last_update(session, v.building_id),
        "initial_fit": initial,
        "defrost_hours": defrost,
    }


def _hours(n: int) -> str:
    return f"{n} hour{'' if n == 1 else 's'}"


def exclusions_in_words(ex: dict[str, Any]) -> str:
    """One sentence on :func:`learning_exclusions`."""
    parts = []
    last = ex.get("last_update")
    if last is not None:
        parts.append(
            f"the last update ({last['hour']}) left out {_hours(last['anomalous_hours'])} of "
            "its window as COP anomalies (far less heat delivered than COP × heat-pump power)"
        )
    first = ex.get("initial_fit")
    if first is not None:
        of = f" of {first['hours']}" if isinstance(first.get("hours"), int) else ""
        parts.append(f"the first fit left out {first['anomalous_hours']}{of} hours as anomalies")
    if ex.get("defrost_hours") is not None:
        parts.append(
            f"{_hours(ex['defrost_hours'])} with a defrost cycle in the learned history were "
            "never learned from"
        )
    if not parts:
        return "no hours excluded from learning yet"
    return "excluded from learning: " + "; ".join(parts)
