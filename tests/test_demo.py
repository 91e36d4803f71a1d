"""`bldgctl serve --demo` as a real subprocess: it fits on its simulated history, serves
MPC actions for the building ``demo``, and Ctrl-C stops it cleanly; re-running resets
the demo building."""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select

from controller.sim.house import load_house
from service.core.settings import CycleSettings, Settings
from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.models import ApiKey, Building, Telemetry
from service.db.session import make_sessionmaker
from service.demo.run import DEMO_DATABASE_URL, demo_settings
from service.demo.setup import create_demo_building, create_demo_keys, reset_building
from service.repo.telemetry import add_samples

BLDGCTL = "from service.cli.main import main; main()"
# Small learning budgets: the demo's mechanics are under test here, not the model.
FAST_CYCLE = {
    "BLDGCTL_CYCLE_SYSID_ITER": "5",
    "BLDGCTL_CYCLE_SYSID_STARTS": "1",
    "BLDGCTL_CYCLE_IMITATION_EPOCHS": "2",
    "BLDGCTL_CYCLE_CALIBRATION_ITER": "5",
    "BLDGCTL_CYCLE_CALIBRATION_WINDOWS": "2",
    "BLDGCTL_CYCLE_ONLINE_STEPS": "1",
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _reader(stream: object, lines: queue.Queue[str]) -> None:
    for line in iter(stream.readline, ""):  # type: ignore[attr-defined]
        lines.put(line)


def _wait_line(lines: queue.Queue[str], pattern: str, deadline: float, seen: list[str]) -> str:
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        seen.append(line)
        match = re.search(pattern, line)
        if match:
            return match.group(1)
    raise AssertionError(f"no line matching {pattern!r} in:\n{''.join(seen)}")


@pytest.mark.slow
def test_serve_demo_plans_with_mpc_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("BLDGCTL_")}
    env |= FAST_CYCLE | {
        "BLDGCTL_DATABASE_URL": f"sqlite:///{tmp_path / 'demo.db'}",
        "BLDGCTL_PORT": str(port),
        "BLDGCTL_LOG_LEVEL": "warning",
    }
    args = ["serve", "--demo", "--speed", "1", "--history-days", "4"]
    server = subprocess.Popen(
        [sys.executable, "-c", BLDGCTL, *args], cwd=tmp_path, env=env, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=_reader, args=(server.stdout, lines), daemon=True)
    reader.start()
    seen: list[str] = []
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 55
        url = _wait_line(lines, r"bldgctl demo on (http://\S+)", deadline, seen)
        assert url == base
        operator = _wait_line(lines, r"operator key:\s+(bldg_\S+)", deadline, seen)
        homeowner = _wait_line(lines, r"homeowner key:\s+(bldg_\S+)", deadline, seen)
        action: dict[str, object] = {}
        while time.monotonic() < deadline:
            assert server.poll() is None, "".join(seen)
            try:
                answer = httpx.get(
                    f"{base}/v1/buildings/demo/action",
                    headers={"Authorization": f"Bearer {operator}"},
                    timeout=5,
                )
            except httpx.TransportError:
                time.sleep(0.2)
                continue
            assert answer.status_code == 200, answer.text
            action = answer.json()
            if action["source"] == "mpc":
                break
            time.sleep(0.2)
        assert action.get("source") == "mpc", action
        assert isinstance(action["p_hp_kw"], float) and len(action["plan"]) == 24  # type: ignore[arg-type]
        assert httpx.get(f"{base}/healthz", timeout=5).status_code == 200
        assert httpx.get(f"{base}/docs", timeout=5).status_code == 200
        assert "/v1/buildings/{building_id}/cycle" in httpx.get(f"{base}/openapi.json").text
        # The homeowner reads the price (and only the operator may read the building).
        owner = {"Authorization": f"Bearer {homeowner}"}
        price = httpx.get(f"{base}/v1/buildings/demo/discomfort-price", headers=owner, timeout=5)
        assert price.json()["w_c_usd_per_degc_h"] == 0.2
        assert httpx.get(f"{base}/v1/buildings/demo", headers=owner, timeout=5).status_code == 403
        # After a simulated day: its cost next to the thermostat's on the same weather.
        cost = _wait_line(
            lines, r"day 1 \(2023-01-11\): cost so far \$(\d+\.\d\d), thermostat", deadline, seen
        )
        assert float(cost) > 0
        # ... and the savings report's estimate of the bill saving next to the true one.
        assert re.search(r"bill saving: estimated -?\d+\.\d %.* true -?\d+\.\d %", seen[-1]), seen[
            -1
        ]
        server.send_signal(signal.SIGINT)
        code = server.wait(timeout=30)
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
        reader.join(timeout=10)  # the pipe is at its end once the process has exited
        assert server.stdout is not None
        server.stdout.close()
    while not lines.empty():
        seen.append(lines.get())
    output = "".join(seen)
    # uvicorn shuts down gracefully, then re-raises SIGINT: the conventional exit 128 + 2.
    assert code == 130, output
    assert "demo stopped after" in output and "Traceback" not in output


def test_demo_database_default_and_reset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("BLDGCTL_DATABASE_URL", raising=False)
    monkeypatch.delenv("BLDGCTL_CYCLE_POLL_S", raising=False)
    defaults = demo_settings(Settings(), speed_s_per_hour=3.0)
    assert defaults.database_url == DEMO_DATABASE_URL and defaults.cycle.poll_s == 0.25
    assert defaults.cycle.catch_up_hours == 0
    given = Settings(
        database_url=f"sqlite:///{tmp_path / 'x.db'}", cycle=CycleSettings(catch_up_hours=5)
    )
    assert demo_settings(given).database_url == given.database_url
    assert demo_settings(given).cycle.catch_up_hours == 5

    engine = make_engine(given.database_url)
    upgrade(engine)
    factory = make_sessionmaker(engine)
    house = load_house()
    assert reset_building(engine, "demo") is False
    create_demo_building(factory, house)
    first = create_demo_keys(factory, "demo")
    with factory() as s:
        sample = (1_700_000_000, 20.0, 5.0, 0.0, 1.0, 0.0, False)
        add_samples(s, building_id="demo", samples=[sample], received_ts=1, min_coverage=0.75)
        s.commit()
    assert reset_building(engine, "demo") is True
    create_demo_building(factory, house)
    second = create_demo_keys(factory, "demo")
    with factory() as s:
        assert s.scalar(select(func.count()).select_from(Telemetry)) == 0
        assert s.get(Building, "demo") is not None
        keys = list(s.scalars(select(ApiKey)))
    building_keys = [k for k in keys if k.building_id == "demo"]
    assert len(building_keys) == 2  # the first run's homeowner and gateway keys are gone
    operators = {k.id: k.revoked_ts is None for k in keys if k.role == "operator"}
    # The first run's operator key is revoked; the second run's is the only active one.
    assert operators == {first.operator.split("_")[1]: False, second.operator.split("_")[1]: True}
    engine.dispose()
