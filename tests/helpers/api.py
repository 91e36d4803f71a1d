"""Helpers of the API tests: the test client, bearer headers and a building body."""

from __future__ import annotations

import warnings
from typing import Any

with warnings.catch_warnings():
    # Starlette 1.x prefers httpx2 for its test client; httpx (a dev dependency) still works.
    from starlette.exceptions import StarletteDeprecationWarning

    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from starlette.testclient import TestClient

__all__ = ["BUILDING", "TestClient", "auth"]


def auth(token: str) -> dict[str, str]:
    """The ``Authorization`` header of an API key."""
    return {"Authorization": f"Bearer {token}"}


BUILDING: dict[str, Any] = {
    "id": "house-1",
    "name": "Test house",
    "timezone": "Europe/Berlin",
    "p_hp_max_kw": 3.0,
    "p_bh_max_kw": 6.0,
}
