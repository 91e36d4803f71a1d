"""Every role × endpoint cell, 401 vs 403, building scope, revoked keys, no key in logs."""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from typing import Any

import pytest
from sqlalchemy import text
from starlette.testclient import TestClient

from service.api.app import create_app
from service.core.settings import Settings
from service.repo.keys import create_key, revoke_key
from service.repo.params import add_param_version
from tests.helpers.api import BUILDING, auth
from tests.helpers.database import BACKENDS, fresh_db_url

T = (int(time.time()) // 3600 - 3) * 3600
_ids = itertools.count()


def _sample_body() -> dict[str, Any]:
    ts = datetime.fromtimestamp(T, UTC).isoformat()
    return {"samples": [{"ts": ts, "t_in_c": 20, "t_out_c": 1, "q_sol_wm2": 0, "p_hp_kw": 1,
                         "p_bh_kw": 0}]}  # fmt: skip


def _forecast_body() -> dict[str, Any]:
    ts = datetime.fromtimestamp(T + 7200, UTC).isoformat()
    return {"hours": [{"ts": ts, "t_out_c": 1, "q_sol_wm2": 0}]}


def _new_building() -> dict[str, Any]:
    return {**BUILDING, "id": f"new-{next(_ids)}"}


B = "/v1/buildings/house-1"
ALL = {"gateway", "homeowner", "operator"}
GW_OP = {"gateway", "operator"}
HO_OP = {"homeowner", "operator"}
OP = {"operator"}
# (method, path, json body factory, roles allowed, status when allowed)
ENDPOINTS: list[tuple[str, str, Callable[[], Any] | None, set[str], int]] = [
    ("POST", "/v1/buildings", _new_building, OP, 201),
    ("GET", "/v1/buildings", None, OP, 200),
    ("GET", B, None, OP, 200),
    ("POST", f"{B}/telemetry", _sample_body, GW_OP, 200),
    ("GET", f"{B}/telemetry", None, OP, 200),
    ("POST", f"{B}/forecast", _forecast_body, GW_OP, 200),
    ("GET", f"{B}/forecast", None, GW_OP, 200),
    ("GET", f"{B}/action", None, ALL, 200),
    ("GET", f"{B}/discomfort-price", None, HO_OP, 200),
    ("PUT", f"{B}/discomfort-price", lambda: {"w_c_usd_per_degc_h": 0.3}, HO_OP, 200),
    ("GET", f"{B}/params", None, OP, 200),
    ("GET", f"{B}/params/history", None, OP, 200),
    ("GET", "/healthz", None, ALL | {"none"}, 200),
    ("GET", "/readyz", None, ALL | {"none"}, 200),
    ("GET", "/metrics", None, OP, 200),  # an operator key: its series name buildings
]
# Short paths get the same rules (the daemon in this module has one building until a
# POST /v1/buildings adds more, so those run against a fresh single-building app below).
SHORT = [
    ("POST", "/telemetry", _sample_body, GW_OP, 200),
    ("GET", "/telemetry", None, OP, 200),
    ("GET", "/action", None, ALL, 200),
    ("GET", "/discomfort-price", None, HO_OP, 200),
    ("PUT", "/discomfort-price", lambda: {"w_c_usd_per_degc_h": 0.3}, HO_OP, 200),
    ("GET", "/params", None, OP, 200),
    ("GET", "/forecast", None, GW_OP, 200),
]
SHORT_PATHS = {p for _, p, *_ in SHORT}
ROLES = ["gateway", "homeowner", "operator", "none"]


class Env:
    def __init__(self, url: str) -> None:
        self.app = create_app(Settings(database_url=url))
        self.client = TestClient(self.app)
        with self.app.state.sessionmaker() as s:
            _, root = create_key(s, role="operator")
            s.commit()
        assert (
            self.client.post("/v1/buildings", json=BUILDING, headers=auth(root)).status_code == 201
        )
        self.tokens: dict[str, str] = {"operator": root}
        with self.app.state.sessionmaker() as s:
            for role in ("gateway", "homeowner"):
                self.tokens[role] = create_key(s, role=role, building_id="house-1")[1]
            self.tokens["scoped-operator"] = create_key(s, role="operator", building_id="house-1")[
                1
            ]
            theta = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
            add_param_version(s, building_id="house-1", theta_state=theta, reason="t")
            s.commit()

    def call(
        self, method: str, path: str, body: Callable[[], Any] | None, token: str | None
    ) -> Any:
        headers = auth(token) if token else {}
        return self.client.request(method, path, json=body() if body else None, headers=headers)

    def close(self) -> None:
        self.client.close()
        self.app.state.engine.dispose()


@pytest.fixture(scope="module", params=BACKENDS)
def env(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    """One app shared by the matrix (state changes are repeatable, e.g. duplicate posts)."""
    e = Env(fresh_db_url(request, tmp_path_factory.mktemp("auth"), "auth"))
    yield e
    e.close()


@pytest.mark.parametrize("role", ROLES)
@pytest.mark.parametrize(("method", "path", "body", "allowed", "ok"), ENDPOINTS + SHORT)
def test_role_matrix(
    env: Env, method: str, path: str, body: Any, allowed: set[str], ok: int, role: str
) -> None:
    if path in SHORT_PATHS:
        # Short paths need exactly one building: drop those the POST cells created.
        with env.app.state.sessionmaker() as s:
            s.execute(text("DELETE FROM buildings WHERE id <> 'house-1'"))
            s.commit()
    response = env.call(method, path, body, env.tokens.get(role))
    if role in allowed:
        assert response.status_code == ok, response.text
    elif role == "none":
        assert response.status_code == 401
        assert response.headers["www-authenticate"].startswith("Bearer")
        assert response.headers["content-type"].startswith("application/problem+json")
    else:
        assert response.status_code == 403, response.text
        assert response.json()["status"] == 403


def test_other_building_and_scoped_operator(env: Env) -> None:
    root = env.tokens["operator"]
    env.client.post("/v1/buildings", json={**BUILDING, "id": "other"}, headers=auth(root))
    for role in ("gateway", "homeowner", "scoped-operator"):
        token = env.tokens[role]
        assert env.call("GET", "/v1/buildings/other/action", None, token).status_code == 403
        # Nonexistent building: still 403 for a scoped key (existence is not revealed).
        assert env.call("GET", "/v1/buildings/ghost/action", None, token).status_code == 403
    scoped = env.tokens["scoped-operator"]
    assert env.call("GET", f"{B}/params", None, scoped).status_code == 200
    assert env.call("GET", "/v1/buildings/ghost/action", None, root).status_code == 404
    # With two buildings the short paths say so.
    short = env.call("GET", "/action", None, root)
    assert short.status_code == 404 and "exactly one building" in short.json()["detail"]
    with env.app.state.sessionmaker() as s:
        s.execute(text("DELETE FROM buildings WHERE id <> 'house-1'"))
        s.commit()


@pytest.mark.parametrize(
    "header",
    ["Bearer bldg_ffffffffffff_nosuchsecret", "Bearer garbage", "Basic dXNlcjpwYXNz", "Bearer "],
)
def test_unknown_or_malformed_key_is_401(env: Env, header: str) -> None:
    response = env.client.get(f"{B}/action", headers={"Authorization": header})
    assert response.status_code == 401
    assert "Bearer" in response.headers["www-authenticate"]


def test_revoked_key_is_401_and_keys_never_logged(
    env: Env, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    with env.app.state.sessionmaker() as s:
        row, token = create_key(s, role="gateway", building_id="house-1")
        s.commit()
    assert env.call("GET", f"{B}/action", None, token).status_code == 200
    assert env.call("GET", f"{B}/params", None, token).status_code == 403
    with env.app.state.sessionmaker() as s:
        revoke_key(s, key_id=row.id)
        s.commit()
    assert env.call("GET", f"{B}/action", None, token).status_code == 401
    env.client.get(f"{B}/action", headers={"Authorization": f"Bearer {token}x"})
    assert row.id in caplog.text  # the public id is logged …
    secret = token.split("_", 2)[2]
    for t in [token, secret, *env.tokens.values()]:
        assert t not in caplog.text  # … the key never is
