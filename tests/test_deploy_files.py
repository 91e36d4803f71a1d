"""Deployment files agree with the package: install steps, entry point, settings, routes.

No Docker engine or systemd runs here, so the files are checked statically: the
Dockerfile's install steps against the Makefile's and the README's, every ``BLDGCTL_*``
variable against :class:`service.core.settings.Settings`, the compose file and the Home
Assistant package as YAML (the telemetry payload template is rendered and fed to the real
ingest parser), and the systemd unit's keys.
"""

from __future__ import annotations

import json
import re
import tomllib
from datetime import UTC, datetime
from fnmatch import fnmatch
from pathlib import Path
from typing import Any

import jinja2
import pytest
import yaml
from packaging.specifiers import SpecifierSet

from service.api.app import create_app
from service.core.settings import Settings, env_names
from service.ingest import REQUIRED, parse_body
from tests.helpers.homeassistant import Tagged, ha

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "Dockerfile").read_text()
MAKEFILE = (ROOT / "Makefile").read_text()
README = (ROOT / "README.md").read_text()
UNIT = (ROOT / "deploy" / "bldgctl.service").read_text()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
TORCH_PIN = re.compile(r"torch==([0-9][0-9A-Za-z.+]*)")
ENV_NAME = re.compile(r"\bBLDGCTL_[A-Z0-9_]+\b")


def _instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments gone."""
    out: list[tuple[str, str]] = []
    pending = ""
    for line in text.splitlines():
        stripped = line.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        pending += stripped.removesuffix("\\").strip() + " "
        if not stripped.endswith("\\"):
            word, _, args = pending.strip().partition(" ")
            out.append((word.upper(), args.strip()))
            pending = ""
    return out


DOCKER = _instructions(DOCKERFILE)


def _args(word: str) -> list[str]:
    return [a for w, a in DOCKER if w == word]


def _docker_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for args in _args("ENV"):
        for pair in args.split():
            key, _, value = pair.partition("=")
            env[key] = value
    return env


def _settings_env_names() -> set[str]:
    return set(env_names())


def test_torch_pin_and_extras_agree_everywhere() -> None:
    pins = {
        name: set(TORCH_PIN.findall(text))
        for name, text in [("Dockerfile", DOCKERFILE), ("Makefile", MAKEFILE),
                           ("README", README), ("systemd unit", UNIT)]
    }  # fmt: skip
    assert all(len(p) == 1 for p in pins.values()), pins
    versions = {p.pop() for p in pins.values()}
    assert len(versions) == 1, versions
    (version,) = versions
    torch_spec = next(d for d in PYPROJECT["project"]["dependencies"] if d.startswith("torch"))
    assert SpecifierSet(torch_spec.removeprefix("torch")).contains(version)

    runs = _args("RUN")
    torch_step = next(i for i, r in enumerate(runs) if "torch==" in r)
    package_step = next(i for i, r in enumerate(runs) if re.search(r"install '\.\[", r))
    assert torch_step < package_step  # torch first, as in the Makefile
    assert "/whl/cpu" in runs[torch_step]
    docker_extras = set(re.search(r"'\.\[([a-z,]+)\]'", runs[package_step])[1].split(","))  # type: ignore[index]
    make_extras = set(re.search(r"'\.\[([a-z,]+)\]'", MAKEFILE)[1].split(","))  # type: ignore[index]
    assert docker_extras == make_extras - {"dev"}
    assert docker_extras <= set(PYPROJECT["project"]["optional-dependencies"])
    assert f"pip install '.[{','.join(sorted(docker_extras))}]'" in README


def test_dockerfile_image_user_volume_entry_point(tmp_path: Path) -> None:
    assert _args("FROM") == ["python:3.11-slim"]
    user = _args("USER")[-1]
    assert user not in ("root", "0")
    assert json.loads(_args("VOLUME")[0]) == ["/var/lib/bldgctl"]
    env = _docker_env()
    assert env["BLDGCTL_DATABASE_URL"].startswith("sqlite:////var/lib/bldgctl/")
    assert env["BLDGCTL_HOST"] == "0.0.0.0"
    assert set(ENV_NAME.findall(DOCKERFILE)) <= _settings_env_names()
    assert f"EXPOSE {env['BLDGCTL_PORT']}" in [f"EXPOSE {a}" for a in _args("EXPOSE")]
    for args in _args("COPY"):
        *sources, _ = args.split()
        for source in sources:
            assert (ROOT / source).exists(), source
    entry, cmd = json.loads(_args("ENTRYPOINT")[0]), json.loads(_args("CMD")[0])
    assert entry == ["bldgctl"] and cmd == ["serve"]
    assert "bldgctl" in PYPROJECT["project"]["scripts"]
    assert "serve" in _cli_options()
    healthcheck = _args("HEALTHCHECK")[0]
    assert "/healthz" in healthcheck and "/healthz" in _app_paths(tmp_path)


def _cli_options() -> dict[str, set[str]]:
    """Every top-level command of the CLI and its option flags."""
    import typer.main

    from service.cli.main import _register, app

    _register()
    group: Any = typer.main.get_command(app)  # a click group (typer's own click)
    return {
        name: {flag for p in command.params for flag in (*p.opts, *p.secondary_opts)}
        for name, command in group.commands.items()
    }


def _app_paths(tmp_path: Path) -> set[str]:
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path / 'paths.db'}"))
    paths = set(app.openapi()["paths"])
    app.state.engine.dispose()
    return paths


def test_compose_file(tmp_path: Path) -> None:
    compose = yaml.safe_load((ROOT / "deploy" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"postgres", "api", "worker"} <= set(services)
    build = services["api"]["build"]
    assert (
        ROOT / "deploy" / build["context"] / build["dockerfile"]
    ).resolve() == ROOT / "Dockerfile"
    api, worker = services["api"], services["worker"]
    assert api["command"] == ["serve", "--no-scheduler"] and api["deploy"]["replicas"] == 2
    assert worker["command"] == ["worker"]
    options = _cli_options()
    for name, service in services.items():
        if name in ("postgres", "proxy"):  # not bldgctl's image (proxy: test_exposure.py)
            continue
        cmd = service["command"]
        assert cmd[0] in options, cmd
        assert {a for a in cmd if a.startswith("--")} <= options[cmd[0]], cmd
        env = service["environment"]
        assert set(env) <= _settings_env_names()
        assert env["BLDGCTL_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert service["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in ("postgres", "api", "worker"):
        test = services[name]["healthcheck"]["test"]
        assert test[0] in ("CMD", "CMD-SHELL") and len(test) >= 2, name
    api_check = " ".join(api["healthcheck"]["test"])
    assert "/readyz" in api_check and "/readyz" in _app_paths(tmp_path)
    assert services["migrate"]["command"] == ["db", "upgrade"]
    assert api["depends_on"]["migrate"]["condition"] == "service_completed_successfully"


def _secret(value: Any) -> str:
    assert isinstance(value, Tagged) and value.tag == "!secret", value
    return value.value


def _render_payload(template: str, unit: str = "°C") -> bytes:
    """The telemetry payload as Home Assistant would render it for sample readings, on a
    system in ``unit`` (the climate entity and the outdoor sensor read in that unit)."""
    f = unit == "°F"
    states = {
        "sensor.outdoor_temperature": "25.7" if f else "-3.5",
        "sensor.solar_irradiance": "unavailable",  # no irradiance sensor: posts 0
        "sensor.heat_pump_power": "1250",
        "sensor.backup_heater_power": "0",
    }
    attrs = {
        ("climate.heat_pump", "current_temperature"): 68.9 if f else 20.5,
        ("sensor.bldgctl_setpoint", "unit_of_measurement"): unit,
        ("sensor.bldgctl_fail_safe_schedule", "unit"): unit,
        ("sensor.outdoor_temperature", "unit_of_measurement"): unit,
    }
    env = jinja2.Environment(undefined=jinja2.StrictUndefined)
    env.filters["to_json"] = json.dumps
    env.globals.update(
        now=lambda: datetime(2025, 1, 15, 7, 5, 42, 123, tzinfo=UTC),
        states=lambda entity: states[entity],
        state_attr=lambda entity, attr: attrs[(entity, attr)],
    )
    return env.from_string(template).render().encode()


def test_home_assistant_package() -> None:
    pkg = ha("bldgctl.yaml")
    secrets = ha("secrets.example.yaml")
    rest, savings = pkg["rest"]
    assert secrets[_secret(rest["resource"])].endswith("/action")
    assert "/savings?period=month" in secrets[_secret(savings["resource_template"])]
    assert secrets[_secret(savings["headers"]["Authorization"])].startswith("Bearer bldg_")
    auth_secret = _secret(rest["headers"]["Authorization"])
    assert secrets[auth_secret].startswith("Bearer bldg_")
    (sensor,) = rest["sensor"]
    assert "value_json.setpoint_c" in sensor["value_template"]
    assert "hvac_mode" in sensor["json_attributes"]

    command = pkg["rest_command"]["bldgctl_telemetry"]
    assert secrets[_secret(command["url"])].endswith("/telemetry")
    assert _secret(command["headers"]["Authorization"]) == auth_secret
    assert command["method"] == "POST" and command["content_type"] == "application/json"
    body = _render_payload(command["payload"])
    (sample,) = parse_body(body, "application/json")  # the daemon's own parser accepts it
    assert set(json.loads(body)["samples"][0]) >= set(REQUIRED)
    ts, t_in, t_out, q_sol, p_hp, p_bh, _ = sample
    assert ts == int(datetime(2025, 1, 15, 7, 5, tzinfo=UTC).timestamp())
    assert (t_in, t_out, q_sol, p_hp, p_bh) == (20.5, -3.5, 0.0, 1.25, 0.0)
    # A °F system posts °C: 68.9 °F indoors = 20.5 °C, 25.7 °F outdoors = −3.5 °C.
    (sample_f,) = parse_body(_render_payload(command["payload"], "°F"), "application/json")
    assert sample_f[1:3] == pytest.approx((20.5, -3.5), abs=0.01)

    automations = {a["id"]: a for a in pkg["automation"]}
    post = automations["bldgctl_post_telemetry"]
    assert post["triggers"] == [{"trigger": "time_pattern", "minutes": "/5"}]
    assert post["actions"][0]["action"] == "rest_command.bldgctl_telemetry"
    # Rejections come back in a 200 body: the automation surfaces them.
    assert post["actions"][0]["response_variable"] == "posted"
    assert "persistent_notification.create" in yaml.safe_dump(post["actions"][1:])
    apply = automations["bldgctl_apply_action"]
    assert any(t.get("entity_id") == "sensor.bldgctl_setpoint" for t in apply["triggers"])
    calls = yaml.safe_dump(apply["actions"])
    assert "climate.set_temperature" in calls and "sensor.bldgctl_setpoint" in calls


def _unit_sections(text: str) -> dict[str, list[tuple[str, str]]]:
    """Sections of a systemd unit as (key, value) lists: keys may repeat (Environment=)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None and "=" in line, f"not a key=value line: {line!r}"
        key, _, value = line.partition("=")
        current.append((key, value))
    return sections


def test_systemd_unit() -> None:
    sections = _unit_sections(UNIT)
    assert set(sections) == {"Unit", "Service", "Install"}
    service = dict(sections["Service"])
    program, *args = service["ExecStart"].split()
    assert program.endswith("/bin/bldgctl") and args == ["serve"]
    assert program.startswith("/")  # systemd wants an absolute path
    assert service["Restart"] == "on-failure"
    assert service["StateDirectory"] == "bldgctl"
    assert service["EnvironmentFile"].lstrip("-").startswith("/etc/bldgctl/")
    assert service["NoNewPrivileges"] == "yes"
    assert service["ProtectSystem"] in ("strict", "full")
    assert service["ProtectHome"] in ("yes", "read-only")
    env = dict(v.split("=", 1) for k, v in sections["Service"] if k == "Environment")
    assert set(env) <= _settings_env_names()
    assert env["BLDGCTL_DATABASE_URL"].startswith("sqlite:////var/lib/bldgctl/")
    assert dict(sections["Install"])["WantedBy"] == "multi-user.target"
    assert "network-online.target" in dict(sections["Unit"])["After"]


def test_dashboard_files_ship_with_the_package() -> None:
    """Every served static file matches the package-data patterns (so a wheel has it)."""
    patterns = PYPROJECT["tool"]["setuptools"]["package-data"]["*"]
    static = ROOT / "service" / "dashboard" / "static"
    files = [p for p in static.rglob("*") if p.is_file() and p.name != "README.md"]
    assert {"index.html", "app.js", "uPlot.iife.min.js", "LICENSE"} <= {p.name for p in files}
    for path in files:
        assert any(fnmatch(path.name, p) for p in patterns), path
