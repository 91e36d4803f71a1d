"""/healthz, /readyz (database, injectable scheduler), /metrics (per-app registry), /docs,
problem documents for unknown routes and methods, lifespan hooks."""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from fastapi import FastAPI
from starlette.testclient import TestClient

from service.api.app import create_app
from service.core.settings import Settings
from service.repo.keys import create_key
from tests.helpers.api import auth


@dataclass
class FakeScheduler:
    running: bool


def test_healthz_and_readyz_with_scheduler_states(client: TestClient, app: FastAPI) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["checks"] == {"database": "ok", "scheduler": "not configured"}
    app.state.scheduler = FakeScheduler(running=False)
    stopped = client.get("/readyz")
    assert stopped.status_code == 503 and stopped.json()["checks"]["scheduler"] == "stopped"
    app.state.scheduler = FakeScheduler(running=True)
    assert client.get("/readyz").status_code == 200


def test_readyz_is_503_when_the_database_is_unreachable(tmp_path: Any) -> None:
    # A SQLite file in a directory that does not exist cannot be opened.
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path}/missing/dir/x.db"))
    with TestClient(app) as c:
        response = c.get("/readyz")
    assert response.status_code == 503 and response.json()["checks"]["database"].startswith("error")
    app.state.engine.dispose()


def test_metrics_count_requests_ingest_fallbacks_and_versions(
    client: TestClient, app: FastAPI, building: dict[str, Any], make_key: Any
) -> None:
    gw = auth(make_key("gateway", "house-1"))
    ts = datetime.fromtimestamp((int(time.time()) // 3600 - 2) * 3600, UTC).isoformat()
    s = {"ts": ts, "t_in_c": 20, "t_out_c": 1, "q_sol_wm2": 0, "p_hp_kw": 1, "p_bh_kw": 0}
    client.post("/v1/buildings/house-1/telemetry", json={"samples": [s, s, {**s, "t_in_c": 99}]},
                headers=gw)  # fmt: skip
    client.get("/v1/buildings/house-1/action", headers=gw)
    op = auth(make_key("operator"))
    assert client.get("/metrics").status_code == 401  # an operator key only
    assert client.get("/metrics", headers=gw).status_code == 403
    assert client.get("/metrics", headers=auth(make_key("operator", "house-1"))).status_code == 403
    text = client.get("/metrics", headers=op).text
    assert 'bldgctl_ingest_samples_total{outcome="accepted"} 1.0' in text
    assert 'bldgctl_ingest_samples_total{outcome="duplicates"} 1.0' in text
    assert 'bldgctl_ingest_samples_total{outcome="rejected"} 1.0' in text
    assert "bldgctl_fallback_actions_total 1.0" in text
    assert 'route="/v1/buildings/{building_id}/action"' in text
    assert "bldgctl_cycle_duration_seconds_count 0.0" in text
    app.state.metrics.cycle_duration.observe(1.5)
    assert "bldgctl_cycle_duration_seconds_count 1.0" in client.get("/metrics", headers=op).text
    assert "bldgctl_parameter_versions" in text


def test_two_apps_in_one_process_keep_separate_registries(settings: Settings) -> None:
    a, b = create_app(settings), create_app(settings)
    with a.state.sessionmaker() as s:
        op = auth(create_key(s, role="operator")[1])
        s.commit()
    with TestClient(a) as ca, TestClient(b) as cb:
        for _ in range(3):
            ca.get("/healthz")
        cb.get("/healthz")
        line = 'bldgctl_http_requests_total{method="GET",route="/healthz",status="200"}'
        assert f"{line} 3.0" in ca.get("/metrics", headers=op).text
        assert f"{line} 1.0" in cb.get("/metrics", headers=op).text
    a.state.engine.dispose()
    b.state.engine.dispose()


def test_docs_openapi_and_problem_documents(client: TestClient) -> None:
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    for path in ("/v1/buildings", "/v1/buildings/{building_id}/telemetry", "/action", "/params"):
        assert path in spec["paths"]
    assert (
        "text/csv"
        in spec["paths"]["/v1/buildings/{building_id}/telemetry"]["post"]["requestBody"]["content"]
    )
    missing = client.get("/v1/nothing-here")
    assert missing.status_code == 404
    assert missing.headers["content-type"].startswith("application/problem+json")
    assert missing.json()["type"].startswith("urn:bldgctl:problem:")
    wrong = client.delete("/healthz")
    assert wrong.status_code == 405 and wrong.json()["status"] == 405
    assert "GET" in wrong.headers["allow"]


def test_lifespan_hooks_run_in_order(settings: Settings) -> None:
    events: list[str] = []

    def hook(name: str) -> Any:
        @asynccontextmanager
        async def _hook(app: FastAPI) -> AsyncIterator[None]:
            events.append(f"start {name}")
            yield
            events.append(f"stop {name}")

        return _hook

    app = create_app(settings, lifespan_hooks=[hook("a")])
    app.state.lifespan_hooks.append(hook("b"))  # a later issue may add its own
    with TestClient(app):
        assert events == ["start a", "start b"]
    assert events == ["start a", "start b", "stop b", "stop a"]
    app.state.engine.dispose()


def test_bootstrap_key_file(settings: Settings, tmp_path: Any) -> None:
    path = tmp_path / "operator.key"
    app = create_app(settings.model_copy(update={"bootstrap_key_file": path}))
    with TestClient(app) as c:
        token = path.read_text().strip()
        assert (path.stat().st_mode & 0o777) == 0o600
        assert c.get("/v1/buildings", headers=auth(token)).status_code == 200
    # A second start does not make another key.
    with TestClient(app):
        assert path.read_text().strip() == token
    app.state.engine.dispose()
