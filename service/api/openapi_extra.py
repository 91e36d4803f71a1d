"""What the generated OpenAPI document adds to FastAPI's: a bearer security scheme and
links between operations.

* ``components.securitySchemes.bearer`` (HTTP bearer, the API key) applies to every
  operation except the unauthenticated ``/healthz`` and ``/readyz``; Swagger UI's
  Authorize button sends it, so "Try it out" works.
* Links (OpenAPI 3 ``links``) name where an id a response returns is used: the
  building ``POST /v1/buildings`` created (``$response.body#/id``) to every operation
  under ``/v1/buildings/{building_id}``, and an away period ``POST …/away`` added to its
  ``DELETE …/away/{away_id}``. A stateful test (Schemathesis) follows them, so its
  requests reach the operations behind a real building id.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI

SCHEME = "bearer"
PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})
_BUILDINGS = "/v1/buildings"
_SCOPED = "/v1/buildings/{building_id}"


def _link_name(method: str, path: str) -> str:
    tail = path[len(_SCOPED) :].strip("/").replace("/", "_").replace("{", "").replace("}", "")
    return f"{method}_{tail or 'building'}"


def add_security(schema: dict[str, Any]) -> None:
    """The bearer scheme, on every operation but the public ones."""
    components = schema.setdefault("components", {})
    components.setdefault("securitySchemes", {})[SCHEME] = {
        "type": "http",
        "scheme": "bearer",
        "description": "An API key from `bldgctl keys create`: Authorization: Bearer bldg_…",
    }
    for path, operations in schema.get("paths", {}).items():
        for operation in operations.values():
            operation["security"] = [] if path in PUBLIC_PATHS else [{SCHEME: []}]


def add_links(schema: dict[str, Any]) -> None:
    """Links from the operations that create a resource to those that use its id."""
    paths: dict[str, Any] = schema.get("paths", {})
    created = paths.get(_BUILDINGS, {}).get("post", {}).get("responses", {}).get("201")
    if created is not None:
        links = created.setdefault("links", {})
        for path, operations in paths.items():
            if not path.startswith(_SCOPED) or "{away_id}" in path:
                continue
            for method, operation in operations.items():
                links[_link_name(method, path)] = {
                    "operationId": operation["operationId"],
                    "parameters": {"building_id": "$response.body#/id"},
                }
    for prefix, params in ((_SCOPED, {"building_id": "$request.path.building_id"}), ("", {})):
        away = paths.get(f"{prefix}/away", {}).get("post", {}).get("responses", {}).get("201")
        delete = paths.get(f"{prefix}/away/{{away_id}}", {}).get("delete")
        if away is not None and delete is not None:
            away.setdefault("links", {})["delete_away"] = {
                "operationId": delete["operationId"],
                "parameters": {**params, "away_id": "$response.body#/id"},
            }


def install_openapi_extras(app: FastAPI) -> None:
    """Extend ``app.openapi()`` with :func:`add_security` and :func:`add_links`."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        schema = generate()  # FastAPI caches it: the additions are made once, on it
        if "securitySchemes" not in schema.get("components", {}):
            add_security(schema)
            add_links(schema)
        return schema

    app.openapi = openapi  # type: ignore[method-assign]  # the documented way to extend it
