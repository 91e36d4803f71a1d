"""Paging of list endpoints, and their ``next`` links.

Every list the API answers is bounded per request: a page of at most ``limit`` items
(keyset-paged, so a page costs the same however deep it is) and, when more follow, a
``Link: <…>; rel="next"`` header. Links are *relative* (path and query of the request,
never its ``Host`` header, which a client or proxy may set to anything): a client
resolves them against the URL it sent the request to.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Annotated
from urllib.parse import urlencode

from fastapi import Query, Request, Response
from sqlalchemy import and_, or_, select
from sqlalchemy.orm import Session

from service.api.deps import BUILDING_ID_PATTERN, MAX_INT32
from service.core.errors import FieldError, InvalidError
from service.db.models import AwayPeriod, Building

#: Page size of a building list (``GET /v1/buildings``, the fleet dashboard).
BuildingLimit = Annotated[int, Query(ge=1, le=1000)]
#: Cursor of a building list: the last id of the page before.
BuildingAfter = Annotated[
    str | None, Query(pattern=BUILDING_ID_PATTERN, description="Cursor: the last id of a page.")
]
#: Cursor of the away list: ``<start epoch s>-<id>`` of the last item of the page before.
AWAY_CURSOR = r"^\d{1,12}-\d{1,10}$"


def relative_url(request: Request, **params: str | int) -> str:
    """The request's path and query with ``params`` set (others kept), as a relative URL."""
    query = [(k, v) for k, v in request.query_params.multi_items() if k not in params]
    query += [(k, str(v)) for k, v in params.items()]
    return f"{request.url.path}?{urlencode(query)}"


def link_next(response: Response, url: str | None) -> None:
    """Set ``Link: <url>; rel="next"`` when there is a next page."""
    if url is not None:
        response.headers["Link"] = f'<{url}>; rel="next"'


def buildings_page(
    session: Session, *, only_ids: Collection[str] | None, after_id: str | None, limit: int
) -> tuple[list[Building], str | None]:
    """Up to ``limit`` buildings ordered by id after ``after_id``, and the next cursor."""
    stmt = select(Building).order_by(Building.id).limit(limit + 1)
    if only_ids is not None:
        stmt = stmt.where(Building.id.in_(list(only_ids)))
    if after_id is not None:
        stmt = stmt.where(Building.id > after_id)
    rows = list(session.scalars(stmt))
    if len(rows) <= limit:
        return rows, None
    return rows[:limit], rows[limit - 1].id


def away_page(
    session: Session, *, building_id: str, after_ts: int, cursor: str | None, limit: int
) -> tuple[list[AwayPeriod], str | None]:
    """Up to ``limit`` away periods not cancelled that end after ``after_ts``, in order of
    start (then id), after ``cursor`` (:data:`AWAY_CURSOR`), and the next cursor."""
    stmt = (
        select(AwayPeriod)
        .where(
            AwayPeriod.building_id == building_id,
            AwayPeriod.cancelled_ts.is_(None),
            AwayPeriod.end_ts > after_ts,
        )
        .order_by(AwayPeriod.start_ts, AwayPeriod.id)
        .limit(limit + 1)
    )
    if cursor is not None:
        start_s, id_s = cursor.split("-")
        start, row_id = int(start_s), int(id_s)
        if row_id > MAX_INT32:  # an INTEGER column: larger is never an id, and a DataError
            raise InvalidError(
                "invalid cursor", [FieldError("after", f"the id part must be ≤ {MAX_INT32}")]
            )
        stmt = stmt.where(
            or_(
                AwayPeriod.start_ts > start,
                and_(AwayPeriod.start_ts == start, AwayPeriod.id > row_id),
            )
        )
    rows = list(session.scalars(stmt))
    if len(rows) <= limit:
        return rows, None
    last = rows[limit - 1]
    return rows[:limit], f"{last.start_ts}-{last.id}"
