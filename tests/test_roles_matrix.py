"""The whole role × route × own/other-building matrix, derived from the app's routes.

Every route the app serves (``app.routes``, API and pages) must have an entry in ``RULES``
saying which key roles may call it: a new route without one fails
``test_every_route_is_in_the_matrix`` and its own cells. Each cell calls the route with
a key of one kind (none, gateway, homeowner, operator for all buildings, operator for
house-1) on house-1 (own) and on another building: the allowed answer, 401 without a
key, 403 for the wrong role or another building's scoped key. Also: revoked keys stop
at once; keys are stored only as SHA-256 hashes and compared in constant time.
(tests/test_api_auth.py checks the older subset and 401 vs 403 details.)
"""

from __future__ import annotations

import hashlib
import inspect
import itertools
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from fastapi.routing import iter_route_contexts
from sqlalchemy import Engine, text
from starlette.routing import Mount
from starlette.testclient import TestClient

import service.repo.keys as keys_repo
from controller.units import HOUR_S
from service.api.app import create_app
from service.core.settings import Settings
from service.db.models import ApiKey, Base
from service.repo.keys import create_key, revoke_key, verify_key
from tests.helpers.api import BUILDING, auth
from tests.helpers.database import BACKENDS, fresh_db_url

T = (int(time.time()) // HOUR_S - 3) * HOUR_S
THETA = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
KINDS = ("none", "gateway", "homeowner", "operator", "operator-for-building")
_ids = itertools.count()


def _iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def _sample() -> dict[str, Any]:
    return {"samples": [{"ts": _iso(T), "t_in_c": 20, "t_out_c": 1, "q_sol_wm2": 0, "p_hp_kw": 1,
                         "p_bh_kw": 0}]}  # fmt: skip


def _forecast() -> dict[str, Any]:
    return {"hours": [{"ts": _iso(T + 2 * HOUR_S), "t_out_c": 1, "q_sol_wm2": 0}]}


def _new_building() -> dict[str, Any]:
    return {**BUILDING, "id": f"new-{next(_ids)}"}


def _price() -> dict[str, Any]:
    return {"w_c_usd_per_degc_h": 0.3}


def _prices() -> dict[str, Any]:
    return {"hours": [{"ts": _iso(T + 5 * HOUR_S), "usd_per_kwh": 0.21}]}


def _hold() -> dict[str, Any]:
    return {"setpoint_c": 19.5, "end": _iso(int(time.time()) + 2 * HOUR_S)}


def _away() -> dict[str, Any]:
    start = (int(time.time()) // HOUR_S + 48 * (1 + next(_ids))) * HOUR_S  # never overlapping
    return {"start": _iso(start), "end": _iso(start + 24 * HOUR_S), "setpoint_c": 16.0}


def _settings() -> dict[str, Any]:
    return {"comfort_band_c": 0.5}  # the one setting a homeowner may change too


PUBLIC = frozenset(KINDS)
ANY_KEY = frozenset({"gateway", "homeowner", "operator"})
GW_OP = frozenset({"gateway", "operator"})
HO_OP = frozenset({"homeowner", "operator"})
OP = frozenset({"operator"})


@dataclass(frozen=True)
class Rule:
    """Who may call a route: key roles (``PUBLIC``: no key needed), the success status, a
    body factory, and whether only an operator key for all buildings may (creation)."""

    roles: frozenset[str]
    ok: int = 200
    body: Callable[[], Any] | None = None
    global_only: bool = False
    url: str | None = None  # what to request for a mount
    # State the route acts on, made with the operator key first: (env, building id) →
    # values of the path's other parameters.
    prepare: Callable[[Env, str], dict[str, str]] | None = None


def _a_hold(env: Env, bid: str) -> dict[str, str]:
    path = "/hold" if env.single else f"/v1/buildings/{bid}/hold"
    assert env.call("POST", path, _hold(), "operator").status_code == 201
    return {}


def _an_away(env: Env, bid: str) -> dict[str, str]:
    path = "/away" if env.single else f"/v1/buildings/{bid}/away"
    response = env.call("POST", path, _away(), "operator")
    assert response.status_code == 201, response.text
    return {"away_id": str(response.json()["id"])}


BLD = "/v1/buildings/{building_id}"
DASH = "/v1/dashboard/buildings/{building_id}"
PER_BUILDING: dict[tuple[str, str], Rule] = {
    ("POST", "/telemetry"): Rule(GW_OP, body=_sample),
    ("GET", "/telemetry"): Rule(OP),
    ("POST", "/forecast"): Rule(GW_OP, body=_forecast),
    ("GET", "/forecast"): Rule(GW_OP),
    ("GET", "/action"): Rule(ANY_KEY),
    ("GET", "/discomfort-price"): Rule(HO_OP),
    ("PUT", "/discomfort-price"): Rule(HO_OP, body=_price),
    ("GET", "/params"): Rule(OP),
    ("GET", "/params/history"): Rule(OP),
    ("GET", "/savings"): Rule(HO_OP),
    ("POST", "/cycle"): Rule(OP),
    ("GET", "/prices"): Rule(ANY_KEY),
    ("POST", "/prices"): Rule(ANY_KEY, body=_prices),
    ("GET", "/hold"): Rule(HO_OP, prepare=_a_hold),
    ("POST", "/hold"): Rule(HO_OP, ok=201, body=_hold),
    ("DELETE", "/hold"): Rule(HO_OP, ok=204, prepare=_a_hold),
    ("GET", "/away"): Rule(HO_OP),
    ("POST", "/away"): Rule(HO_OP, ok=201, body=_away),
    ("DELETE", "/away/{away_id}"): Rule(HO_OP, ok=204, prepare=_an_away),
}
RULES: dict[tuple[str, str], Rule] = {
    ("GET", "/openapi.json"): Rule(PUBLIC),
    ("GET", "/docs"): Rule(PUBLIC),
    ("GET", "/docs/static"): Rule(PUBLIC, url="/docs/static/swagger-ui.css"),
    ("GET", "/healthz"): Rule(PUBLIC),
    ("GET", "/readyz"): Rule(PUBLIC),
    ("GET", "/metrics"): Rule(OP, global_only=True),
    ("GET", "/dashboard"): Rule(PUBLIC),
    ("GET", "/dashboard/"): Rule(PUBLIC, ok=308),
    ("GET", "/dashboard/static"): Rule(PUBLIC, url="/dashboard/static/app.js"),
    ("POST", "/v1/buildings"): Rule(OP, ok=201, body=_new_building, global_only=True),
    ("GET", "/v1/buildings"): Rule(OP),
    ("GET", BLD): Rule(OP),
    ("PATCH", BLD): Rule(HO_OP, body=_settings),
    **{(m, BLD + p): r for (m, p), r in PER_BUILDING.items()},
    **PER_BUILDING,  # the short paths: the daemon's only building
    ("GET", "/v1/dashboard/whoami"): Rule(ANY_KEY),
    ("GET", "/v1/dashboard/fleet"): Rule(OP),
    ("GET", DASH + "/telemetry"): Rule(OP),
    ("GET", DASH + "/kpis"): Rule(OP),
    ("GET", DASH + "/params"): Rule(OP),
    ("GET", DASH + "/events"): Rule(OP),
    ("GET", DASH + "/plan"): Rule(HO_OP),
}
SHORT = {p for _, p in PER_BUILDING}


def app_routes(app: Any) -> list[tuple[str, str]]:
    """(method, path) of every route the app serves, mounts as (GET, prefix)."""
    out: set[tuple[str, str]] = set()
    for route in iter_route_contexts(app.routes):
        assert route.path is not None
        if isinstance(route.original_route, Mount):
            out.add(("GET", route.path))
            continue
        for method in route.methods or ():
            if method != "HEAD":  # Starlette adds HEAD to every GET
                out.add((method, route.path))
    return sorted(out)


def _routes_of_a_fresh_app() -> list[tuple[str, str]]:
    app = create_app(Settings(database_url="sqlite://"))
    try:
        return app_routes(app)
    finally:
        app.state.engine.dispose()


ROUTES = _routes_of_a_fresh_app()


def expected(rule: Rule, kind: str, *, other: bool) -> int:
    if rule.roles == PUBLIC:
        return rule.ok
    if kind == "none":
        return 401
    role = "operator" if kind.startswith("operator") else kind
    scoped = kind != "operator"
    if role not in rule.roles or (rule.global_only and scoped) or (other and scoped):
        return 403
    return rule.ok


class Env:
    """An app whose database holds house-1 (with θ) and, unless ``single``, "other"."""

    def __init__(self, url: str, *, single: bool) -> None:
        self.url = url
        self.single = single
        self.app = create_app(Settings(database_url=url))
        self.client = TestClient(self.app, follow_redirects=False)
        self.tokens: dict[str, str] = {}
        with self.app.state.sessionmaker() as s:
            self.tokens["operator"] = create_key(s, role="operator")[1]
            s.commit()
        op = auth(self.tokens["operator"])
        for bid in ("house-1",) if single else ("house-1", "other"):
            body = {**BUILDING, "id": bid, "theta_state": THETA}
            assert self.client.post("/v1/buildings", json=body, headers=op).status_code == 201
        with self.app.state.sessionmaker() as s:
            for kind, role in (("gateway", "gateway"), ("homeowner", "homeowner"),
                               ("operator-for-building", "operator")):  # fmt: skip
                self.tokens[kind] = create_key(s, role=role, building_id="house-1")[1]
            s.commit()

    def reset(self) -> None:
        """Drop the buildings the creating cells added."""
        keep = "('house-1')" if self.single else "('house-1', 'other')"
        with self.app.state.sessionmaker() as s:
            s.execute(text(f"DELETE FROM buildings WHERE id NOT IN {keep}"))
            s.commit()

    def call(self, method: str, url: str, body: Any, kind: str) -> Any:
        token = self.tokens.get(kind)
        headers = auth(token) if token else {}
        return self.client.request(method, url, json=body, headers=headers)

    def close(self) -> None:
        self.client.close()
        self.app.state.engine.dispose()


@pytest.fixture(scope="module", params=BACKENDS)
def env(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    """Two buildings (the long paths); reused by every cell of a back-end."""
    e = Env(fresh_db_url(request, tmp_path_factory.mktemp("roles"), "two"), single=False)
    yield e
    e.close()


def test_every_route_is_in_the_matrix(env: Env) -> None:
    served = set(app_routes(env.app))
    assert served == set(ROUTES)
    missing = sorted(served - set(RULES))
    assert not missing, f"routes without a role rule in RULES: {missing}"
    stale = sorted(set(RULES) - served)
    assert not stale, f"rules for routes the app no longer serves: {stale}"


def _cell_ids() -> list[Any]:
    cells = []
    for method, path in ROUTES:
        targets = ("own", "other") if "{building_id}" in path else ("own",)
        for target in targets:
            for kind in KINDS:
                cells.append(pytest.param(method, path, target, kind,
                                          id=f"{method} {path} {target} {kind}"))  # fmt: skip
    return cells


def _check(env: Env, method: str, path: str, target: str, kind: str) -> None:
    rule = RULES.get((method, path))
    assert rule is not None, f"{method} {path} has no entry in RULES"
    bid = "house-1" if target == "own" else "other"
    url = rule.url or path.replace("{building_id}", bid)
    for name, value in (rule.prepare(env, bid) if rule.prepare else {}).items():
        url = url.replace(f"{{{name}}}", value)
    response = env.call(method, url, rule.body() if rule.body else None, kind)
    want = expected(rule, kind, other=target == "other")
    assert response.status_code == want, (kind, url, response.text[:300])
    if want in (401, 403):
        assert response.headers["content-type"].startswith("application/problem+json")
        assert response.json()["status"] == want
    if want == 401:
        assert response.headers["www-authenticate"].startswith("Bearer")


@pytest.mark.parametrize(("method", "path", "target", "kind"), _cell_ids())
def test_cell(env: Env, method: str, path: str, target: str, kind: str) -> None:
    if path in SHORT:
        # Short paths serve a daemon with exactly one building: here (two) they answer
        # 404 to every key that got through authentication and the role check.
        rule = RULES[(method, path)]
        url = path.replace("{away_id}", "1")  # never reached: 404 before any look-up
        response = env.call(method, url, rule.body() if rule.body else None, kind)
        want = expected(rule, kind, other=False)
        assert response.status_code == (404 if want == rule.ok else want), response.text
        return
    _check(env, method, path, target, kind)
    env.reset()


@pytest.fixture(scope="module", params=BACKENDS)
def single_env(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Env]:
    e = Env(fresh_db_url(request, tmp_path_factory.mktemp("roles1"), "one"), single=True)
    yield e
    e.close()


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(("method", "path"), sorted(PER_BUILDING))
def test_short_path_cell(single_env: Env, method: str, path: str, kind: str) -> None:
    _check(single_env, method, path, "own", kind)
    single_env.reset()


def test_scoped_operator_sees_only_its_building(env: Env) -> None:
    scoped = auth(env.tokens["operator-for-building"])
    listed = env.client.get("/v1/buildings", headers=scoped).json()
    assert [b["id"] for b in listed] == ["house-1"]
    fleet = env.client.get("/v1/dashboard/fleet", headers=scoped).json()
    assert [b["id"] for b in fleet["buildings"]] == ["house-1"]
    everyone = env.client.get("/v1/buildings", headers=auth(env.tokens["operator"])).json()
    assert {b["id"] for b in everyone} >= {"house-1", "other"}


def test_revoked_keys_stop_working_at_once(env: Env) -> None:
    """A revoked key is refused on its very next request, on every route it could use."""
    with env.app.state.sessionmaker() as s:
        fresh = {
            "gateway": create_key(s, role="gateway", building_id="house-1"),
            "homeowner": create_key(s, role="homeowner", building_id="house-1"),
            "operator": create_key(s, role="operator"),
            "operator-for-building": create_key(s, role="operator", building_id="house-1"),
        }
        s.commit()
    cells = [
        (m, p.replace("{building_id}", "house-1").replace("{away_id}", "1"), r)
        for (m, p), r in RULES.items()
        if r.roles != PUBLIC and p not in SHORT
    ]
    for kind, (row, token) in fresh.items():
        allowed = [(m, url, r) for m, url, r in cells if expected(r, kind, other=False) == r.ok]
        method, url, rule = allowed[0]
        headers = auth(token)
        ok = env.client.request(method, url, json=rule.body() if rule.body else None,
                                headers=headers)  # fmt: skip
        assert ok.status_code == rule.ok, ok.text
        with env.app.state.sessionmaker() as s:
            revoke_key(s, key_id=row.id)
            s.commit()
        for method, url, rule in allowed:
            response = env.client.request(
                method, url, json=rule.body() if rule.body else None, headers=headers
            )
            assert response.status_code == 401, (kind, method, url)
            assert "revoked" in response.json()["detail"]
        env.reset()


def _all_text(engine: Engine) -> str:
    """Every value of every row of every table, as text."""
    out = []
    with engine.connect() as conn:
        for table in Base.metadata.sorted_tables:
            for row in conn.execute(table.select()):
                out.append(" ".join(str(v) for v in row))
    return "\n".join(out)


def test_keys_are_stored_only_as_hashes(env: Env) -> None:
    with env.app.state.sessionmaker() as s:
        row, token = create_key(s, role="gateway", building_id="house-1", label="hash check")
        s.commit()
        stored = s.get(ApiKey, row.id)
        assert stored is not None
        assert stored.key_hash == hashlib.sha256(token.encode()).hexdigest()
    secret = token.split("_", 2)[2]
    assert len(secret) >= 40  # 32 random bytes, URL-safe
    dump = _all_text(env.app.state.engine)
    assert row.id in dump and secret not in dump and token not in dump
    if env.url.startswith("sqlite:///"):
        # Not in the database file either (nor its write-ahead log), in any encoding.
        path = Path(env.url.removeprefix("sqlite:///"))
        for f in (path, path.with_name(path.name + "-wal")):
            if f.exists():
                assert secret.encode() not in f.read_bytes()


def test_keys_are_compared_in_constant_time(env: Env, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every verification, also of unknown ids, goes through hmac.compare_digest on two
    SHA-256 hex digests; the stored hash is never compared with ``==``."""
    calls: list[tuple[str, str]] = []
    real = keys_repo.hmac.compare_digest

    def recording(a: Any, b: Any) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(keys_repo.hmac, "compare_digest", recording)
    with env.app.state.sessionmaker() as s:
        row, token = create_key(s, role="homeowner", building_id="house-1")
        s.commit()
        key_id, secret = token.split("_", 2)[1:]
        assert verify_key(s, token=token) is not None
        assert verify_key(s, token=f"bldg_{key_id}_{secret[:-1]}x") is None  # wrong secret
        assert verify_key(s, token=f"bldg_ffffffffffff_{secret}") is None  # unknown id
        revoke_key(s, key_id=row.id)
        s.commit()
        assert verify_key(s, token=token) is None  # revoked: still compared first
    assert len(calls) == 4
    assert all(len(a) == len(b) == 64 for a, b in calls)
    source = inspect.getsource(keys_repo.verify_key)
    assert "compare_digest" in source and "key_hash ==" not in source
    assert "== _hash" not in source
    # Through the API, too: a request with a key is verified the same way.
    calls.clear()
    env.client.get("/v1/buildings/house-1/action", headers=auth(env.tokens["gateway"]))
    assert len(calls) == 1
