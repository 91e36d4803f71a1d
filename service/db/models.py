"""SQLAlchemy 2 models of the daemon's database (the head of ``migrations/``).

Time convention: every timestamp is an integer of UTC epoch seconds (``*_ts`` columns and
``ts``). Integers make bulk ingest fast, compare exactly, and behave the same on SQLite and
PostgreSQL; the API converts them to ISO 8601 with an offset at its edge.

Hours are labelled by their start: the hourly row ``hour_ts = h`` covers [h, h + 3600).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Deterministic constraint names, so batch migrations on SQLite can address them.
NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

Epoch = BigInteger  # UTC epoch seconds
_FK_BUILDING = "buildings.id"


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class Building(Base):
    __tablename__ = "buildings"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    timezone: Mapped[str] = mapped_column(String(64))
    p_hp_max_kw: Mapped[float] = mapped_column(Float)
    p_bh_max_kw: Mapped[float] = mapped_column(Float)
    # 24 local-hour setpoints, or {"mon": [24], …, "sun": [24]} (service.schedule)
    comfort_schedule_c: Mapped[list[float] | dict[str, list[float]]] = mapped_column(JSON)
    calibration_mode: Mapped[str] = mapped_column(String(16))  # online | initial
    w_c: Mapped[float] = mapped_column(Float)  # $/°C/h, discomfort price
    w_e: Mapped[float] = mapped_column(Float)  # $/kWh, energy price
    w_d: Mapped[float] = mapped_column(Float)  # $/kW, peak-demand price
    latitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    longitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    forecast_provider: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_ts: Mapped[int] = mapped_column(Epoch)
    updated_ts: Mapped[int] = mapped_column(Epoch)
    # State of the hourly cycle (revision 0002).
    learned_until_ts: Mapped[int | None] = mapped_column(Epoch, nullable=True)  # last hour learned
    calibration_needed: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    calibrated_w_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    calibrated_w_e: Mapped[float | None] = mapped_column(Float, nullable=True)
    calibrated_w_d: Mapped[float | None] = mapped_column(Float, nullable=True)
    # Run of counted online-update rejections (revision 0003); see controller.agent.hourly.
    online_rejections: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # Equipment and comfort settings (revision 0004); None: no such limit.
    power_cap_kw: Mapped[float | None] = mapped_column(Float, nullable=True)  # HP + backup
    bh_lockout_above_c: Mapped[float | None] = mapped_column(Float, nullable=True)  # balance pt
    hp_lockout_below_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    hp_min_kw: Mapped[float | None] = mapped_column(Float, nullable=True)  # minimum modulation
    comfort_band_c: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    # Comfort floor (revision 0005): no plan predicts the house below it, °C.
    min_indoor_c: Mapped[float] = mapped_column(Float, default=16.0, server_default="16")


class Telemetry(Base):
    """Raw 5-minute samples; the composite primary key makes (building, ts) unique."""

    __tablename__ = "telemetry"

    building_id: Mapped[str] = mapped_column(
        ForeignKey(_FK_BUILDING, ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[int] = mapped_column(Epoch, primary_key=True)
    t_in_c: Mapped[float] = mapped_column(Float)
    t_out_c: Mapped[float] = mapped_column(Float)
    q_sol_wm2: Mapped[float] = mapped_column(Float)
    p_hp_kw: Mapped[float] = mapped_column(Float)
    p_bh_kw: Mapped[float] = mapped_column(Float)
    defrost: Mapped[bool] = mapped_column(Boolean, default=False)
    received_ts: Mapped[int] = mapped_column(Epoch)


class TelemetryHourly(Base):
    """Hourly means from :func:`controller.resample.resample_hourly`; NULL when missing."""

    __tablename__ = "telemetry_hourly"

    building_id: Mapped[str] = mapped_column(
        ForeignKey(_FK_BUILDING, ondelete="CASCADE"), primary_key=True
    )
    hour_ts: Mapped[int] = mapped_column(Epoch, primary_key=True)
    t_in_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    t_out_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    q_sol_wm2: Mapped[float | None] = mapped_column(Float, nullable=True)
    p_hp_kw: Mapped[float | None] = mapped_column(Float, nullable=True)
    p_bh_kw: Mapped[float | None] = mapped_column(Float, nullable=True)
    coverage: Mapped[float] = mapped_column(Float)
    n_samples: Mapped[int] = mapped_column(Integer)
    missing: Mapped[bool] = mapped_column(Boolean)
    defrost: Mapped[bool] = mapped_column(Boolean)
    computed_ts: Mapped[int] = mapped_column(Epoch)


class Forecast(Base):
    """Weather forecast per hour; the newest issue replaces older ones."""

    __tablename__ = "forecasts"

    building_id: Mapped[str] = mapped_column(
        ForeignKey(_FK_BUILDING, ondelete="CASCADE"), primary_key=True
    )
    hour_ts: Mapped[int] = mapped_column(Epoch, primary_key=True)
    t_out_c: Mapped[float] = mapped_column(Float)
    q_sol_wm2: Mapped[float] = mapped_column(Float)
    issued_ts: Mapped[int] = mapped_column(Epoch)
    provider: Mapped[str] = mapped_column(String(32))  # posted | open-meteo


class ParamVersion(Base):
    """One learned parameter set; rows are only ever added, never overwritten."""

    __tablename__ = "param_versions"
    __table_args__ = (UniqueConstraint("building_id", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    building_id: Mapped[str] = mapped_column(ForeignKey(_FK_BUILDING, ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    theta_state: Mapped[dict[str, float]] = mapped_column(JSON)
    theta_cost: Mapped[dict[str, float] | None] = mapped_column(JSON, nullable=True)
    losses: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    identifiability: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    reason: Mapped[str] = mapped_column(String(200))
    created_ts: Mapped[int] = mapped_column(Epoch)
    # Revision 0003: the last hour of data the version learned from (None: set by an
    # operator), and the Adam state of online calibration whose ``cost`` is theta_cost.
    learned_until_ts: Mapped[int | None] = mapped_column(Epoch, nullable=True)
    calibration_state: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class Plan(Base):
    """The action and 24-hour plan for one (building, hour); a re-run replaces it."""

    __tablename__ = "plans"

    building_id: Mapped[str] = mapped_column(
        ForeignKey(_FK_BUILDING, ondelete="CASCADE"), primary_key=True
    )
    hour_ts: Mapped[int] = mapped_column(Epoch, primary_key=True)
    source: Mapped[str] = mapped_column(String(16))  # mpc | fallback
    setpoint_c: Mapped[float] = mapped_column(Float)
    p_hp_kw: Mapped[float | None] = mapped_column(Float, nullable=True)
    p_bh_kw: Mapped[float | None] = mapped_column(Float, nullable=True)
    # [{"ts": epoch, "p_hp_kw": float|None, "p_bh_kw": float|None, "t_in_c": float}] × 24
    steps: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    reason: Mapped[str] = mapped_column(String(500))
    param_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    generated_ts: Mapped[int] = mapped_column(Epoch)
    # Revision 0003: per step, where its weather came from (forecast | persistence).
    forecast_sources: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)


class CycleRun(Base):
    """One run of the hourly cycle for (building, hour): catch-up never repeats an hour."""

    __tablename__ = "cycle_runs"

    building_id: Mapped[str] = mapped_column(
        ForeignKey(_FK_BUILDING, ondelete="CASCADE"), primary_key=True
    )
    hour_ts: Mapped[int] = mapped_column(Epoch, primary_key=True)
    started_ts: Mapped[int] = mapped_column(Epoch)
    finished_ts: Mapped[int] = mapped_column(Epoch)
    source: Mapped[str] = mapped_column(String(16))  # mpc | fallback
    reason: Mapped[str] = mapped_column(String(500))
    param_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    phases: Mapped[dict[str, float]] = mapped_column(JSON)  # seconds per phase
    learning: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class Hold(Base):
    """A homeowner's temporary setpoint over [start_ts, end_ts); ``ended_ts`` ends it early."""

    __tablename__ = "holds"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    building_id: Mapped[str] = mapped_column(ForeignKey(_FK_BUILDING, ondelete="CASCADE"))
    setpoint_c: Mapped[float] = mapped_column(Float)
    start_ts: Mapped[int] = mapped_column(Epoch)
    end_ts: Mapped[int] = mapped_column(Epoch)
    ended_ts: Mapped[int | None] = mapped_column(Epoch, nullable=True)
    created_by: Mapped[str] = mapped_column(String(64))


class AwayPeriod(Base):
    """An away period over [start_ts, end_ts) with a lower target; ``cancelled_ts`` drops it."""

    __tablename__ = "away_periods"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    building_id: Mapped[str] = mapped_column(ForeignKey(_FK_BUILDING, ondelete="CASCADE"))
    setpoint_c: Mapped[float] = mapped_column(Float)
    start_ts: Mapped[int] = mapped_column(Epoch)
    end_ts: Mapped[int] = mapped_column(Epoch)
    cancelled_ts: Mapped[int | None] = mapped_column(Epoch, nullable=True)
    created_by: Mapped[str] = mapped_column(String(64))
    created_ts: Mapped[int] = mapped_column(Epoch)


class EnergyPrice(Base):
    """Hourly electricity price ($/kWh) of a time-of-use or dynamic tariff; newest wins."""

    __tablename__ = "energy_prices"

    building_id: Mapped[str] = mapped_column(
        ForeignKey(_FK_BUILDING, ondelete="CASCADE"), primary_key=True
    )
    hour_ts: Mapped[int] = mapped_column(Epoch, primary_key=True)
    usd_per_kwh: Mapped[float] = mapped_column(Float)
    received_ts: Mapped[int] = mapped_column(Epoch)


class ApiKey(Base):
    """An API key: only the SHA-256 of the secret is stored."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    key_hash: Mapped[str] = mapped_column(String(64))
    role: Mapped[str] = mapped_column(String(16))  # gateway | homeowner | operator
    building_id: Mapped[str | None] = mapped_column(
        ForeignKey(_FK_BUILDING, ondelete="CASCADE"), nullable=True
    )
    label: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created_ts: Mapped[int] = mapped_column(Epoch)
    revoked_ts: Mapped[int | None] = mapped_column(Epoch, nullable=True)


class AuditLog(Base):
    """Who changed which setting when, with the old and new values."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    building_id: Mapped[str] = mapped_column(ForeignKey(_FK_BUILDING, ondelete="CASCADE"))
    actor: Mapped[str] = mapped_column(String(64))  # API key id, or "cli"
    setting: Mapped[str] = mapped_column(String(64))
    old_value: Mapped[Any] = mapped_column(JSON, nullable=True)
    new_value: Mapped[Any] = mapped_column(JSON, nullable=True)
    at_ts: Mapped[int] = mapped_column(Epoch)
