"""Schemathesis over the app's own OpenAPI: every operation, each role's key, both back-ends.

For each operation and each key (operator for all buildings, operator for one building,
gateway, homeowner) Schemathesis generates schema-valid and schema-invalid requests, on
the real building's path and on generated ids. Every response must be a non-5xx one whose
status code is documented and whose body and content type match the documented schema
(errors are ``application/problem+json``). Examples are few per operation, and random:
each run draws a seed (``BLDGCTL_SCHEMATHESIS_SEED`` replays one), each (operation, role,
back-end) its own seed from it, named in any failure; over runs the requests differ.

A stateful run follows the document's links (:mod:`service.api.openapi_extra`: from
``POST /v1/buildings`` to the operations behind the id it creates) and those Schemathesis
infers (the ids ``GET /v1/buildings`` lists), with the same checks, and must reach
operations behind a real building's id.
"""

from __future__ import annotations

import copy
import os
import secrets
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi import FastAPI
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.specs.openapi.checks import positive_data_acceptance
from sqlalchemy import text
from starlette.testclient import TestClient

from service.api.app import create_app
from service.core.settings import Settings
from service.repo.keys import create_key
from tests.helpers.api import BUILDING, auth
from tests.helpers.database import BACKENDS, fresh_db_url

THETA = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
ROLES = ("operator", "operator-for-building", "gateway", "homeowner")
# Generated requests per (operation, role, back-end): PostgreSQL repeats the SQLite run's
# kinds of request to catch dialect differences, so fewer suffice there.
EXAMPLES = {"sqlite": 10, "postgres": 4}
#: This run's seed: random unless BLDGCTL_SCHEMATHESIS_SEED replays a failed run's.
RUN_SEED = int(os.environ.get("BLDGCTL_SCHEMATHESIS_SEED") or secrets.randbits(32))


def _operations() -> list[tuple[str, str]]:
    """(method, path) of every documented operation (an in-memory app, no I/O)."""
    app = create_app(Settings(database_url="sqlite://"))
    spec = app.openapi()
    app.state.engine.dispose()
    return [(m.upper(), p) for p, ops in spec["paths"].items() for m in ops]


OPERATIONS = _operations()


def _without_security(spec: dict[str, Any]) -> dict[str, Any]:
    """The document without its bearer scheme: each test sends its role's key itself
    (declared, the header would be generated, and "missing" in negative cases, too)."""
    out = copy.deepcopy(spec)
    out.get("components", {}).pop("securitySchemes", None)
    for operations in out["paths"].values():
        for operation in operations.values():
            operation.pop("security", None)
    return out


class Env:
    """An app on a fresh database with one building (``house-1``) and a key per role."""

    def __init__(self, url: str, backend: str) -> None:
        self.backend = backend
        self.app: FastAPI = create_app(Settings(database_url=url))
        with self.app.state.sessionmaker() as s:
            _, root = create_key(s, role="operator")
            s.commit()
        self.tokens = {"operator": root}
        with TestClient(self.app) as c:
            body = {**BUILDING, "theta_state": THETA}
            assert c.post("/v1/buildings", json=body, headers=auth(root)).status_code == 201
        with self.app.state.sessionmaker() as s:
            for name, role in (
                ("operator-for-building", "operator"),
                ("gateway", "gateway"),
                ("homeowner", "homeowner"),
            ):
                self.tokens[name] = create_key(s, role=role, building_id="house-1")[1]
            s.commit()
        self.schema = schemathesis.openapi.from_dict(_without_security(self.app.openapi()))
        self.schema.app = self.app
        self.schema.location = "/openapi.json"

    def reset_buildings(self) -> None:
        """Drop the buildings generated POSTs created, so short paths serve house-1 again."""
        with self.app.state.sessionmaker() as s:
            s.execute(text("DELETE FROM buildings WHERE id <> 'house-1'"))
            s.commit()


SEMANTIC = positive_data_acceptance


def _assert_semantic_refusal(response: Any) -> None:
    """A schema-valid request may still fail a rule the schema cannot state (a known time
    zone, a CSV header, θ within the physical bounds, a forecast hour on the hour, a
    window within 1970–2100): then the problem must name each offending field."""
    problem = response.json()
    fields = [e["field"] for e in problem.get("errors", [])]
    assert fields and all(fields), problem


@pytest.fixture(scope="module", params=BACKENDS)
def env(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    e = Env(
        fresh_db_url(request, tmp_path_factory.mktemp("schemathesis"), "schemathesis"),
        request.param,
    )
    yield e
    e.app.state.engine.dispose()


def _strategy(env: Env, method: str, path: str) -> st.SearchStrategy[Any]:
    operation = env.schema[path][method]
    strategies = [
        operation.as_strategy(GenerationMode.POSITIVE),
        operation.as_strategy(GenerationMode.NEGATIVE),
    ]
    if "{building_id}" in path:
        # Most generated ids name no building; the real one reaches the endpoint's logic.
        fixed = {"building_id": "house-1"}
        strategies += [
            operation.as_strategy(GenerationMode.POSITIVE, path_parameters=fixed),
            operation.as_strategy(GenerationMode.NEGATIVE, path_parameters=fixed),
        ]
    return st.one_of(strategies)


@pytest.mark.parametrize("role", ROLES)
@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_operation_conforms_for_every_role(env: Env, method: str, path: str, role: str) -> None:
    env.reset_buildings()
    headers = auth(env.tokens[role])
    seen: set[int] = set()
    case_seed = RUN_SEED + OPERATIONS.index((method, path)) * len(ROLES) + ROLES.index(role)

    @seed(case_seed)
    @settings(
        max_examples=EXAMPLES[env.backend],
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=_strategy(env, method, path))
    def check(case: Any) -> None:
        # The stock "valid data is accepted" check is replaced by the rule below.
        response = case.call_and_validate(headers=headers, excluded_checks=[SEMANTIC])
        seen.add(response.status_code)
        if case.meta.generation.mode.is_positive and response.status_code == 422:
            _assert_semantic_refusal(response)

    try:
        check()
    except BaseException as exc:
        exc.add_note(f"replay: BLDGCTL_SCHEMATHESIS_SEED={RUN_SEED} (this case's seed {case_seed})")
        raise
    assert seen and max(seen) < 500, seen


#: Scenarios of the stateful run and the most calls in each, per back-end.
STATEFUL = {"sqlite": (15, 6), "postgres": (8, 6)}


def test_stateful_links_reach_the_operations_behind_a_building(env: Env) -> None:
    env.reset_buildings()
    headers = auth(env.tokens["operator"])
    reached: set[str] = set()
    statuses: set[int] = set()

    @seed(RUN_SEED)  # the state machine's run reads the seed from its class
    class Machine(env.schema.as_state_machine()):  # type: ignore[misc]
        def get_call_kwargs(self, case: Any) -> dict[str, Any]:
            return {"headers": headers}

        def after_call(self, response: Any, case: Any) -> None:
            statuses.add(response.status_code)
            if (case.path_parameters or {}).get("building_id") and response.status_code < 400:
                reached.add(f"{case.method} {case.path}")  # a real building's id

        def validate_response(
            self, response: Any, case: Any, additional_checks: Any = None, **kwargs: Any
        ) -> None:
            case.validate_response(response, excluded_checks=[SEMANTIC], transport_kwargs=kwargs)
            if case.meta.generation.mode.is_positive and response.status_code == 422:
                _assert_semantic_refusal(response)

    scenarios, steps = STATEFUL[env.backend]
    try:
        Machine.run(
            settings=settings(
                max_examples=scenarios,
                stateful_step_count=steps,
                deadline=None,
                database=None,
                phases=[Phase.generate],
                suppress_health_check=list(HealthCheck),
            )
        )
    except BaseException as exc:
        exc.add_note(f"stateful run of BLDGCTL_SCHEMATHESIS_SEED={RUN_SEED}")
        raise
    assert max(statuses) < 500, statuses
    # Ids from responses (the building list, a created building) reached operations
    # behind them (which ones, and how many, varies with the seed).
    assert reached, statuses
