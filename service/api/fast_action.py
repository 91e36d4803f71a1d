"""A fast path for the gateways' poll of ``/action``, in front of FastAPI's routing.

Measured on 2 cores, FastAPI's middleware, routing and dependency solving cost about
150 µs per request even for an endpoint that does nothing, against about 20 µs for the
``/action`` route's own work on a cached answer. This ASGI middleware answers a
``GET /action`` or ``GET /v1/buildings/{id}/action`` entirely from memory when every
check can be made from memory: a well-formed bearer key the key cache knows to be
valid, a role that may read actions, a building in the key's scope, and a cached
answer for "now". It builds the response with the route's own function
(:func:`~service.api.routers.action.action_response`), so both are byte-identical.

Anything else (a query string such as ``?at=``, a request body, an unknown or refused
key, a 403, a cache miss, any other path or method) passes to the app unchanged, which
answers it as before, errors and their order included.
"""

from __future__ import annotations

import re

from starlette.datastructures import State
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.action_cache import ActionCache
from service.api.auth import READ_ACTION, Principal
from service.api.auth_cache import CHECKED_KEY, PrincipalCache
from service.api.routers.action import action_response

_PREFIX, _SUFFIX = "/v1/buildings/", "/action"
# deps.BUILDING_ID_PATTERN, matched in full (``$`` would admit a trailing newline).
_BUILDING_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class ActionFastPath:
    """ASGI middleware; ``state`` is the app's state (caches, clock, settings, metrics).

    It marks the requests it answers as routed (``scope["route"]``, ``path_params``), so
    the request metrics count them under the route's template as before.
    """

    def __init__(self, app: ASGIApp, state: State) -> None:
        self.app = app
        self.state = state

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and not scope["query_string"]:
            answered = await self._try(scope, receive, send)
            if answered:
                return
        await self.app(scope, receive, send)

    async def _try(self, scope: Scope, receive: Receive, send: Send) -> bool:
        state = self.state
        cache: ActionCache = state.action_cache
        path: str = scope["path"]
        if path == _SUFFIX:
            single = cache.peek_single()
            if single is None or single[0] is None:
                return False
            building_id, params = single[0], {}
        elif path.startswith(_PREFIX) and path.endswith(_SUFFIX):
            building_id = path[len(_PREFIX) : -len(_SUFFIX)]
            if not _BUILDING_ID.fullmatch(building_id):
                return False
            params = {"building_id": building_id}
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
        settings = state.settings
        found = cache.get(building_id, settings.action_carry_over_h, state.clock.now_ts())
        if found is None:
            return False
        tag = None if if_none_match is None else if_none_match.decode("latin-1")
        response = action_response(found, settings, state.metrics, tag)
        scope["route"], scope["path_params"] = self, params
        state.metrics.action_fast_answers.inc()
        await response(scope, receive, send)
        return True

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
