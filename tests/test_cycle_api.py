"""POST …/cycle: the action and phase timings, roles, the app clock, and /action staying
responsive while a cycle computes."""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

import service.cycle.scheduling.fleet_hour as batch
from controller.units import HOUR_S
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.timeutil import iso
from service.repo.keys import create_key
from tests.helpers.api import auth
from tests.helpers.cycle import FIT_H, fast_settings, new_building

URL = "/v1/buildings/h1/cycle"


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock(FIT_H + HOUR_S + 125)  # 2 minutes past the hour after the first fit


@pytest.fixture
def app(fitted_template: Path, tmp_path: Path, clock: ManualClock) -> Iterator[FastAPI]:
    target = tmp_path / "db.sqlite"
    shutil.copyfile(fitted_template, target)
    application = create_app(fast_settings(f"sqlite:///{target}"), clock=clock)
    yield application
    application.state.engine.dispose()


@pytest.fixture
def keys(app: FastAPI) -> dict[str, str]:
    new_building(app.state.sessionmaker, "other")
    out = {}
    with app.state.sessionmaker() as s:
        for name, role, building in (
            ("operator", "operator", None),
            ("operator-other", "operator", "other"),
            ("operator-h1", "operator", "h1"),
            ("gateway", "gateway", "h1"),
            ("homeowner", "homeowner", "h1"),
        ):
            _, out[name] = create_key(s, role=role, building_id=building)
        s.commit()
    return out


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


def test_cycle_returns_the_action_and_phase_timings(
    client: TestClient, keys: dict[str, str]
) -> None:
    hour = FIT_H + HOUR_S
    r = client.post(URL, json={"at": iso(hour + 900)}, headers=auth(keys["operator"]))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["hour"] == iso(hour) and body["source"] == "mpc"
    assert body["param_version"] == 2  # online mode: the calibration step made version 2
    assert set(body["phases_s"]) >= {"resample", "learn", "calibrate", "solve", "write"}
    assert all(v >= 0 for v in body["phases_s"].values()) and body["total_s"] > 0
    assert body["learning"]["calibration"]["status"] == "stepped"
    action = client.get(
        "/v1/buildings/h1/action", params={"at": iso(hour)}, headers=auth(keys["gateway"])
    ).json()
    assert body["action"] == action and action["source"] == "mpc"
    assert action["reason"] == body["reason"] and action["valid_from"] == iso(hour)
    metrics = client.get("/metrics", headers=auth(keys["operator"])).text
    assert 'bldgctl_cycle_runs_total{source="mpc"} 1.0' in metrics
    assert "bldgctl_cycle_duration_seconds_count 1.0" in metrics
    assert 'bldgctl_parameter_versions{building="h1"} 2.0' in metrics


def test_at_from_the_query_or_the_app_clock(
    client: TestClient, keys: dict[str, str], clock: ManualClock
) -> None:
    op = auth(keys["operator"])
    by_clock = client.post(URL, headers=op).json()
    assert by_clock["hour"] == iso(FIT_H + HOUR_S)
    by_query = client.post(URL, params={"at": iso(FIT_H + 2 * HOUR_S)}, headers=op).json()
    assert by_query["hour"] == iso(FIT_H + 2 * HOUR_S)
    # The clock is what the whole API calls now: /action's default hour follows it.
    clock.set(FIT_H + 2 * HOUR_S + 10)
    action = client.get("/v1/buildings/h1/action", headers=op).json()
    assert action["valid_from"] == iso(FIT_H + 2 * HOUR_S) and action == by_query["action"]
    bad = client.post(URL, json={"at": "2024-01-01T00:00:00"}, headers=op)
    assert bad.status_code == 422


def test_ingest_checks_for_future_samples_by_the_app_clock(
    client: TestClient, keys: dict[str, str], clock: ManualClock
) -> None:
    now = clock.now_ts()
    rows = [
        {"ts": iso(t), "t_in_c": 20.0, "t_out_c": 0.0, "q_sol_wm2": 0.0, "p_hp_kw": 1.0,
         "p_bh_kw": 0.0}
        for t in (now - 300, now + 2 * HOUR_S)
    ]  # fmt: skip
    r = client.post(
        "/v1/buildings/h1/telemetry", json={"samples": rows}, headers=auth(keys["gateway"])
    )
    body = r.json()
    assert (body["accepted"], body["rejected"]) == (1, 1)
    assert body["rejections"][0]["field"] == "samples[1].ts"


@pytest.mark.parametrize(
    ("key", "status"),
    [("gateway", 403), ("homeowner", 403), ("operator-other", 403), (None, 401),
     ("operator-h1", 200)],
)  # fmt: skip
def test_only_operators_of_the_building_may_run_a_cycle(
    client: TestClient, keys: dict[str, str], key: str | None, status: int
) -> None:
    headers = auth(keys[key]) if key else {}
    r = client.post(URL, json={"at": iso(FIT_H + HOUR_S)}, headers=headers)
    assert r.status_code == status, r.text
    missing = client.post("/v1/buildings/nope/cycle", headers=auth(keys["operator"]))
    assert missing.status_code == 404


def test_action_answers_while_a_cycle_computes(
    client: TestClient, keys: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    started, release = threading.Event(), threading.Event()
    compute = batch.compute_many

    def slow_compute(*args: Any, **kwargs: Any) -> Any:
        started.set()
        assert release.wait(30), "the test never released the cycle"
        return compute(*args, **kwargs)

    monkeypatch.setattr(batch, "compute_many", slow_compute)
    result: dict[str, Any] = {}

    def post() -> None:
        response = client.post(
            URL, json={"at": iso(FIT_H + HOUR_S)}, headers=auth(keys["operator"])
        )
        result["status"] = response.status_code

    worker = threading.Thread(target=post)
    worker.start()
    try:
        assert started.wait(30)
        t0 = time.perf_counter()
        action = client.get(
            "/v1/buildings/h1/action", params={"at": iso(FIT_H)}, headers=auth(keys["gateway"])
        )
        took = time.perf_counter() - t0
        assert action.status_code == 200 and action.json()["source"] == "mpc"
        assert took < 5.0 and worker.is_alive()  # answered while the cycle still waits
    finally:
        release.set()
        worker.join(60)
    assert result["status"] == 200
