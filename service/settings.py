"""Daemon settings, read from ``BLDGCTL_*`` environment variables (pydantic-settings)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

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
    action_carry_over_h: int = Field(
        default=3,
        ge=0,
        le=23,
        description=(
            "While an hour's cycle has not run yet, /action serves that hour from the newest "
            "MPC plan made at most this many hours before; 0 serves the fallback instead."
        ),
    )
    setpoint_step_c: float = Field(
        default=0.5,
        ge=0,
        le=5,
        description=(
            "/action serves setpoint_c (and the fallback schedule's setpoints) rounded to "
            "this step, °C, as thermostats take them; 0: unrounded."
        ),
    )
    action_cache_ttl_s: float = Field(
        default=5.0,
        ge=0,
        le=3600,
        description=(
            "How long /action answers stay in the in-process cache (0: off). A change made "
            "in this process applies at once; one made by another replica or CLI process "
            "within this many seconds."
        ),
    )
    action_cache_max_entries: int = Field(
        default=100_000, ge=1, description="Most /action answers the in-process cache holds."
    )
    auth_cache_ttl_s: float = Field(
        default=10.0,
        ge=0,
        le=3600,
        description=(
            "How long an API key's check is cached in-process (0: off). A key revoked in "
            "this process is refused at once; by `bldgctl keys revoke` within this time."
        ),
    )
    action_fast_path: bool = Field(
        default=True,
        description=(
            "Answer GET /action from memory in front of FastAPI's routing when the key and "
            "the answer are cached (the same bytes; anything else goes through the app)."
        ),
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
    # --- the hourly cycle (service.cycle) ---
    cycle_scheduler_enabled: bool = Field(
        default=True, description="Run the hourly cycle inside `bldgctl serve`."
    )
    cycle_minute: int = Field(
        default=2, ge=0, le=59, description="Minute past each hour at which the cycle runs."
    )
    cycle_catch_up_hours: int = Field(
        default=24, ge=0, le=24 * 14, description="Missed hours the scheduler catches up on."
    )
    cycle_misfire_grace_s: int = Field(
        default=900, ge=1, description="How late a scheduled run may still start."
    )
    cycle_poll_s: float = Field(
        default=1.0, gt=0, le=60, description="Poll period of the scheduler under a non-wall clock."
    )
    cycle_history_days: int = Field(
        default=28, ge=3, le=366, description="History the cycle fits and recalibrates on."
    )
    cycle_min_history_h: int = Field(
        default=72, ge=26, description="Covered hours needed before the first fit."
    )
    cycle_online_window_h: int = Field(
        default=96, ge=50, description="Recent hours each online update learns from."
    )
    cycle_x0_max_age_s: int = Field(
        default=900, ge=60, description="Oldest indoor temperature the MPC may start from."
    )
    cycle_sysid_iter: int = Field(default=30, ge=1, description="Warm-start LM iterations.")
    cycle_sysid_starts: int = Field(default=4, ge=1, description="Warm-start multi-starts.")
    cycle_imitation_epochs: int = Field(default=30, ge=0, description="Imitation epochs.")
    cycle_calibration_iter: int = Field(
        default=200, ge=1, description="Initial-calibration iteration limit."
    )
    cycle_calibration_windows: int = Field(
        default=8, ge=1, description="History windows the initial calibration plans over."
    )
    cycle_online_steps: int = Field(default=5, ge=1, description="Adam steps per online update.")
    cycle_max_rejections: int = Field(
        default=2, ge=1, description="Run of counted rejections after which the cycle falls back."
    )
    cycle_batch_size: int = Field(
        default=1000,
        ge=1,
        description="Buildings learned and planned together as one tensor batch (a chunk).",
    )
    cycle_shards: int = Field(
        default=1,
        ge=1,
        le=4096,
        description=(
            "Shards of buildings whose hourly cycle replicas lead separately (PostgreSQL "
            "advisory locks); more shards spread one hour over more workers."
        ),
    )
    cycle_leader_retry_s: float = Field(
        default=30.0,
        gt=0,
        description="How often a replica on PostgreSQL looks for hours no leader finished.",
    )
    cycle_torch_threads: int = Field(
        default=1,
        ge=0,
        description=(
            "Intra-op threads of torch in a process that runs cycles (0: torch's default). "
            "The cycle's tensors are small; more threads than idle cores slow it down "
            "many times over."
        ),
    )
    gil_switch_interval_s: float = Field(
        default=0.001,
        gt=0,
        le=0.1,
        description=(
            "Python's thread switch interval in `serve` (sys.setswitchinterval): how long "
            "a computing thread (the hourly cycle) may keep the interpreter lock once the "
            "event loop asks for it. Python's default is 0.005."
        ),
    )
    cycle_in_child_process: bool | Literal["auto"] = Field(
        default="auto",
        description=(
            "Where `serve`'s scheduler computes an hour's cycles: true, in a child process "
            "(the API keeps its interpreter lock to itself: /action stays fast while a "
            "fleet's cycle runs); false, in the scheduler's thread (no second process "
            "with torch, about 360 MiB); auto, in the child once an hour has "
            "cycle_child_min_buildings buildings to run. `bldgctl worker` serves no API: "
            "auto there means its own thread."
        ),
    )
    cycle_child_min_buildings: int = Field(
        default=20,
        ge=1,
        description=(
            "With cycle_in_child_process=auto: the fewest buildings in one hour's run that "
            "go to the child process (fewer take a few seconds of the hour in the thread)."
        ),
    )
    cycle_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description=(
            "CPU niceness added to what runs the scheduler's cycles inside `serve`: its "
            "thread (on Linux), or the child process with cycle_in_child_process. The API "
            "then preempts the cycle, which has the rest of the hour."
        ),
    )
    cycle_rejection_max_mse_c2: float = Field(
        default=0.5,
        ge=0.0,
        description=(
            "A rejected update counts toward the fallback only while the parameters in use "
            "predict the held-out day worse than this (24 h rollout MSE, °C²); 0: every one."
        ),
    )
