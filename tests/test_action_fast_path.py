"""The /action fast path answers exactly as the app does, and only when it can.

Each request is sent to two apps on one database, one with the fast path and one
without; status, headers and body must be the same, errors included.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi import FastAPI

from service.api.app import create_app
from service.api.fast_action import ActionFastPath
from service.core.settings import ActionSettings, Settings
from service.repo.keys import create_key
from tests.helpers.api import BUILDING, TestClient, auth

URL = "/v1/buildings/house-1/action"


@pytest.fixture
def pair(db_url: str) -> Iterator[tuple[TestClient, TestClient, FastAPI]]:
    fast = create_app(Settings(database_url=db_url))
    slow = create_app(Settings(database_url=db_url, action=ActionSettings(fast_path=False)))
    with TestClient(fast) as f, TestClient(slow) as s:
        yield f, s, fast
    fast.state.engine.dispose()
    slow.state.engine.dispose()


def _key(app: FastAPI, role: str, building_id: str | None) -> dict[str, str]:
    with app.state.sessionmaker() as s:
        _, token = create_key(s, role=role, building_id=building_id)
        s.commit()
    return auth(token)


def _same(f: TestClient, s: TestClient, path: str, headers: dict[str, str], **kw: Any) -> int:
    a, b = f.get(path, headers=headers, **kw), s.get(path, headers=headers, **kw)
    ha = {k: v for k, v in a.headers.items() if k != "date"}
    hb = {k: v for k, v in b.headers.items() if k != "date"}
    assert (a.status_code, ha, a.content) == (b.status_code, hb, b.content), path
    return a.status_code


def _fast_answers(app: FastAPI) -> float:
    value = app.state.metrics.registry.get_sample_value("bldgctl_action_fast_answers_total")
    return float(value or 0.0)


def _fast_hits(app: FastAPI) -> float:
    samples = app.state.metrics.requests.collect()[0].samples
    return sum(
        x.value for x in samples
        if x.labels.get("route") == "/v1/buildings/{building_id}/action"
        and x.name.endswith("_total")
    )  # fmt: skip


def test_same_answers_with_and_without_the_fast_path(
    pair: tuple[TestClient, TestClient, FastAPI],
) -> None:
    f, s, app = pair
    op = _key(app, "operator", None)
    assert f.post("/v1/buildings", json=BUILDING, headers=op).status_code == 201
    gw = _key(app, "gateway", "house-1")
    other = _key(app, "homeowner", "house-1")
    assert _same(f, s, URL, gw) == 200  # the first fills the caches (through the app)
    assert _same(f, s, "/action", gw) == 200
    fast_before = _fast_answers(app)
    for _ in range(3):
        assert _same(f, s, URL, gw) == 200  # from memory now
        assert _same(f, s, "/action", gw) == 200
    assert _fast_answers(app) == fast_before + 6
    etag = f.get(URL, headers=gw).headers["etag"]
    assert _same(f, s, URL, {**gw, "If-None-Match": etag}) == 304
    assert _same(f, s, URL, {**gw, "If-None-Match": f'"x", W/{etag}'}) == 304
    assert _same(f, s, URL, {**gw, "If-None-Match": '"x"'}) == 200
    assert _same(f, s, URL, other) == 200
    # Whatever the fast path cannot decide passes to the app: same errors, same order.
    forged = {"Authorization": gw["Authorization"][:-4] + "AAAA"}
    assert _same(f, s, URL, forged) == 401
    assert _same(f, s, URL, {"Authorization": "Basic abc"}) == 401
    assert _same(f, s, URL, {}) == 401
    assert _same(f, s, "/v1/buildings/house-2/action", gw) == 403
    assert _same(f, s, "/v1/buildings/nope/action", op) == 404
    assert _same(f, s, "/v1/buildings/bad%0A/action", op) == 422
    assert _same(f, s, URL, gw, params={"at": "2024-01-15T05:30:00"}) == 422
    assert _same(f, s, URL, gw, params={"at": "2024-01-15T05:30:00Z"}) == 200


def test_fast_answers_are_counted_under_the_route(
    pair: tuple[TestClient, TestClient, FastAPI],
) -> None:
    f, _, app = pair
    op = _key(app, "operator", None)
    assert f.post("/v1/buildings", json=BUILDING, headers=op).status_code == 201
    gw = _key(app, "gateway", "house-1")
    before = _fast_hits(app)
    for _ in range(5):
        assert f.get(URL, headers=gw).status_code == 200
    assert _fast_hits(app) == before + 5
    assert app.state.action_cache.hits >= 4  # answered from memory


def test_other_methods_and_query_strings_go_to_the_app() -> None:
    class State:  # the fast path reads only these, and none before these checks
        action_cache = principal_cache = settings = clock = metrics = None

    fast = ActionFastPath(state=State())  # type: ignore[arg-type]
    sent: list[Any] = []

    async def send(message: Any) -> None:
        sent.append(message)

    async def go(path: str, method: str = "GET", query: bytes = b"", kind: str = "http") -> bool:
        scope = {"type": kind, "method": method, "path": path, "query_string": query,
                 "headers": []}  # fmt: skip
        return await fast.answer(scope, None, send)  # type: ignore[arg-type]

    assert not asyncio.run(go("/v1/buildings/a/action", method="POST"))
    assert not asyncio.run(go("/v1/buildings/a/action", query=b"at=x"))
    assert not asyncio.run(go("/v1/buildings/a/action", kind="websocket"))
    assert sent == []


def test_fast_answers_skip_fastapi(pair: tuple[TestClient, TestClient, FastAPI]) -> None:
    """A fast answer never reaches FastAPI's own __call__ (routing, middleware, telemetry)."""
    f, _, app = pair
    op = _key(app, "operator", None)
    assert f.post("/v1/buildings", json=BUILDING, headers=op).status_code == 201
    gw = _key(app, "gateway", "house-1")
    assert f.get(URL, headers=gw).status_code == 200  # fills the caches through the app
    reached: list[str] = []
    stack = app.middleware_stack
    assert stack is not None

    async def spy(scope: Any, receive: Any, send: Any) -> None:
        reached.append(scope["path"])
        await stack(scope, receive, send)

    app.middleware_stack = spy
    assert f.get(URL, headers=gw).status_code == 200
    assert reached == []
    assert f.get(URL, headers=gw, params={"at": "2024-01-15T05:30:00Z"}).status_code == 200
    assert reached == [URL]


def test_a_failing_fast_path_leaves_the_answer_to_the_app(
    pair: tuple[TestClient, TestClient, FastAPI], monkeypatch: pytest.MonkeyPatch
) -> None:
    """An exception inside the fast path is logged and the app answers as without it."""
    f, s, app = pair
    op = _key(app, "operator", None)
    assert f.post("/v1/buildings", json=BUILDING, headers=op).status_code == 201
    gw = _key(app, "gateway", "house-1")
    assert f.get(URL, headers=gw).status_code == 200  # fills the caches through the app
    fast = app.fast_path  # type: ignore[attr-defined]
    assert fast is not None

    def broken(*_: Any) -> None:
        raise RuntimeError("injected fast-path bug")

    monkeypatch.setattr(fast, "_principal", broken)
    assert _same(f, s, URL, gw) == 200
