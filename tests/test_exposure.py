"""Exposure (issue #18, item 6): ``/docs`` from installed assets with the bearer scheme,
key redaction on the handlers (child loggers included), and TLS in front of the API in
the compose deployment. ``/metrics`` needing an operator key is in test_api_health.py,
relative ``next``/``Link`` URLs in test_api_bounded.py.
"""

from __future__ import annotations

import io
import logging
import re
from pathlib import Path
from typing import Any

import yaml
from starlette.testclient import TestClient

from service.api.logs import REDACTED, install_redaction

ROOT = Path(__file__).resolve().parents[1]
KEY = "bldg_0123456789ab_" + "S" * 43


def test_docs_page_uses_only_this_origin(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    html = page.text
    assert "cdn" not in html.lower() and "https://" not in html and "http://" not in html
    assert "'self'" in page.headers["content-security-policy"]
    assets = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert {"/docs/static/swagger-ui-bundle.js", "/docs/static/swagger-ui.css"} <= set(assets)
    for url in assets:
        r = client.get(url)
        assert r.status_code == 200 and len(r.content) > 100, url
    assert client.get("/redoc").status_code == 404  # ReDoc would load from a CDN


def test_openapi_declares_the_bearer_scheme(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["bearer"] == {
        "type": "http",
        "scheme": "bearer",
        "description": spec["components"]["securitySchemes"]["bearer"]["description"],
    }
    ops = {(m, p): o for p, item in spec["paths"].items() for m, o in item.items()}
    assert ops[("get", "/readyz")]["security"] == [] and ops[("get", "/healthz")]["security"] == []
    assert ops[("get", "/v1/buildings/{building_id}/action")]["security"] == [{"bearer": []}]
    assert ops[("get", "/metrics")]["security"] == [{"bearer": []}]


def test_records_of_child_loggers_are_redacted_by_the_handlers() -> None:
    out = io.StringIO()
    handler = logging.StreamHandler(out)  # as uvicorn's log config puts on a logger
    parent = logging.getLogger("bldgctl")
    parent.addHandler(handler)
    level = parent.level
    parent.setLevel(logging.INFO)
    try:
        install_redaction()
        for name in ("bldgctl.cycle", "bldgctl.auth", "bldgctl.api.anything"):
            logging.getLogger(name).warning("a key %s, header %s", KEY, "Bearer s3cr3t-token")
    finally:
        parent.removeHandler(handler)
        parent.setLevel(level)
    text = out.getvalue()
    assert text.count(REDACTED) == 6, text
    assert "S" * 20 not in text and "s3cr3t" not in text


def test_compose_puts_caddy_with_tls_in_front_of_the_api() -> None:
    compose: dict[str, Any] = yaml.safe_load((ROOT / "deploy/compose.yaml").read_text())
    services = compose["services"]
    proxy = services["proxy"]
    assert proxy["image"].startswith("caddy:")
    assert any(str(p).endswith(":443") for p in proxy["ports"])
    assert "ports" not in services["api"]  # the API is reached through the proxy only
    caddyfile = (ROOT / "deploy/Caddyfile").read_text()
    assert "reverse_proxy" in caddyfile and "name api" in caddyfile and "port 8080" in caddyfile
    assert "http://" not in caddyfile.split("reverse_proxy")[0]  # TLS on the site address
