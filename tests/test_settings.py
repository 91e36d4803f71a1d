"""The settings' groups keep every ``BLDGCTL_*`` variable's name, and each default is
stated once (the learning budgets are the agent's own defaults)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from service.core.settings import CycleSettings, Settings, env_names

# Every variable of the flat settings before the groups (one field each), the value a test
# sets, and where that value must land.
OLD_VARIABLES: list[tuple[str, str, str, Any]] = [
    ("BLDGCTL_DATABASE_URL", "sqlite:///x.db", "database_url", "sqlite:///x.db"),
    ("BLDGCTL_HOST", "0.0.0.0", "host", "0.0.0.0"),
    ("BLDGCTL_PORT", "8181", "port", 8181),
    ("BLDGCTL_LOG_LEVEL", "debug", "log_level", "debug"),
    ("BLDGCTL_MAX_BODY_BYTES", "4096", "max_body_bytes", 4096),
    ("BLDGCTL_MIN_HOURLY_COVERAGE", "0.5", "min_hourly_coverage", 0.5),
    ("BLDGCTL_FUTURE_TOLERANCE_S", "30", "future_tolerance_s", 30),
    ("BLDGCTL_SQLITE_BUSY_TIMEOUT_MS", "123", "sqlite_busy_timeout_ms", 123),
    ("BLDGCTL_ACTION_MAX_AGE_S", "7", "action.max_age_s", 7),
    ("BLDGCTL_ACTION_CARRY_OVER_H", "5", "action.carry_over_h", 5),
    ("BLDGCTL_ACTION_CACHE_TTL_S", "2.5", "action.cache_ttl_s", 2.5),
    ("BLDGCTL_ACTION_CACHE_MAX_ENTRIES", "17", "action.cache_max_entries", 17),
    ("BLDGCTL_AUTH_CACHE_TTL_S", "3.5", "auth.cache_ttl_s", 3.5),
    ("BLDGCTL_ACTION_FAST_PATH", "false", "action.fast_path", False),
    ("BLDGCTL_PAGE_LIMIT_DEFAULT", "11", "page.limit_default", 11),
    ("BLDGCTL_PAGE_LIMIT_MAX", "13", "page.limit_max", 13),
    ("BLDGCTL_BOOTSTRAP_KEY_FILE", "/tmp/k", "bootstrap_key_file", Path("/tmp/k")),
    ("BLDGCTL_CYCLE_SCHEDULER_ENABLED", "false", "cycle.scheduler_enabled", False),
    ("BLDGCTL_CYCLE_MINUTE", "17", "cycle.minute", 17),
    ("BLDGCTL_CYCLE_CATCH_UP_HOURS", "5", "cycle.catch_up_hours", 5),
    ("BLDGCTL_CYCLE_MISFIRE_GRACE_S", "61", "cycle.misfire_grace_s", 61),
    ("BLDGCTL_CYCLE_POLL_S", "0.5", "cycle.poll_s", 0.5),
    ("BLDGCTL_CYCLE_HISTORY_DAYS", "9", "cycle.history_days", 9),
    ("BLDGCTL_CYCLE_MIN_HISTORY_H", "48", "cycle.min_history_h", 48),
    ("BLDGCTL_CYCLE_ONLINE_WINDOW_H", "60", "cycle.online_window_h", 60),
    ("BLDGCTL_CYCLE_X0_MAX_AGE_S", "120", "cycle.x0_max_age_s", 120),
    ("BLDGCTL_CYCLE_SYSID_ITER", "3", "cycle.sysid_iter", 3),
    ("BLDGCTL_CYCLE_SYSID_STARTS", "2", "cycle.sysid_starts", 2),
    ("BLDGCTL_CYCLE_IMITATION_EPOCHS", "4", "cycle.imitation_epochs", 4),
    ("BLDGCTL_CYCLE_CALIBRATION_ITER", "6", "cycle.calibration_iter", 6),
    ("BLDGCTL_CYCLE_CALIBRATION_WINDOWS", "3", "cycle.calibration_windows", 3),
    ("BLDGCTL_CYCLE_ONLINE_STEPS", "7", "cycle.online_steps", 7),
    ("BLDGCTL_CYCLE_MAX_REJECTIONS", "9", "cycle.max_rejections", 9),
    ("BLDGCTL_CYCLE_BATCH_SIZE", "12", "cycle.batch_size", 12),
    ("BLDGCTL_CYCLE_SHARDS", "8", "cycle.shards", 8),
    ("BLDGCTL_CYCLE_LEADER_RETRY_S", "2.5", "cycle.leader_retry_s", 2.5),
    ("BLDGCTL_CYCLE_TORCH_THREADS", "3", "cycle.torch_threads", 3),
    ("BLDGCTL_GIL_SWITCH_INTERVAL_S", "0.002", "gil_switch_interval_s", 0.002),
    ("BLDGCTL_CYCLE_IN_CHILD_PROCESS", "true", "cycle.in_child_process", True),
    ("BLDGCTL_CYCLE_CHILD_MIN_BUILDINGS", "3", "cycle.child_min_buildings", 3),
    ("BLDGCTL_CYCLE_NICE", "4", "cycle.nice", 4),
    ("BLDGCTL_CYCLE_REJECTION_MAX_MSE_C2", "0.25", "cycle.rejection_max_mse_c2", 0.25),
]
# Variables added since the groups, each in its group.
NEW_VARIABLES: list[tuple[str, str, str, Any]] = [
    ("BLDGCTL_SQLITE_SYNCHRONOUS", "NORMAL", "sqlite_synchronous", "NORMAL"),
    ("BLDGCTL_RETENTION_TELEMETRY_DAYS", "120", "retention.telemetry_days", 120),
    ("BLDGCTL_RETENTION_HOURLY_DAYS", "400", "retention.hourly_days", 400),
    ("BLDGCTL_RETENTION_PLANS_DAYS", "100", "retention.plans_days", 100),
    ("BLDGCTL_RETENTION_CYCLE_RUNS_DAYS", "30", "retention.cycle_runs_days", 30),
    ("BLDGCTL_RETENTION_AUDIT_DAYS", "60", "retention.audit_days", 60),
    ("BLDGCTL_RETENTION_PARAMS_ALL_DAYS", "3", "retention.params_all_days", 3),
    ("BLDGCTL_RETENTION_PURGE_ENABLED", "false", "retention.purge_enabled", False),
    ("BLDGCTL_RATE_LIMIT_RPS", "5", "rate_limit.rps", 5.0),
    ("BLDGCTL_RATE_LIMIT_BURST", "50", "rate_limit.burst", 50),
    ("BLDGCTL_SETPOINT_STEP_C", "0.1", "setpoint_step_c", 0.1),
]
VARIABLES = OLD_VARIABLES + NEW_VARIABLES


def _get(settings: Settings, path: str) -> Any:
    value: Any = settings
    for name in path.split("."):
        value = getattr(value, name)
    return value


@pytest.mark.parametrize(("variable", "raw", "path", "value"), VARIABLES)
def test_every_old_variable_still_sets_its_value(
    monkeypatch: pytest.MonkeyPatch, variable: str, raw: str, path: str, value: Any
) -> None:
    assert _get(Settings(), path) != value  # the test's value is not the default
    monkeypatch.setenv(variable, raw)
    assert _get(Settings(), path) == value


def test_the_list_covers_every_variable_of_the_settings() -> None:
    assert env_names() == {variable: path for variable, _, path, _ in VARIABLES}


def test_groups_are_given_explicitly_and_read_the_environment_for_the_rest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("BLDGCTL_CYCLE_SYSID_STARTS", "2")
    settings = Settings(database_url="sqlite://", cycle=CycleSettings(sysid_iter=3))
    assert (settings.cycle.sysid_iter, settings.cycle.sysid_starts) == (3, 2)
    assert settings.database_url == "sqlite://"


def test_a_flat_keyword_of_the_old_settings_is_refused() -> None:
    with pytest.raises(ValidationError, match="cycle_sysid_iter"):
        Settings(cycle_sysid_iter=3)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="sysid_itr"):
        CycleSettings(sysid_itr=3)  # type: ignore[call-arg]


def test_a_bad_value_names_the_group_and_the_field(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BLDGCTL_CYCLE_MINUTE", "60")
    with pytest.raises(ValidationError, match=r"CycleSettings\s+minute"):
        Settings()


def test_the_daemon_learns_with_the_agents_defaults() -> None:
    from controller.agent.config import AgentConfig
    from service.cycle.planning.config import agent_config

    assert agent_config(Settings()) == AgentConfig()
    small = agent_config(Settings(cycle=CycleSettings(sysid_iter=3, online_steps=2)))
    assert (small.sysid.epochs, small.online.steps) == (3, 2)


def test_reading_the_settings_loads_no_torch() -> None:
    code = "import sys, service.core.settings as s; s.Settings(); print('torch' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert out.stdout.strip() == "False"


def test_every_variable_the_readme_names_is_a_setting() -> None:
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    named = set(re.findall(r"\bBLDGCTL_[A-Z0-9_]*[A-Z0-9]\b", readme))
    assert named and named <= set(env_names())
