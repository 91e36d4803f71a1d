"""Errors as ``application/problem+json`` (RFC 9457), for every error the API returns.

A problem has ``type``, ``title``, ``status``, ``detail`` and, for invalid input, an
``errors`` list naming each field: ``{"field": "samples[3].t_in_c", "rule": "..."}``.
FastAPI's own validation errors and HTTP errors are converted to the same form.
"""

from __future__ import annotations

from collections.abc import Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.core.errors import ConflictError, FieldError, InvalidError, NotFoundError

MEDIA_TYPE = "application/problem+json"
TYPE_BASE = "urn:bldgctl:problem:"
MAX_LISTED_ERRORS = 100
#: JSON schema of a problem document: ``#/components/schemas/Problem`` of the OpenAPI.
PROBLEM_SCHEMA: dict[str, Any] = {
    "title": "Problem",
    "type": "object",
    "required": ["type", "title", "status", "detail"],
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer", "minimum": 400, "maximum": 599},
        "detail": {"type": "string"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["field", "rule"],
                "properties": {"field": {"type": "string"}, "rule": {"type": "string"}},
            },
        },
        "errors_total": {"type": "integer"},
    },
}


PROBLEM_REF = "#/components/schemas/Problem"


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for error statuses answered with a problem document."""
    return {
        status: {
            "description": HTTPStatus(status).phrase,
            "content": {MEDIA_TYPE: {"schema": {"$ref": PROBLEM_REF}}},
        }
        for status in statuses
    }


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        slug: str | None = None,
        errors: Sequence[FieldError] = (),
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.slug = slug or HTTPStatus(status).phrase.lower().replace(" ", "-")
        self.errors = list(errors)
        self.headers = headers


def problem_response(
    status: int,
    detail: str,
    *,
    slug: str | None = None,
    errors: Sequence[FieldError] = (),
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """The problem+json response; long error lists are cut to the first 100."""
    body: dict[str, Any] = {
        "type": TYPE_BASE + (slug or HTTPStatus(status).phrase.lower().replace(" ", "-")),
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
    }
    if errors:
        body["errors"] = [e.as_dict() for e in errors[:MAX_LISTED_ERRORS]]
        if len(errors) > MAX_LISTED_ERRORS:
            body["errors_total"] = len(errors)
    return JSONResponse(body, status_code=status, headers=headers, media_type=MEDIA_TYPE)


def field_path(loc: Sequence[str | int]) -> str:
    """``("body", "samples", 3, "t_in_c")`` → ``samples[3].t_in_c`` (source dropped)."""
    parts = list(loc)
    if parts and parts[0] in ("body", "query", "path", "header", "cookie"):
        parts = parts[1:]
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "body"


NO_OFFSET = (
    "must carry a UTC offset, e.g. 2024-01-15T06:00:00Z or 2024-01-15T07:00:00+01:00 "
    "(a timestamp without one is ambiguous)"
)


def _validation_errors(exc: RequestValidationError) -> list[FieldError]:
    out = []
    for e in exc.errors():
        if e.get("type") == "json_invalid":  # loc is ("body", character position)
            error = (e.get("ctx") or {}).get("error", "invalid")
            out.append(FieldError("body", f"must be JSON: {error} at position {e['loc'][-1]}"))
        elif e.get("type") == "timezone_aware":  # pydantic's words give no example
            out.append(FieldError(field_path(e.get("loc", ())), NO_OFFSET))
        else:
            out.append(FieldError(field_path(e.get("loc", ())), str(e.get("msg", "invalid"))))
    return out


def _wrong_media_type(request: Request, exc: RequestValidationError) -> bool:
    """A body sent as anything but JSON to a JSON endpoint: FastAPI does not parse it, and
    the whole body fails validation. That is the client's media type, not its data."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "application/json" or media.endswith("+json"):
        return False
    return any(
        tuple(e.get("loc", ())) == ("body",) and e.get("type") != "missing" for e in exc.errors()
    )


def install_problem_handlers(app: FastAPI) -> None:
    """Make every error response of ``app`` a problem document."""

    async def on_problem(_request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ProblemError)
        return problem_response(
            exc.status, exc.detail, slug=exc.slug, errors=exc.errors, headers=exc.headers
        )

    async def on_validation(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        if _wrong_media_type(request, exc):
            return problem_response(
                415, "send the body as application/json", slug="unsupported-media-type"
            )
        errors = _validation_errors(exc)
        detail = f"{len(errors)} invalid field(s)"
        return problem_response(422, detail, slug="validation", errors=errors)

    async def on_http(_request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        headers = dict(exc.headers) if exc.headers else None
        slug = "too-large" if exc.status_code == 413 else None
        return problem_response(exc.status_code, str(exc.detail), slug=slug, headers=headers)

    async def on_invalid(_request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, InvalidError)
        return problem_response(422, exc.detail, slug="validation", errors=exc.errors)

    async def on_not_found(_request: Request, exc: Exception) -> JSONResponse:
        return problem_response(404, str(exc))

    async def on_conflict(_request: Request, exc: Exception) -> JSONResponse:
        return problem_response(409, str(exc))

    generate = app.openapi

    def openapi() -> dict[str, Any]:
        schema = generate()
        schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = PROBLEM_SCHEMA
        return schema

    app.openapi = openapi  # type: ignore[method-assign]  # the documented way to extend it
    app.add_exception_handler(ProblemError, on_problem)
    app.add_exception_handler(RequestValidationError, on_validation)
    app.add_exception_handler(StarletteHTTPException, on_http)
    app.add_exception_handler(InvalidError, on_invalid)
    app.add_exception_handler(NotFoundError, on_not_found)
    app.add_exception_handler(ConflictError, on_conflict)
