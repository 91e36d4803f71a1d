"""Check the package in a real Home Assistant: config check, then two short live runs.

    python deploy/homeassistant/check_in_ha.py --hass /tmp/ha-2024.12/bin/hass

Install a release first with ``deploy/homeassistant/install_ha.sh VERSION PYTHON VENV``
(e.g. 2024.12.5 with Python 3.12, 2025.4.4 with Python 3.13). Run from the repository
root with the project's Python (it starts ``bldgctl serve``). Steps, each printed as
``ok``/``FAIL``:

1. ``hass --script check_config`` on a configuration holding the package unchanged but for
   the secrets: no error.
2. Metric system, against a real ``bldgctl serve`` on a local SQLite database: a building,
   its keys and a hold at 22.5 °C; Home Assistant (``--skip-pip``) with a
   ``generic_thermostat`` that starts ``off``. Checked: the setpoint sensor and the
   climate entity take the values of ``/action`` (mode heat, 22.5), the backup switch
   follows ``backup_allowed``, the fail-safe sensor holds ``valid_until``, the plan and
   source entities exist, and the posted telemetry is stored in bldgctl.
3. US customary (°F) system, against a stub ``/action`` whose ``valid_until`` is past:
   the setpoint sensor shows °F, the fail-safe applies the current hour of the last
   ``fallback_schedule`` in °F with the backup heater held off, the savings sensor takes
   the stub report's ``savings_usd``, and the telemetry the stub receives is in °C.

For the live runs the check's copy of the package posts telemetry every 20 s instead of
every 5 minutes; nothing else in it changes. Home Assistant's states are read back by a
reporting automation in the check's own configuration, which posts them to a local
collector. Exit status 0 when every step passed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime, timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.request import Request, urlopen

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
BLDGCTL = str(Path(sys.executable).parent / "bldgctl")  # the project venv's CLI
INDOOR_C = 20.0  # the check's indoor sensor
# Errors of this machine, not of the package: the camera component (a frontend
# dependency) looks for the libturbojpeg system library on 2025.x.
ENVIRONMENT_ERRORS = ("libturbojpeg",)
OUTDOOR_C = 5.0


def num(value: Any) -> float | None:
    """A reported state as a number (the report's templates render text)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Collector:
    """A local HTTP server: POST /report (states from Home Assistant), and, as the stub
    daemon, GET /action and POST /telemetry."""

    def __init__(
        self, action: dict[str, Any] | None = None, savings: dict[str, Any] | None = None
    ) -> None:
        self.reports: list[dict[str, Any]] = []
        self.telemetry: list[dict[str, Any]] = []
        self.action, self.savings = action, savings
        collector = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def _send(self, status: int, body: dict[str, Any]) -> None:
                data = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self) -> None:
                if self.path.endswith("/action") and collector.action is not None:
                    self._send(200, collector.action)
                elif "/savings?" in self.path and collector.savings is not None:
                    self._send(200, collector.savings)
                else:
                    self._send(404, {"detail": "not here"})

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])) or b"{}")
                if self.path.startswith("/report"):
                    collector.reports.append(body)
                    self._send(200, {})
                elif self.path.endswith("/telemetry"):
                    collector.telemetry.append(body)
                    n = len(body.get("samples", []))
                    self._send(200, {"accepted": n, "duplicates": 0, "rejected": 0,
                                     "rejections": []})  # fmt: skip
                else:
                    self._send(404, {"detail": "not here"})

        self.port = free_port()
        self.server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def last(self) -> dict[str, Any]:
        return self.reports[-1] if self.reports else {}

    def close(self) -> None:
        self.server.shutdown()


def configuration(unit_system: str, report_url: str, http_port: int) -> str:
    """The check's configuration.yaml: the heat pump as a generic_thermostat, sensors, a
    backup-heater switch and the reporting automation."""
    f = unit_system == "us_customary"
    unit = "°F" if f else "°C"
    t_in = INDOOR_C * 1.8 + 32 if f else INDOOR_C
    t_out = OUTDOOR_C * 1.8 + 32 if f else OUTDOOR_C
    report = {
        "setpoint": "{{ states('sensor.bldgctl_setpoint') }}",
        "setpoint_unit": "{{ state_attr('sensor.bldgctl_setpoint', 'unit_of_measurement') }}",
        "source": "{{ states('sensor.bldgctl_source') }}",
        "plan_hours": "{{ states('sensor.bldgctl_plan') }}",
        "predicted": "{{ states('sensor.bldgctl_predicted_indoor_temperature') }}",
        "reason": "{{ states('sensor.bldgctl_reason') }}",
        "fail_safe": "{{ states('sensor.bldgctl_fail_safe_schedule') }}",
        "climate": "{{ states('climate.heat_pump') }}",
        "climate_temperature": "{{ state_attr('climate.heat_pump', 'temperature') }}",
        "climate_current": "{{ state_attr('climate.heat_pump', 'current_temperature') }}",
        "backup": "{{ states('switch.backup_heater') }}",
        "savings": "{{ states('sensor.bldgctl_savings_this_month') }}",
    }
    payload = json.dumps(report)
    return f"""
homeassistant:
  name: bldgctl check
  unit_system: {unit_system}
  time_zone: UTC
  latitude: 36.07
  longitude: -79.79
  elevation: 270
  packages: !include_dir_named packages
http:
  server_host: 127.0.0.1
  server_port: {http_port}
logger:
  default: warning
input_boolean:
  heater:
    name: heat pump relay
  backup_enable:
    name: backup heater enable
    initial: true
template:
  - sensor:
      - name: indoor temperature
        unit_of_measurement: "{unit}"
        device_class: temperature
        state: "{t_in:.1f}"
      - name: outdoor temperature
        unit_of_measurement: "{unit}"
        device_class: temperature
        state: "{t_out:.1f}"
switch:
  - platform: template
    switches:
      backup_heater:
        value_template: "{{{{ is_state('input_boolean.backup_enable', 'on') }}}}"
        turn_on:
          action: input_boolean.turn_on
          target:
            entity_id: input_boolean.backup_enable
        turn_off:
          action: input_boolean.turn_off
          target:
            entity_id: input_boolean.backup_enable
climate:
  - platform: generic_thermostat
    name: heat pump
    unique_id: check_heat_pump
    heater: input_boolean.heater
    target_sensor: sensor.indoor_temperature
    initial_hvac_mode: "off"
rest_command:
  check_report:
    url: "{report_url}"
    method: POST
    content_type: application/json
    payload: {json.dumps(payload)}
automation check:
  - id: check_report
    alias: report states to the check
    triggers:
      - trigger: time_pattern
        seconds: "/5"
    actions:
      - action: rest_command.check_report
"""


def write_config(
    root: Path, *, unit_system: str, base: str, keys: dict[str, str], collector: Collector
) -> Path:
    cfg = root / f"config-{unit_system}"
    (cfg / "packages").mkdir(parents=True, exist_ok=True)
    package = (HERE / "bldgctl.yaml").read_text()
    package = package.replace('minutes: "/5"', 'seconds: "/20"', 1)  # telemetry only
    (cfg / "packages" / "bldgctl.yaml").write_text(package)
    secrets = {
        "bldgctl_action_url": f"{base}/v1/buildings/house-1/action",
        "bldgctl_telemetry_url": f"{base}/v1/buildings/house-1/telemetry",
        "bldgctl_gateway_authorization": f"Bearer {keys['gateway']}",
        "bldgctl_homeowner_authorization": f"Bearer {keys['homeowner']}",
    }
    example = (HERE / "secrets.example.yaml").read_text()
    template = example[example.index("bldgctl_savings_url_template:") :]
    template = template.replace("https://bldgctl.example.net", base)
    (cfg / "secrets.yaml").write_text(
        "".join(f'{k}: "{v}"\n' for k, v in secrets.items()) + template
    )
    report_url = f"http://127.0.0.1:{collector.port}/report"
    (cfg / "configuration.yaml").write_text(configuration(unit_system, report_url, free_port()))
    return cfg


class Checks:
    def __init__(self) -> None:
        self.failed = 0

    def __call__(self, ok: bool, what: str, detail: Any = "") -> None:
        print(f"{'ok  ' if ok else 'FAIL'} {what}" + (f": {detail}" if detail != "" else ""))
        self.failed += not ok


def package_errors(log: str) -> list[str]:
    """ERROR lines of a Home Assistant log, less this machine's (ENVIRONMENT_ERRORS)."""
    lines = [ln for ln in log.splitlines() if " ERROR " in ln]
    return [ln for ln in lines if not any(e in ln for e in ENVIRONMENT_ERRORS)]


def check_config(hass: Path, cfg: Path, check: Checks) -> None:
    out = subprocess.run(
        [str(hass), "--script", "check_config", "-c", str(cfg)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    text = out.stdout + out.stderr
    bad = [ln for ln in text.splitlines() if "Invalid config" in ln or "ERROR" in ln]
    check(out.returncode == 0 and not bad, "check_config: no error", bad or out.returncode)
    if bad or out.returncode:
        print(text[-3000:])


def run_hass(hass: Path, cfg: Path, seconds: float, done: Any) -> str:
    log = cfg / "hass.log"
    with log.open("w") as fh:
        proc = subprocess.Popen(
            [str(hass), "-c", str(cfg), "--skip-pip"], stdout=fh, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + seconds
        try:
            while time.monotonic() < deadline and not done():
                if proc.poll() is not None:
                    break
                time.sleep(2)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
    return log.read_text()


def http(method: str, url: str, key: str, body: Any = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = Request(url, data=data, method=method, headers={
        "Authorization": f"Bearer {key}", "Content-Type": "application/json",
    })  # fmt: skip
    with urlopen(req, timeout=30) as r:
        return json.loads(r.read() or b"null")


def bldgctl(env: dict[str, str], *args: str) -> str:
    out = subprocess.run(
        [BLDGCTL, *args], env=env, capture_output=True, text=True,
        timeout=120, cwd=REPO,
    )  # fmt: skip
    if out.returncode:
        raise RuntimeError(out.stderr)
    return out.stdout.strip().splitlines()[-1]


def metric_run(hass: Path, root: Path, check: Checks) -> None:
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO),
           "BLDGCTL_DATABASE_URL": f"sqlite:///{root / 'bldgctl.db'}"}  # fmt: skip
    daemon = subprocess.Popen(
        [BLDGCTL, "serve", "--host", "127.0.0.1", "--port",
         str(port), "--no-scheduler"], env=env, cwd=REPO,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    collector = Collector()
    try:
        for _ in range(120):
            try:
                urlopen(f"{base}/healthz", timeout=2)
                break
            except OSError:
                time.sleep(0.5)
        operator = bldgctl(env, "keys", "create", "--role", "operator")
        http("POST", f"{base}/v1/buildings", operator, {
            "id": "house-1", "name": "HA check", "timezone": "UTC",
            "p_hp_max_kw": 3.0, "p_bh_max_kw": 6.0,
        })  # fmt: skip
        keys = {role: bldgctl(env, "keys", "create", "--role", role, "--building", "house-1")
                for role in ("gateway", "homeowner")}  # fmt: skip
        http("POST", f"{base}/v1/buildings/house-1/hold", keys["homeowner"], {"setpoint_c": 22.5,
             "end": (datetime.now(UTC) + timedelta(hours=3)).isoformat()})  # fmt: skip
        action = http("GET", f"{base}/v1/buildings/house-1/action", keys["gateway"])
        cfg = write_config(root, unit_system="metric", base=base, keys=keys, collector=collector)
        check_config(hass, cfg, check)

        def stored() -> list[dict[str, Any]]:
            t = http("GET", f"{base}/v1/buildings/house-1/telemetry", operator)
            return t if isinstance(t, list) else t.get("samples", [])

        def done() -> bool:
            r = collector.last()
            return bool(r) and num(r.get("climate_temperature")) == 22.5 and bool(stored())

        log = run_hass(hass, cfg, 150, done)
        r = collector.last()
        check(bool(r), "metric: Home Assistant ran and reported its states")
        check(r.get("setpoint") == "22.5", "metric: sensor.bldgctl_setpoint = setpoint_c 22.5",
              r.get("setpoint"))  # fmt: skip
        check(r.get("climate") == "heat", "metric: the climate entity, started off, heats",
              r.get("climate"))  # fmt: skip
        check(num(r.get("climate_temperature")) == 22.5, "metric: climate temperature 22.5 °C",
              r.get("climate_temperature"))  # fmt: skip
        want_backup = "on" if action["backup_allowed"] else "off"
        check(r.get("backup") == want_backup, f"metric: backup switch {want_backup} "
              f"(backup_allowed {action['backup_allowed']})", r.get("backup"))  # fmt: skip
        check(r.get("source") == action["source"], "metric: sensor.bldgctl_source", r.get("source"))
        check(r.get("plan_hours") == str(len(action["plan"])), "metric: sensor.bldgctl_plan hours",
              r.get("plan_hours"))  # fmt: skip
        check(bool(r.get("reason")) and r.get("reason") == action["reason"][:255],
              "metric: sensor.bldgctl_reason", r.get("reason"))  # fmt: skip
        fs = r.get("fail_safe", "")
        check(fs[:16] == action["valid_until"][:16], "metric: fail-safe sensor = valid_until", fs)
        rows = stored()
        check(bool(rows), "metric: the posted telemetry is stored in bldgctl", len(rows))
        if rows:
            check(abs(rows[-1]["t_in_c"] - INDOOR_C) < 0.01, "metric: stored t_in_c °C",
                  rows[-1]["t_in_c"])  # fmt: skip
        errors = package_errors(log)
        check(not errors, "metric: no ERROR in Home Assistant's log", errors[:5])
    finally:
        collector.close()
        daemon.terminate()
        daemon.wait(timeout=30)


def fahrenheit_run(hass: Path, root: Path, check: Checks) -> None:
    now = datetime.now(UTC)
    hour = now.replace(minute=0, second=0, microsecond=0)
    past = hour - timedelta(hours=1)
    schedule = [{"ts": (past + timedelta(hours=k)).isoformat(), "setpoint_c": 19.0 if k == 1
                 else 21.0, "backup_allowed": k != 1} for k in range(24)]  # fmt: skip
    action = {
        "setpoint_c": 20.0, "hvac_mode": "heat", "p_hp_kw": None, "p_bh_kw": None,
        "backup_allowed": True, "valid_from": past.isoformat(),
        "valid_until": (now - timedelta(minutes=10)).isoformat(), "generated_at": past.isoformat(),
        "source": "fallback", "reason": "stale answer (check stub)", "param_version": None,
        "plan": [{"ts": s["ts"], "p_hp_kw": None, "p_bh_kw": None, "t_in_c": s["setpoint_c"]}
                 for s in schedule], "fallback_schedule": schedule,
    }  # fmt: skip
    # The savings report's shape (GET …/savings), as the stub's answer.
    savings = {
        "building_id": "house-1",
        "period": "month",
        "currency": "USD",
        "method": "check stub",
        "totals": {},
        "periods": [
            {
                "start": hour.replace(day=1).isoformat(),
                "end": now.isoformat(),
                "phase": "controlled",
                "bill_usd": 81.25,
                "energy_kwh": 541.7,
                "backup_kwh": 12.0,
                "discomfort_degc_h": 3.5,
                "baseline": None,
                "savings_usd": 15.85,
                "savings_pct": 16.3,
                "savings_pct_band": None,
            }
        ],
    }
    collector = Collector(action, savings)
    base = f"http://127.0.0.1:{collector.port}"
    keys = {"gateway": "bldg_stub_gateway", "homeowner": "bldg_stub_homeowner"}
    try:
        cfg = write_config(root, unit_system="us_customary", base=base, keys=keys,
                           collector=collector)  # fmt: skip
        check_config(hass, cfg, check)
        want_f = round(19.0 * 1.8 + 32, 1)

        def done() -> bool:
            r = collector.last()
            t = num(r.get("climate_temperature"))
            near = t is not None and abs(t - want_f) <= 0.5
            return near and bool(collector.telemetry) and r.get("savings") == "15.85"

        log = run_hass(hass, cfg, 170, done)
        r = collector.last()
        check(r.get("setpoint_unit") == "°F" and r.get("setpoint") == "68.0",
              "°F: sensor.bldgctl_setpoint 20 °C shows as 68.0 °F",
              (r.get("setpoint"), r.get("setpoint_unit")))  # fmt: skip
        # A °F thermostat keeps whole degrees (generic_thermostat: precision 1 °F).
        t = num(r.get("climate_temperature"))
        check(t is not None and abs(t - want_f) <= 0.5,
              f"°F: past valid_until + grace the fail-safe sets 19 °C = {want_f} °F (±0.5)",
              r.get("climate_temperature"))  # fmt: skip
        check(r.get("backup") == "off", "°F: fail-safe holds the backup heater off",
              r.get("backup"))  # fmt: skip
        check(r.get("savings") == "15.85", "°F: sensor.bldgctl_savings_this_month = savings_usd",
              r.get("savings"))  # fmt: skip
        sent = [s for body in collector.telemetry for s in body.get("samples", [])]
        check(bool(sent), "°F: telemetry posted", len(sent))
        if sent:
            check(abs(sent[-1]["t_in_c"] - INDOOR_C) < 0.05
                  and abs(sent[-1]["t_out_c"] - OUTDOOR_C) < 0.05,
                  "°F: telemetry posted in °C", sent[-1])  # fmt: skip
        errors = package_errors(log)
        check(not errors, "°F: no ERROR in Home Assistant's log", errors[:5])
    finally:
        collector.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hass", type=Path, required=True, help="the venv's bin/hass")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = parser.parse_args()
    version = subprocess.run([str(args.hass), "--version"], capture_output=True, text=True)
    print(f"Home Assistant {version.stdout.strip()}")
    root = Path(tempfile.mkdtemp(prefix="bldgctl-ha-"))
    check = Checks()
    try:
        metric_run(args.hass, root, check)
        fahrenheit_run(args.hass, root, check)
    finally:
        if args.keep:
            print(f"kept {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)
    print(f"{'all passed' if not check.failed else f'{check.failed} failed'}")
    return 1 if check.failed else 0


if __name__ == "__main__":
    sys.exit(main())
