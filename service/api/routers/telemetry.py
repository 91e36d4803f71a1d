"""``…/telemetry``: gateways post 5-minute samples; operators export them (paged)."""

import csv
import io
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel
from sqlalchemy.orm import Session

from controller.units import HOUR_S
from service.api.auth import OPERATOR_ONLY, POST_DATA
from service.api.deps import (
    MAX_INT32,
    Access,
    ClockDep,
    MetricsDep,
    SessionDep,
    SettingsDep,
    building_access,
)
from service.api.paging import relative_url
from service.api.problem import ProblemError, problem_responses
from service.api.schemas import IsoDatetime
from service.core.timeutil import iso, to_epoch
from service.ingest import REQUIRED, ingest, parse_body
from service.plan_events import notify_plans_changed
from service.repo.telemetry import get_hourly, get_samples, sample_span

SAMPLE_PROPS = {name: {"type": "number"} for name in REQUIRED[1:]}
_SAMPLE_SCHEMA = {
    "type": "object",
    "required": list(REQUIRED),
    "properties": {"ts": {"type": "string", "format": "date-time"}, **SAMPLE_PROPS,
                   "defrost": {"type": "boolean"}},
}  # fmt: skip
_BODY_DOC: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {"type": "object", "required": ["samples"],
                           "properties": {"samples": {"type": "array", "items": _SAMPLE_SCHEMA}}}
            },
            "text/csv": {"schema": {"type": "string", "description": "Header row, then samples."}},
        },
    }
}  # fmt: skip


class Rejection(BaseModel):
    index: int
    field: str
    reason: str


class IngestOut(BaseModel):
    accepted: int
    duplicates: int
    rejected: int
    rejections: list[Rejection]


async def _read_limited(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ProblemError(413, f"body larger than {limit} bytes", slug="too-large")
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise ProblemError(413, f"body larger than {limit} bytes", slug="too-large")
        chunks.append(chunk)
    return b"".join(chunks)


def _csv_text(header: list[str], rows: list[list[Any]]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return out.getvalue()


def _num(v: float) -> float | None:
    return None if v != v else float(v)  # NaN (a missing hour) → null


def make_router(*, single: bool) -> APIRouter:
    """The telemetry routes, under a building path or (``single``) the short path."""
    router = APIRouter(tags=["short paths" if single else "telemetry"])
    post_access = Annotated[Access, Depends(building_access(POST_DATA, single=single))]
    read_access = Annotated[Access, Depends(building_access(OPERATOR_ONLY, single=single))]

    @router.post(
        "/telemetry", response_model=IngestOut, openapi_extra=_BODY_DOC,
        responses=problem_responses(415),
    )  # fmt: skip
    async def post_telemetry(
        request: Request, access: post_access, session: SessionDep, settings: SettingsDep,
        metrics: MetricsDep, clock: ClockDep,
    ) -> dict[str, Any]:  # fmt: skip
        """Store 5-minute samples (JSON or CSV). Idempotent per (building, ts).

        Identical resends count as duplicates, changed resends are rejected as conflicts,
        implausible rows are rejected with a reason while the good rows are stored.
        Malformed bodies are 422 as a whole; bodies over the size limit 413.
        """
        media = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if media not in ("application/json", "text/csv"):
            raise ProblemError(
                415, "send application/json or text/csv", slug="unsupported-media-type"
            )
        body = await _read_limited(request, settings.max_body_bytes)
        samples = await run_in_threadpool(parse_body, body, media)
        now = clock.now_ts()

        def store() -> dict[str, Any]:
            report = ingest(
                session, building=access.building, samples=samples,
                latest_ts=now + settings.future_tolerance_s, received_ts=now,
                min_coverage=settings.min_hourly_coverage,
            )  # fmt: skip
            session.commit()
            # Hourly rows feed the persistence forecast of the fallback's backup heat.
            notify_plans_changed([access.building.id])
            return report.as_dict()

        out = await run_in_threadpool(store)
        for outcome in ("accepted", "duplicates", "rejected"):
            metrics.ingest_samples.labels(outcome).inc(out[outcome])
        return out

    @router.get("/telemetry", responses={200: {"content": {"text/csv": {}}}})
    def read_telemetry(
        request: Request, access: read_access, session: SessionDep, settings: SettingsDep,
        from_: Annotated[IsoDatetime | None, Query(alias="from")] = None,
        to: Annotated[IsoDatetime | None, Query()] = None,
        resolution: Annotated[Literal["5min", "hourly"], Query()] = "5min",
        limit: Annotated[int | None, Query(ge=1, le=MAX_INT32)] = None,
        cursor: Annotated[str | None, Query(pattern=r"^-?\d{1,12}$")] = None,
    ) -> Response:  # fmt: skip
        """Stored samples in [from, to), JSON or CSV (``Accept: text/csv``), paged.

        ``hourly`` gives the resampled hours on a dense grid with coverage (missing hours
        have null values). Follow ``next`` (also a ``Link`` header) for the next page.
        """
        size = min(limit or settings.page.limit_default, settings.page.limit_max)
        bid = access.building.id
        span = sample_span(session, building_id=bid)
        start = to_epoch(from_) if from_ else (span[0] if span else 0)
        end = to_epoch(to) if to else (span[1] + 1 if span else 0)
        if cursor is not None:
            start = max(start, int(cursor))
        as_csv = "text/csv" in request.headers.get("accept", "")
        page = _five_minute_page if resolution == "5min" else _hourly_page
        key, header, items, table, next_ts = page(session, bid, start, end, size)
        next_url = (
            None if next_ts is None else relative_url(request, cursor=next_ts)  # not from Host
        )
        headers = {} if next_url is None else {"Link": f'<{next_url}>; rel="next"'}
        if as_csv:
            return Response(_csv_text(header, table), media_type="text/csv", headers=headers)
        body = {
            "building_id": bid,
            "resolution": resolution,
            "count": len(items),
            key: items,
            "next": next_url,
        }
        return Response(_json(body), media_type="application/json", headers=headers)

    return router


Page = tuple[str, list[str], list[dict[str, Any]], list[list[Any]], int | None]


def _five_minute_page(session: Session, bid: str, start: int, end: int, size: int) -> Page:
    rows = get_samples(session, building_id=bid, start_ts=start, end_ts=end, limit=size + 1)
    next_ts = rows[size][0] if len(rows) > size else None
    rows = rows[:size]
    header = [*REQUIRED, "defrost"]
    items = [dict(zip(header, [iso(r[0]), *r[1:]], strict=True)) for r in rows]
    table = [[iso(r[0]), *r[1:6], str(r[6]).lower()] for r in rows]
    return "samples", header, items, table, next_ts


def _hourly_page(session: Session, bid: str, start: int, end: int, size: int) -> Page:
    start = start // HOUR_S * HOUR_S
    end = -(-end // HOUR_S) * HOUR_S
    page_end = min(end, start + size * HOUR_S)
    hourly = get_hourly(session, building_id=bid, start_ts=start, end_ts=page_end)
    header = ["ts", *REQUIRED[1:], "coverage", "n_samples", "missing", "defrost"]
    items: list[dict[str, Any]] = []
    table: list[list[Any]] = []
    for i, h in enumerate(hourly.hour_ts.tolist()):
        vals = [_num(v) for v in hourly.values[i].tolist()]
        cov, n = float(hourly.coverage[i]), int(hourly.n_samples[i])
        missing, defrost = bool(hourly.missing[i]), bool(hourly.defrost[i])
        items.append(dict(zip(header, [iso(h), *vals, cov, n, missing, defrost], strict=True)))
        cells = ["" if v is None else v for v in vals]
        table.append([iso(h), *cells, cov, n, str(missing).lower(), str(defrost).lower()])
    return "hours", header, items, table, page_end if page_end < end else None


def _json(body: dict[str, Any]) -> bytes:
    import json

    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
