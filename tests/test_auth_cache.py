"""Cached API-key checks: revocation in this process at once, elsewhere within the TTL;
wrong secrets refused; refusals bounded in memory."""

from __future__ import annotations

import secrets
import time
from typing import Any

import pytest
from fastapi import FastAPI
from sqlalchemy import update
from starlette.testclient import TestClient

from service.api.auth import Principal, verify_in_database
from service.api.auth_cache import UNKNOWN, PrincipalCache
from service.db.models import ApiKey
from service.repo.keys import create_key, key_hash, revoke_key
from tests.helpers.api import auth

URL = "/v1/buildings/house-1/action"


class FakeMonotonic:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def mono(app: FastAPI) -> FakeMonotonic:
    m = FakeMonotonic()
    cache = PrincipalCache(ttl_s=10.0, max_refused=8, monotonic=m)
    cache.revalidate = lambda token: verify_in_database(app.state.sessionmaker, token)
    cache.listen()
    app.state.principal_cache = cache
    return m


@pytest.fixture
def gw(app: FastAPI, building: dict[str, Any], mono: FakeMonotonic) -> tuple[str, str]:
    with app.state.sessionmaker() as s:
        row, token = create_key(s, role="gateway", building_id="house-1")
        s.commit()
    return row.id, token


def test_revoked_in_this_process_is_refused_at_once(
    client: TestClient, app: FastAPI, gw: tuple[str, str]
) -> None:
    key_id, token = gw
    assert client.get(URL, headers=auth(token)).status_code == 200
    assert app.state.principal_cache.sizes()[0] >= 1  # cached
    with app.state.sessionmaker() as s:
        revoke_key(s, key_id=key_id)
        s.commit()
    r = client.get(URL, headers=auth(token))
    assert r.status_code == 401 and r.json()["detail"] == "unknown or revoked API key"
    # Sync routes share the cache and refuse it too.
    assert client.get("/v1/buildings/house-1/hold", headers=auth(token)).status_code == 401


def test_revocation_not_committed_changes_nothing(
    client: TestClient, app: FastAPI, gw: tuple[str, str]
) -> None:
    key_id, token = gw
    assert client.get(URL, headers=auth(token)).status_code == 200
    with app.state.sessionmaker() as s:
        revoke_key(s, key_id=key_id)
        s.rollback()
    assert client.get(URL, headers=auth(token)).status_code == 200


def test_revoked_by_another_process_is_refused_within_the_ttl(
    client: TestClient, app: FastAPI, gw: tuple[str, str], mono: FakeMonotonic
) -> None:
    key_id, token = gw
    assert client.get(URL, headers=auth(token)).status_code == 200
    # `bldgctl keys revoke` in another process: the same row change, no notice here.
    with app.state.engine.begin() as conn:
        conn.execute(update(ApiKey).where(ApiKey.id == key_id).values(revoked_ts=1))
    mono.t += 9.9
    assert client.get(URL, headers=auth(token)).status_code == 200
    mono.t += 0.2
    assert client.get(URL, headers=auth(token)).status_code == 401


def test_a_cached_id_with_a_wrong_secret_is_refused(
    client: TestClient, app: FastAPI, gw: tuple[str, str]
) -> None:
    key_id, token = gw
    assert client.get(URL, headers=auth(token)).status_code == 200
    forged = f"bldg_{key_id}_{secrets.token_urlsafe(32)}"
    r = client.get(URL, headers=auth(forged))
    assert r.status_code == 401 and "invalid_token" in r.headers["www-authenticate"]
    assert client.get(URL, headers=auth(token)).status_code == 200


def test_made_up_keys_cannot_grow_memory(
    client: TestClient, app: FastAPI, gw: tuple[str, str]
) -> None:
    for _ in range(30):
        made_up = f"bldg_{secrets.token_hex(6)}_{secrets.token_urlsafe(32)}"
        assert client.get(URL, headers=auth(made_up)).status_code == 401
    known, refused = app.state.principal_cache.sizes()
    assert refused == 8 and known <= 2


def test_creating_a_key_here_forgets_the_refusals(
    client: TestClient, app: FastAPI, gw: tuple[str, str]
) -> None:
    cache: PrincipalCache = app.state.principal_cache
    made_up = f"bldg_{secrets.token_hex(6)}_{secrets.token_urlsafe(32)}"
    assert client.get(URL, headers=auth(made_up)).status_code == 401
    assert cache.lookup(made_up) is None and cache.sizes()[1] == 1  # remembered
    with app.state.sessionmaker() as s:
        _, token = create_key(s, role="homeowner", building_id="house-1")
        assert cache.sizes()[1] == 1  # not before the commit
        s.commit()
    assert cache.sizes()[1] == 0 and cache.lookup(made_up) is UNKNOWN
    assert client.get(URL, headers=auth(token)).status_code == 200


def test_store_after_a_change_is_dropped_and_ttl_zero_caches_nothing() -> None:
    p = Principal(key_id="0123456789ab", role="gateway", building_id="b")
    token = "bldg_0123456789ab_secret"
    cache = PrincipalCache(ttl_s=10)
    generation = cache.generation()
    cache.keys_changed(frozenset({"0123456789ab"}))  # revoked while it was being read
    cache.store(token, p, key_hash(token), generation)
    assert cache.lookup(token) is UNKNOWN
    cache.store(token, p, key_hash(token), cache.generation())
    assert cache.lookup(token) == p
    off = PrincipalCache(ttl_s=0)
    off.store(token, p, key_hash(token), off.generation())
    assert off.lookup(token) is UNKNOWN and off.sizes() == (0, 0)
    assert cache.lookup("not-a-key") is None


def _settled(cache: PrincipalCache) -> None:
    for _ in range(500):
        if not len(cache.refreshes):
            return
        time.sleep(0.002)
    raise AssertionError("the background re-check did not finish")


def test_a_key_used_late_in_its_life_is_rechecked_ahead_of_expiry(
    client: TestClient, app: FastAPI, gw: tuple[str, str], mono: FakeMonotonic
) -> None:
    """Refresh-ahead: a busy key never expires under load, and a revocation by another
    process is seen by the background re-check, still within the TTL."""
    key_id, token = gw
    cache: PrincipalCache = app.state.principal_cache
    assert client.get(URL, headers=auth(token)).status_code == 200
    mono.t += 8.0  # past 3/4 of the 10 s TTL: served, and checked again meanwhile
    assert client.get(URL, headers=auth(token)).status_code == 200
    _settled(cache)
    assert cache.refreshes.started == 1
    mono.t += 8.0  # past the first entry's expiry: the re-checked one is still fresh
    started = cache.refreshes.started
    assert isinstance(cache.lookup(token), Principal)
    assert cache.refreshes.started == started  # no event loop in this thread: none
    with app.state.engine.begin() as conn:  # revoked by another process
        conn.execute(update(ApiKey).where(ApiKey.id == key_id).values(revoked_ts=1))
    assert client.get(URL, headers=auth(token)).status_code == 200  # starts the re-check
    _settled(cache)
    r = client.get(URL, headers=auth(token))
    assert r.status_code == 401 and r.json()["detail"] == "unknown or revoked API key"
    assert cache.lookup(token) is None  # its entry is gone: refused from memory
