"""`bldgctl serve` on a fresh directory creates the database; the example gateway posts a
day of 5-minute CSV telemetry to the real server and reads /action (one quick test)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from service.cli.main import _register, app

ROOT = Path(__file__).resolve().parents[1]
# The console script's entry point (``python -m service.cli.main`` would register the
# commands on a second copy of the module).
BLDGCTL = "from service.cli.main import main; main()"
GATEWAY = ROOT / "deploy" / "examples" / "gateway.py"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _day_csv(path: Path) -> int:
    start = (int(time.time()) // 86400 - 1) * 86400  # yesterday, UTC midnight
    lines = ["ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw"]
    for k in range(288):
        ts = datetime.fromtimestamp(start + 300 * k, UTC).isoformat()
        hour = k / 12
        lines.append(
            f"{ts},{20 + (hour % 6) / 10:.2f},{-2 + hour / 6:.2f},{0 if hour < 8 else 100},1.2,0"
        )
    path.write_text("\n".join(lines) + "\n")
    return 288


def _cli(env_url: str, monkeypatch: pytest.MonkeyPatch, *args: str) -> str:
    _register()
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", env_url)
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.stdout.strip().splitlines()[-1]


@pytest.mark.slow
def test_serve_fresh_directory_and_gateway_script(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("BLDGCTL_")}
    env["BLDGCTL_LOG_LEVEL"] = "warning"
    server = subprocess.Popen(
        [sys.executable, "-c", BLDGCTL, "serve", "--port", str(port)],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert server.poll() is None, server.stdout.read() if server.stdout else ""
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "server did not start"
            time.sleep(0.2)
        db = tmp_path / "bldgctl.db"
        assert db.exists()
        url = f"sqlite:///{db}"
        operator = _cli(url, monkeypatch, "keys", "create", "--role", "operator")
        created = httpx.post(
            f"{base}/v1/buildings",
            json={"id": "home", "name": "Home", "timezone": "America/New_York",
                  "p_hp_max_kw": 3.0, "p_bh_max_kw": 5.0},
            headers={"Authorization": f"Bearer {operator}"},
        )  # fmt: skip
        assert created.status_code == 201, created.text
        gateway_key = _cli(
            url, monkeypatch, "keys", "create", "--role", "gateway", "--building", "home"
        )

        csv_path = tmp_path / "day.csv"
        rows = _day_csv(csv_path)
        run = subprocess.run(
            [sys.executable, str(GATEWAY), "--url", base, "--csv", str(csv_path)],
            env={**env, "BLDGCTL_API_KEY": gateway_key}, capture_output=True, text=True,
            timeout=60,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr
        summary = json.loads(run.stdout)
        assert summary["telemetry"] == {
            "posted": rows,
            "accepted": rows,
            "duplicates": 0,
            "rejected": 0,
        }
        action = summary["action"]
        assert action["source"] == "fallback" and action["setpoint_c"] in (18.0, 21.0)
        assert len(action["plan"]) == 24 and summary["revalidated_unchanged"] is True
        # Re-running the gateway is idempotent.
        again = subprocess.run(
            [sys.executable, str(GATEWAY), "--url", base, "--csv", str(csv_path), "--batch", "0"],
            env={**env, "BLDGCTL_API_KEY": gateway_key}, capture_output=True, text=True,
            timeout=60,
        )  # fmt: skip
        assert json.loads(again.stdout)["telemetry"]["duplicates"] == rows
        hourly = httpx.get(
            f"{base}/v1/buildings/home/telemetry",
            params={"resolution": "hourly"},
            headers={"Authorization": f"Bearer {operator}"},
        ).json()["hours"]
        assert len(hourly) == 24 and all(h["coverage"] == 1.0 for h in hourly)
        no_key = subprocess.run(
            [sys.executable, str(GATEWAY), "--url", base], env=env, capture_output=True, text=True
        )
        assert no_key.returncode == 2
    finally:
        server.terminate()
        try:
            out, _ = server.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            out, _ = server.communicate()
    assert operator not in out and gateway_key not in out  # keys never reach the log
