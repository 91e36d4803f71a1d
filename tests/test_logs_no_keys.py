"""No API key, secret or Authorization header value ever reaches a log.

In-process: every logger at DEBUG (caplog) while keys of each role are used, refused,
revoked, malformed, and sent where they do not belong. Real server: ``bldgctl serve`` at
debug level with uvicorn's access log, and the same traffic; its whole output is
searched. The public key id is logged (it is how operators trace a refusal), so the
tests also check that the logs were captured at all.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import suppress
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.keys import create_key, revoke_key
from tests.helpers.api import BUILDING, auth

BLDGCTL = "from service.cli.main import main; main()"


def _sample_body() -> dict[str, Any]:
    ts = datetime.fromtimestamp((int(time.time()) // HOUR_S - 1) * HOUR_S, UTC).isoformat()
    return {"samples": [{"ts": ts, "t_in_c": 20.0, "t_out_c": 1.0, "q_sol_wm2": 0.0,
                         "p_hp_kw": 1.0, "p_bh_kw": 0.0}]}  # fmt: skip


def traffic(request: Callable[..., Any], tokens: dict[str, str], revoked: str) -> list[str]:
    """Use, misuse and leak-bait every kind of key; the secrets that must never be logged."""
    op, gw, home = tokens["operator"], tokens["gateway"], tokens["homeowner"]
    b = "/v1/buildings/house-1"
    request("GET", f"{b}/action", headers=auth(gw))
    request("POST", f"{b}/telemetry", json=_sample_body(), headers=auth(gw))
    request("PUT", f"{b}/discomfort-price", json={"w_c_usd_per_degc_h": 0.4}, headers=auth(home))
    request("GET", f"{b}/params", headers=auth(home))  # 403: wrong role
    request("GET", "/v1/buildings/other/action", headers=auth(gw))  # 403: other building
    request("GET", f"{b}/action", headers=auth(revoked))  # 401: revoked
    wrong = gw[:-4] + "abcd"
    request("GET", f"{b}/action", headers=auth(wrong))  # 401: wrong secret
    malformed = "bldg_NOT-A-HEX-ID_" + gw.split("_", 2)[2]
    request("GET", f"{b}/action", headers=auth(malformed))
    request("GET", f"{b}/action", headers={"Authorization": f"Basic {op}"})  # wrong scheme
    request("GET", f"{b}/action", headers={"Authorization": op})  # no scheme at all
    request("GET", f"{b}/telemetry", headers=auth(op))
    bad_json = {**auth(gw), "content-type": "application/json"}
    request("POST", f"{b}/telemetry", content="{oops", headers=bad_json)
    # A key where it does not belong: in the URL and in a body. It is never accepted
    # there, and neither the access log nor the app may repeat it.
    request("GET", f"{b}/action", params={"api_key": home})
    request("GET", f"/action?key={gw}", headers=auth(gw))
    request("PUT", f"{b}/discomfort-price", json={"w_c_usd_per_degc_h": op}, headers=auth(op))
    secrets = [t for t in (op, gw, home, revoked, wrong, malformed)]
    return secrets + [t.split("_", 2)[2] for t in secrets]


def assert_clean(text: str, secrets: list[str]) -> None:
    for secret in secrets:
        assert secret not in text, f"a key reached the log: …{secret[-6:]}"
    # Nor any bearer credential or Authorization header, in any spelling.
    assert not re.search(r"(?i)authorization\s*[:=]", text)
    assert not re.search(r"(?i)bearer\s+bldg_", text)
    assert not re.search(r"bldg_[0-9a-f]{12}_[A-Za-z0-9_-]{8,}", text)


@pytest.fixture
def tokens(app: FastAPI, building: dict[str, Any], operator_key: str) -> dict[str, str]:
    out = {"operator": operator_key}
    with app.state.sessionmaker() as s:
        out["gateway"] = create_key(s, role="gateway", building_id="house-1")[1]
        out["homeowner"] = create_key(s, role="homeowner", building_id="house-1")[1]
        s.commit()
    return out


def test_no_key_in_app_logs_at_debug(
    client: TestClient, app: FastAPI, tokens: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    client.post("/v1/buildings", json={**BUILDING, "id": "other"}, headers=auth(tokens["operator"]))
    with app.state.sessionmaker() as s:
        row, revoked = create_key(s, role="gateway", building_id="house-1")
        revoke_key(s, key_id=row.id)
        s.commit()
    caplog.set_level(logging.DEBUG)  # the root logger: every library's records too
    secrets = traffic(client.request, tokens, revoked)
    # httpx logs the test client's own requests: that is the caller's log, not ours.
    server = [r for r in caplog.records if not r.name.startswith(("httpx", "httpcore"))]
    text = "\n".join(f"{r.name} {r.getMessage()} {r.args}" for r in server)
    assert row.id in text  # the refusal of the revoked key is logged, by its public id
    assert "<malformed>" in text
    assert_clean(text, secrets)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_no_key_in_a_real_servers_output_at_debug(tmp_path: Path) -> None:
    db = tmp_path / "logs.db"
    engine = make_engine(f"sqlite:///{db}")
    upgrade(engine)
    with make_sessionmaker(engine)() as s:
        for bid in ("house-1", "other"):
            create_building(s, building_id=bid, name=bid, timezone="Europe/Berlin",
                            p_hp_max_kw=3.0, p_bh_max_kw=6.0)  # fmt: skip
        tokens = {
            "operator": create_key(s, role="operator")[1],
            "gateway": create_key(s, role="gateway", building_id="house-1")[1],
            "homeowner": create_key(s, role="homeowner", building_id="house-1")[1],
        }
        row, revoked = create_key(s, role="gateway", building_id="house-1")
        revoke_key(s, key_id=row.id)
        s.commit()
    engine.dispose()
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("BLDGCTL_")}
    env.update(BLDGCTL_DATABASE_URL=f"sqlite:///{db}", BLDGCTL_LOG_LEVEL="debug",
               BLDGCTL_CYCLE_SCHEDULER_ENABLED="false")  # fmt: skip
    log_path = tmp_path / "server.log"
    with log_path.open("w") as log:
        server = subprocess.Popen(
            [sys.executable, "-c", BLDGCTL, "serve", "--host", "127.0.0.1", "--port", str(port)],
            cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 60
            while True:
                assert server.poll() is None, log_path.read_text()
                # Refused connections mean the server is still starting: poll again.
                with suppress(httpx.TransportError):
                    if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                        break
                assert time.monotonic() < deadline, "server did not start"
                time.sleep(0.2)
            with httpx.Client(base_url=base, timeout=10) as http:
                secrets = traffic(http.request, tokens, revoked)
        finally:
            server.terminate()
            server.wait(timeout=30)
    text = log_path.read_text()
    assert "GET /v1/buildings/house-1/action" in text  # uvicorn's access log is in it
    assert row.id in text
    assert_clean(text, secrets)


def test_redaction_keeps_the_public_id_and_other_text() -> None:
    from service.api.logs import redact

    key = "bldg_0123456789ab_" + "A" * 20 + "-_x" * 8
    assert redact(f'"GET /action?api_key={key}&x=1 HTTP/1.1" 404') == (
        '"GET /action?api_key=bldg_0123456789ab_[redacted]&x=1 HTTP/1.1" 404'
    )
    assert redact("header Authorization: Bearer whatever.token") == (
        "header Authorization: Bearer [redacted]"
    )
    # Building ids that merely start like a key are not secrets.
    assert redact("cycle of bldg_house_1 at 10:00") == "cycle of bldg_house_1 at 10:00"
