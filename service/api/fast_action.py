"""A fast path for the gateways' poll of ``/action``, in front of the whole FastAPI app.

FastAPI's per-request work — its telemetry check (three environment lookups a
request), middleware, routing and dependency solving — costs several times the
``/action`` route's own work on a cached answer, even for an endpoint that does nothing
(docs/scaling.md, "Figures behind the code"). :class:`ActionFastPath` answers a
``GET /action`` or ``GET /v1/buildings/{id}/action`` entirely from memory when every
check can be made from memory: a well-formed bearer key the key cache knows to be
valid, a role that may read actions, a building in the key's scope, and a cached
answer for "now". :class:`~service.api.app.BldgctlApi` asks it first, before FastAPI
sees the request.

Its answers are the route's own (:func:`~service.api.routers.action.build_action_response`),
built once per cached answer and status and then replayed, so both are byte-identical.
It counts them in the request metrics under the route's template, as the app would.

It takes the key's token from the rate limit (:mod:`service.api.rate_limit`) as the app
would; a key over its rate is left to the app, which answers 429.

Anything else (a query string such as ``?at=``, a request body, an unknown or refused
key, a 403, a cache miss, any other path or method) is left to the app, which answers it
as before, errors and their order included.
"""

from __future__ import annotations

import re
import time
from typing import Any

from starlette.datastructures import State
from starlette.types import Receive, Scope, Send

from service.api.action_cache import ActionCache, CachedAction
from service.api.auth import READ_ACTION, Principal
from service.api.auth_cache import CHECKED_KEY, PrincipalCache
from service.api.routers.action import build_action_response, etag_matches
from service.core.metrics import Metrics

_PREFIX, _SUFFIX = "/v1/buildings/", "/action"
_SCOPED_TEMPLATE = "/v1/buildings/{building_id}/action"
# deps.BUILDING_ID_PATTERN, matched in full (``$`` would admit a trailing newline).
_BUILDING_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
# Replayed answers kept per building: the current one and, with If-None-Match, its 304.
_REPLAY_MAX = 4096


class ActionFastPath:
    """Answers what it can of ``GET /action`` from the app's ``state`` (caches, clock,
    settings, metrics); :meth:`answer` says whether it did."""

    def __init__(self, state: State) -> None:
        self.state = state
        # (building, status) → (the cached answer it was built from, its headers).
        self._replay: dict[tuple[str, int], tuple[CachedAction, list[tuple[bytes, bytes]]]] = {}
        self._children: dict[tuple[str, int], tuple[Any, Any]] = {}

    async def answer(self, scope: Scope, receive: Receive, send: Send) -> bool:
        """Send the answer and return True, or return False having sent nothing."""
        if scope["type"] != "http" or scope["method"] != "GET" or scope["query_string"]:
            return False
        started = time.perf_counter()
        state = self.state
        cache: ActionCache = state.action_cache
        path: str = scope["path"]
        if path == _SUFFIX:
            single = cache.peek_single()
            if single is None or single[0] is None:
                return False
            building_id, template = single[0], _SUFFIX
        elif path.startswith(_PREFIX) and path.endswith(_SUFFIX):
            building_id = path[len(_PREFIX) : -len(_SUFFIX)]
            if not _BUILDING_ID.fullmatch(building_id):
                return False
            template = _SCOPED_TEMPLATE
        else:
            return False
        authorization = if_none_match = None
        for name, value in scope["headers"]:
            if name == b"authorization" and authorization is None:
                authorization = value
            elif name == b"if-none-match" and if_none_match is None:
                if_none_match = value
            elif name in (b"content-length", b"transfer-encoding") and value != b"0":
                return False  # a body: the app decides (413, or ignores it)
        principal = self._principal(scope, authorization)
        if principal is None or principal.role not in READ_ACTION:
            return False
        if not principal.may_access(building_id):
            return False
        if state.rate_limiter.take(principal.key_id) > 0:
            return False  # the app answers the 429 (its own check refuses it too)
        settings = state.settings
        found = cache.get(building_id, settings.action.carry_over_h, state.clock.now_ts())
        if found is None:
            return False
        metrics: Metrics = state.metrics
        tag = None if if_none_match is None else if_none_match.decode("latin-1")
        status, headers, body = self._response(building_id, found, tag)
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
        if found.source == "fallback":
            metrics.fallback_actions.inc()
        metrics.action_fast_answers.inc()
        count, seconds = self._metric_children(metrics, template, status)
        count.inc()
        seconds.observe(time.perf_counter() - started)
        return True

    def _response(
        self, building_id: str, found: CachedAction, tag: str | None
    ) -> tuple[int, list[tuple[bytes, bytes]], bytes]:
        """Status, headers and body of the route's answer; its headers built once per
        cached answer and status, a fresh list each time (the server may extend it)."""
        not_modified = etag_matches(tag, found.etag)
        status = 304 if not_modified else 200
        key = (building_id, status)
        known = self._replay.get(key)
        if known is None or known[0] is not found:
            response = build_action_response(found, self.state.settings, not_modified)
            if len(self._replay) >= _REPLAY_MAX:
                self._replay.clear()
            known = self._replay[key] = (found, response.raw_headers)
        return status, list(known[1]), b"" if not_modified else found.body

    def _metric_children(self, metrics: Metrics, template: str, status: int) -> tuple[Any, Any]:
        """The request counter's and duration histogram's children for this route and
        status (a labelled child costs a lock and a dict lookup to find: look it up once)."""
        key = (template, status)
        children = self._children.get(key)
        if children is None:
            children = self._children[key] = (
                metrics.requests.labels("GET", template, str(status)),
                metrics.request_seconds.labels(template),
            )
        return children

    def _principal(self, scope: Scope, authorization: bytes | None) -> Principal | None:
        if authorization is None:
            return None
        scheme, _, token = authorization.decode("latin-1").partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            return None
        keys: PrincipalCache = self.state.principal_cache
        found = keys.lookup(token)
        # If the app answers after all, it reuses this check: one comparison a request.
        scope[CHECKED_KEY] = (token, found)
        return found if isinstance(found, Principal) else None
