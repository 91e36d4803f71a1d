"""Buildings: creation, look-up, the discomfort price and the hourly cycle's state."""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from controller.model.schedule import ComfortSchedule
from service.core.errors import ConflictError, NotFoundError
from service.db.models import Building
from service.db.session import now_ts
from service.repo._sql import id_in, id_slices
from service.repo.audit import add_audit

COMFORT_DAY_C = 21.0
COMFORT_NIGHT_C = 18.0
COMFORT_DAY_HOURS = range(6, 22)  # local 06:00–22:00


def default_comfort_schedule() -> list[float]:
    """24 local-hour setpoints (°C): 21 °C from 06:00 to 22:00, 18 °C otherwise."""
    return [COMFORT_DAY_C if h in COMFORT_DAY_HOURS else COMFORT_NIGHT_C for h in range(24)]


def create_building(
    session: Session,
    *,
    building_id: str,
    name: str,
    timezone: str,
    p_hp_max_kw: float,
    p_bh_max_kw: float,
    comfort_schedule_c: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
    calibration_mode: str = "online",
    w_c: float = 0.2,
    w_e: float = 0.15,
    w_d: float = 0.8,
    latitude: float | None = None,
    longitude: float | None = None,
    forecast_provider: str | None = None,
    created_ts: int | None = None,
) -> Building:
    """Add a building (validated by the caller); ConflictError when the id is taken."""
    if session.get(Building, building_id) is not None:
        raise ConflictError(f"building {building_id!r} already exists")
    now = now_ts() if created_ts is None else created_ts
    building = Building(
        id=building_id,
        name=name,
        timezone=timezone,
        p_hp_max_kw=float(p_hp_max_kw),
        p_bh_max_kw=float(p_bh_max_kw),
        comfort_schedule_c=ComfortSchedule.from_wire(
            comfort_schedule_c or default_comfort_schedule()
        ).to_wire(),
        calibration_mode=calibration_mode,
        w_c=float(w_c),
        w_e=float(w_e),
        w_d=float(w_d),
        latitude=latitude,
        longitude=longitude,
        forecast_provider=forecast_provider,
        created_ts=now,
        updated_ts=now,
        learned_until_ts=None,
        # A new building has never been calibrated against its reward weights.
        calibration_needed=True,
    )
    session.add(building)
    session.flush()
    return building


def get_building(session: Session, *, building_id: str) -> Building:
    """The building ``building_id``; NotFoundError when there is none."""
    building = session.get(Building, building_id)
    if building is None:
        raise NotFoundError(f"building {building_id!r} does not exist")
    return building


def get_buildings(session: Session, *, building_ids: Sequence[str]) -> dict[str, Building]:
    """The buildings of ``building_ids`` that exist, by id, in one statement (per
    ``IN_MAX`` ids); later look-ups of them hit the session's identity map."""
    out: dict[str, Building] = {}
    for part in id_slices(list(dict.fromkeys(building_ids))):
        for b in session.scalars(select(Building).where(id_in(session, Building.id, part))):
            out[b.id] = b
    return out


def list_buildings(session: Session, *, only_ids: Collection[str] | None = None) -> list[Building]:
    """All buildings ordered by id, or those in ``only_ids``."""
    stmt = select(Building).order_by(Building.id)
    if only_ids is not None:
        stmt = stmt.where(Building.id.in_(list(only_ids)))
    return list(session.scalars(stmt))


def single_building_id(session: Session) -> tuple[str | None, int]:
    """(the id, 1) when exactly one building exists, else (None, how many there are)."""
    count = session.scalar(select(func.count()).select_from(Building)) or 0
    if count != 1:
        return None, int(count)
    return session.scalar(select(Building.id)), 1


@dataclass(frozen=True)
class PriceChange:
    """Outcome of :func:`set_discomfort_price`."""

    old_w_c: float
    new_w_c: float
    changed: bool


def set_discomfort_price(
    session: Session, *, building_id: str, w_c: float, actor: str, at_ts: int | None = None
) -> PriceChange:
    """Set w_c ($/°C/h); a change is audited and flags recalibration for the cycle.

    The cycle reads ``calibration_needed``: in ``initial`` mode it recalibrates θ_cost
    before its next plan; in ``online`` mode it continues from the current θ_cost with the
    new w_c in its reward. Either way it clears the flag with :func:`mark_calibrated`.
    """
    building = get_building(session, building_id=building_id)
    old = float(building.w_c)
    new = float(w_c)
    if old == new:
        return PriceChange(old, new, changed=False)
    at = now_ts() if at_ts is None else at_ts
    building.w_c = new
    building.updated_ts = at
    building.calibration_needed = True
    add_audit(
        session, building_id=building_id, actor=actor, setting="w_c", old=old, new=new, at_ts=at
    )
    session.flush()
    return PriceChange(old, new, changed=True)


def set_learned_until(session: Session, *, building_id: str, hour_ts: int) -> None:
    """Advance the learning watermark: hours up to ``hour_ts`` (its start) are learned."""
    building = get_building(session, building_id=building_id)
    building.learned_until_ts = int(hour_ts)
    session.flush()


def mark_calibrated(session: Session, *, building_id: str) -> None:
    """Record that θ_cost now reflects the building's current w_c, w_e and w_d."""
    set_calibrated(get_building(session, building_id=building_id))
    session.flush()


def set_calibrated(building: Building) -> None:
    """:func:`mark_calibrated` on a loaded building, left for the session's next flush
    (which writes many such buildings in one executemany)."""
    building.calibration_needed = False
    building.calibrated_w_c = building.w_c
    building.calibrated_w_e = building.w_e
    building.calibrated_w_d = building.w_d


def update_schedule(
    session: Session,
    *,
    building: Building,
    schedule_c: list[float] | dict[str, list[float]],
    actor: str,
    now_ts: int,
) -> bool:
    """Set the comfort schedule (the stored wire form of
    :meth:`~controller.model.schedule.ComfortSchedule.to_wire`); audited. Whether it changed."""
    old = building.comfort_schedule_c
    if old == schedule_c:
        return False
    building.comfort_schedule_c = schedule_c
    building.updated_ts = now_ts
    add_audit(
        session, building_id=building.id, actor=actor, setting="comfort_schedule_c", old=old,
        new=schedule_c, at_ts=now_ts,
    )  # fmt: skip
    session.flush()
    return True
