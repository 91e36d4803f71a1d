"""Daemon settings, read from ``BLDGCTL_*`` environment variables (pydantic-settings).

:class:`Settings` holds the daemon-wide fields and one group per concern, each a settings
class of its own with its own prefix, so every variable keeps its flat name:
``BLDGCTL_CYCLE_SYSID_ITER`` sets ``settings.cycle.sysid_iter``, ``BLDGCTL_ACTION_MAX_AGE_S``
``settings.action.max_age_s``. Tests and benchmarks pass groups explicitly, e.g.
``Settings(database_url=url, cycle=CycleSettings(sysid_iter=3))`` (a group built so reads
the environment for the fields it is not given). The learning options default to the
agent's (:mod:`controller.defaults`); each default is stated once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from controller import defaults

MIB = 1024 * 1024


class ActionSettings(BaseSettings):
    """``BLDGCTL_ACTION_*``: how ``GET /action`` answers and caches."""

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_ACTION_", extra="forbid")

    max_age_s: int = Field(
        default=60,
        ge=0,
        description="Cache-Control max-age of /action; clients revalidate by ETag.",
    )
    carry_over_h: int = Field(
        default=3,
        ge=0,
        le=23,
        description=(
            "While an hour's cycle has not run yet, /action serves that hour from the newest "
            "MPC plan made at most this many hours before; 0 serves the fallback instead."
        ),
    )
    cache_ttl_s: float = Field(
        default=5.0,
        ge=0,
        le=3600,
        description=(
            "How long /action answers stay in the in-process cache (0: off). A change made "
            "in this process applies at once; one made by another replica or CLI process "
            "within this many seconds."
        ),
    )
    cache_max_entries: int = Field(
        default=100_000, ge=1, description="Most /action answers the in-process cache holds."
    )
    fast_path: bool = Field(
        default=True,
        description=(
            "Answer GET /action from memory in front of FastAPI's routing when the key and "
            "the answer are cached (the same bytes; anything else goes through the app)."
        ),
    )


class AuthSettings(BaseSettings):
    """``BLDGCTL_AUTH_*``: the API key check."""

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_AUTH_", extra="forbid")

    cache_ttl_s: float = Field(
        default=10.0,
        ge=0,
        le=3600,
        description=(
            "How long an API key's check is cached in-process (0: off). A key revoked in "
            "this process is refused at once; by `bldgctl keys revoke` within this time."
        ),
    )


class PageSettings(BaseSettings):
    """``BLDGCTL_PAGE_*``: page sizes of the telemetry exports."""

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_PAGE_", extra="forbid")

    limit_default: int = Field(default=2016, ge=1, description="Default page size of exports.")
    limit_max: int = Field(default=50_000, ge=1, description="Largest page size of exports.")


class CycleSettings(BaseSettings):
    """``BLDGCTL_CYCLE_*``: the hourly cycle (``service.cycle``): when and where it runs,
    the history it reads, and the size of its learning steps."""

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_CYCLE_", extra="forbid")

    scheduler_enabled: bool = Field(
        default=True, description="Run the hourly cycle inside `bldgctl serve`."
    )
    minute: int = Field(
        default=2, ge=0, le=59, description="Minute past each hour at which the cycle runs."
    )
    catch_up_hours: int = Field(
        default=24, ge=0, le=24 * 14, description="Missed hours the scheduler catches up on."
    )
    misfire_grace_s: int = Field(
        default=900, ge=1, description="How late a scheduled run may still start."
    )
    poll_s: float = Field(
        default=1.0, gt=0, le=60, description="Poll period of the scheduler under a non-wall clock."
    )
    history_days: int = Field(
        default=28, ge=3, le=366, description="History the cycle fits and recalibrates on."
    )
    min_history_h: int = Field(
        default=72, ge=26, description="Covered hours needed before the first fit."
    )
    online_window_h: int = Field(
        default=96, ge=50, description="Recent hours each online update learns from."
    )
    x0_max_age_s: int = Field(
        default=900, ge=60, description="Oldest indoor temperature the MPC may start from."
    )
    sysid_iter: int = Field(
        default=defaults.SYSID_LM_ITER, ge=1, description="Warm-start LM iterations."
    )
    sysid_starts: int = Field(
        default=defaults.SYSID_STARTS, ge=1, description="Warm-start multi-starts."
    )
    imitation_epochs: int = Field(
        default=defaults.IMITATION_EPOCHS, ge=0, description="Imitation epochs."
    )
    calibration_iter: int = Field(
        default=defaults.CALIBRATION_MAX_ITER,
        ge=1,
        description="Initial-calibration iteration limit.",
    )
    calibration_windows: int = Field(
        default=defaults.CALIBRATION_WINDOWS,
        ge=1,
        description="History windows the initial calibration plans over.",
    )
    online_steps: int = Field(
        default=defaults.ONLINE_STEPS, ge=1, description="Adam steps per online update."
    )
    max_rejections: int = Field(
        default=defaults.MAX_REJECTIONS,
        ge=1,
        description="Run of counted rejections after which the cycle falls back.",
    )
    batch_size: int = Field(
        default=1000,
        ge=1,
        description="Buildings learned and planned together as one tensor batch (a chunk).",
    )
    shards: int = Field(
        default=1,
        ge=1,
        le=4096,
        description=(
            "Shards of buildings whose hourly cycle replicas lead separately (PostgreSQL "
            "advisory locks); more shards spread one hour over more workers."
        ),
    )
    leader_retry_s: float = Field(
        default=30.0,
        gt=0,
        description="How often a replica on PostgreSQL looks for hours no leader finished.",
    )
    torch_threads: int = Field(
        default=1,
        ge=0,
        description=(
            "Intra-op threads of torch in a process that runs cycles (0: torch's default). "
            "The cycle's tensors are small; more threads than idle cores slow it down "
            "many times over."
        ),
    )
    in_child_process: bool | Literal["auto"] = Field(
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
    child_min_buildings: int = Field(
        default=20,
        ge=1,
        description=(
            "With cycle_in_child_process=auto: the fewest buildings in one hour's run that "
            "go to the child process (fewer take a few seconds of the hour in the thread)."
        ),
    )
    nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description=(
            "CPU niceness added to what runs the scheduler's cycles inside `serve`: its "
            "thread (on Linux), or the child process with cycle_in_child_process. The API "
            "then preempts the cycle, which has the rest of the hour."
        ),
    )
    rejection_max_mse_c2: float = Field(
        default=defaults.REJECTION_MAX_MSE_C2,
        ge=0.0,
        description=(
            "A rejected update counts toward the fallback only while the parameters in use "
            "predict the held-out day worse than this (24 h rollout MSE, °C²); 0: every one."
        ),
    )


class RateLimitSettings(BaseSettings):
    """``BLDGCTL_RATE_LIMIT_*``: the per-key token bucket in front of the API."""

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_RATE_LIMIT_", extra="forbid")

    rps: float = Field(
        default=20.0,
        ge=0,
        description=(
            "Requests a second each API key may make on average, per process (0: no limit); "
            "past it and the burst, 429 with Retry-After."
        ),
    )
    burst: int = Field(
        default=200, ge=1, description="Requests an API key may make at once (token bucket)."
    )


class RetentionSettings(BaseSettings):
    """``BLDGCTL_RETENTION_*``: how long each kind of data is kept by the daily purge
    (:mod:`service.retention`); 0 keeps a kind of data for ever."""

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_RETENTION_", extra="forbid")

    telemetry_days: int = Field(
        default=90,
        ge=0,
        description="Days of raw 5-minute telemetry kept (at least the cycle's history).",
    )
    hourly_days: int = Field(
        default=3 * 365,
        ge=0,
        description=(
            "Days of hourly rows kept: resampled telemetry, forecasts and prices (at least "
            "the cycle's history)."
        ),
    )
    plans_days: int = Field(
        default=365, ge=0, description="Days of hourly plans kept (at least the history)."
    )
    cycle_runs_days: int = Field(
        default=365,
        ge=0,
        description="Days of cycle-run records kept (more than the catch-up window).",
    )
    audit_days: int = Field(
        default=5 * 365, ge=0, description="Days of the settings audit log kept."
    )
    params_all_days: int = Field(
        default=7,
        ge=1,
        description=(
            "Every parameter version of these newest days is kept; older ones are compacted "
            "to the last of each UTC day, plus every version whose reason or structure "
            "differs from the one before it, the first fit and the newest."
        ),
    )
    purge_enabled: bool = Field(
        default=True, description="Run the daily purge inside the scheduler (serve, worker)."
    )


def env_names() -> dict[str, str]:
    """Every environment variable of :class:`Settings` and the attribute it sets
    (``"BLDGCTL_CYCLE_SYSID_ITER"``: ``"cycle.sysid_iter"``)."""
    out: dict[str, str] = {}
    for name, info in Settings.model_fields.items():
        group = info.default_factory
        if isinstance(group, type) and issubclass(group, BaseSettings):
            prefix = group.model_config.get("env_prefix", "")
            out |= {f"{prefix}{field}".upper(): f"{name}.{field}" for field in group.model_fields}
        else:
            out[f"BLDGCTL_{name}".upper()] = name
    return out


class Settings(BaseSettings):
    """Every setting of the daemon; ``BLDGCTL_<NAME>`` overrides each field, and each
    group's own prefix (``BLDGCTL_CYCLE_<NAME>`` …) the fields of the group.

    Timestamps are integer UTC epoch seconds everywhere in the database.
    """

    model_config = SettingsConfigDict(env_prefix="BLDGCTL_", extra="forbid")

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
    setpoint_step_c: float = Field(
        default=0.5,
        ge=0,
        le=5,
        description=(
            "/action serves setpoint_c (and the fallback schedule's setpoints) rounded to "
            "this step, °C, as thermostats take them; 0: unrounded."
        ),
    )
    sqlite_synchronous: Literal["FULL", "NORMAL"] = Field(
        default="FULL",
        description=(
            "SQLite's synchronous pragma. FULL: an acknowledged write survives a process "
            "crash, an OS crash and a power loss. NORMAL (faster ingest): it survives a "
            "process crash; an OS crash or power loss may roll back the newest "
            "transactions (docs/reliability.md)."
        ),
    )
    bootstrap_key_file: Path | None = Field(
        default=None,
        description=(
            "If set and the database holds no operator key, `serve` creates one and writes it "
            "to this file (mode 0600) instead of ever logging it."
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
    action: ActionSettings = Field(default_factory=ActionSettings)
    auth: AuthSettings = Field(default_factory=AuthSettings)
    page: PageSettings = Field(default_factory=PageSettings)
    cycle: CycleSettings = Field(default_factory=CycleSettings)
    rate_limit: RateLimitSettings = Field(default_factory=RateLimitSettings)
    retention: RetentionSettings = Field(default_factory=RetentionSettings)

    @model_validator(mode="after")
    def _retention_keeps_the_history(self) -> Settings:
        """Retention never drops data the cycle, learning or catch-up still read."""
        need = self.cycle.history_days + 1  # the look-back, and the hour being resampled
        for name in ("telemetry", "hourly", "plans"):
            days = getattr(self.retention, f"{name}_days")
            if days and days < need:
                raise ValueError(
                    f"retention_{name}_days: must be 0 (keep for ever) or at least "
                    f"cycle_history_days + 1 = {need}, got {days}"
                )
        runs = self.retention.cycle_runs_days
        if runs and runs * 24 <= self.cycle.catch_up_hours + 24:
            raise ValueError(
                "retention_cycle_runs_days: must be 0 or longer than the catch-up window "
                f"plus a day ({self.cycle.catch_up_hours} h + 24 h), got {runs} days"
            )
        return self
