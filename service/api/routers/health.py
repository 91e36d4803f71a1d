"""``/healthz`` (liveness), ``/readyz`` (database and scheduler), ``/metrics`` (Prometheus)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError

from service.api.auth import OPERATOR_ONLY, Principal
from service.api.deps import MetricsDep, SessionDep, role_access
from service.api.problem import ProblemError, problem_responses
from service.api.server_errors import RETRY_AFTER_S
from service.db.models import Building
from service.repo.params import newest_version_numbers

router = APIRouter(tags=["health"])
OperatorDep = Annotated[Principal, Depends(role_access(OPERATOR_ONLY))]
_READY_SCHEMA = {
    "type": "object",
    "required": ["ready", "checks"],
    "properties": {"ready": {"type": "boolean"}, "checks": {"type": "object"}},
}
_READY_DOC: dict[int | str, dict[str, Any]] = {
    code: {"description": text, "content": {"application/json": {"schema": _READY_SCHEMA}}}
    for code, text in ((200, "Ready."), (503, "Not ready: the database or scheduler is down."))
}


@router.get("/healthz")
def healthz() -> dict[str, str]:
    """The process is alive."""
    return {"status": "ok"}


@router.get("/readyz", responses=_READY_DOC)
def readyz(request: Request, session: SessionDep) -> JSONResponse:
    """Ready when the database answers (its tables included) and, if a scheduler is
    configured, it runs; a 503 says when to ask again (``Retry-After``).

    ``app.state.scheduler`` is None (none configured) or any object with ``running``.
    """
    checks: dict[str, Any] = {}
    try:
        session.execute(select(Building.id).limit(1))  # a missing table is not ready
        checks["database"] = "ok"
    except SQLAlchemyError as exc:
        checks["database"] = f"error: {type(exc).__name__}"
    scheduler = getattr(request.app.state, "scheduler", None)
    if scheduler is None:
        checks["scheduler"] = "not configured"
    else:
        checks["scheduler"] = "running" if getattr(scheduler, "running", False) else "stopped"
    ready = checks["database"] == "ok" and checks["scheduler"] != "stopped"
    headers = None if ready else {"Retry-After": str(RETRY_AFTER_S)}
    return JSONResponse(
        {"ready": ready, "checks": checks}, status_code=200 if ready else 503, headers=headers
    )


@router.get("/metrics", response_class=Response, responses=problem_responses(401, 403, 429))
def metrics(_operator: OperatorDep, session: SessionDep, m: MetricsDep) -> Response:
    """Prometheus text exposition of this app's registry; an operator key only (its
    series name buildings): Prometheus sends it as a bearer token
    (``authorization: {credentials_file: …}`` in the scrape config)."""
    if _operator.building_id is not None:
        raise ProblemError(
            403, "only an operator key without a building may read /metrics: its series "
            "name every building", slug="forbidden",
        )  # fmt: skip
    for building, count in newest_version_numbers(session).items():
        m.param_versions.labels(building).set(count)
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)
