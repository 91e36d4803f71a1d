"""Daemon settings, read from ``BLDGCTL_*`` environment variables (pydantic-settings)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1024 * 1024


class Settings(BaseSettings):
    """Every setting of the daemon; ``BLDGCTL_<NAME>`` overrides each field.

    Timestamps are integer UTC epoch seconds everywhere in the database.
    """

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_", extra="ignore")

    database_url: str = Field(
        default="sqlite:///./bldgctl.db",
        description="SQLAlchemy URL: sqlite:///path.db or postgresql+psycopg://user@host/db.",
    )
    host: str = Field(default="127.0.0.1", description="Address `bldgctl serve` listens on.")
    port: int = Field(default=8080, ge=1, le=65535, description="Port `bldgctl serve` listens on.")
    log_level: str = Field(default="info", description="Log level of the daemon and uvicorn.")
    max_body_bytes: int = Field(
        default=16 * MIB, ge=1024, description="Largest accepted request body; larger ones are 413."
    )
    min_hourly_coverage: float = Field(
        default=0.75, ge=0.0, le=1.0, description="Hours with less 5-minute coverage are missing."
    )
    future_tolerance_s: int = Field(
        default=600, ge=0, description="Samples further than this in the future are rejected."
    )
    sqlite_busy_timeout_ms: int = Field(
        default=5000, ge=0, description="How long a SQLite writer waits for a lock before failing."
    )
    action_max_age_s: int = Field(
        default=60,
        ge=0,
        description="Cache-Control max-age of /action; clients revalidate by ETag.",
    )
    page_limit_default: int = Field(default=2016, ge=1, description="Default page size of exports.")
    page_limit_max: int = Field(default=50_000, ge=1, description="Largest page size of exports.")
    bootstrap_key_file: Path | None = Field(
        default=None,
        description=(
            "If set and the database holds no operator key, `serve` creates one and writes it "
            "to this file (mode 0600) instead of ever logging it."
        ),
    )
