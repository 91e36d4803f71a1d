"""``backup_allowed`` has one source for every answer of an hour (issue #18, item 7).

A fallback or hold answer is the thermostat: it allows backup heat exactly when its own
``fallback_schedule[0]`` does, so above ``bh_lockout_above_c`` both say false; an MPC
answer never allows what the schedule's first hour forbids.
"""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any

import pytest
from starlette.testclient import TestClient

from controller.units import HOUR_S as H
from service.actions import Action, FallbackStep, with_fallback_schedule
from tests.helpers.api import BUILDING, auth

B = "/v1/buildings/house-1"


def _iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def _forecast(client: TestClient, headers: dict[str, str], t_out_c: float) -> None:
    hour = int(time.time()) // H * H
    hours = [{"ts": _iso(hour + k * H), "t_out_c": t_out_c, "q_sol_wm2": 0.0} for k in range(24)]
    assert client.post(f"{B}/forecast", json={"hours": hours}, headers=headers).status_code == 200


@pytest.mark.parametrize(("t_out_c", "allowed"), [(12.0, False), (-5.0, True)])
def test_fallback_and_hold_answers_agree_with_their_schedule(
    client: TestClient, operator_key: str, t_out_c: float, allowed: bool
) -> None:
    headers = auth(operator_key)
    body = {**BUILDING, "bh_lockout_above_c": 5.0}
    assert client.post("/v1/buildings", json=body, headers=headers).status_code == 201
    _forecast(client, headers, t_out_c)
    answers: list[dict[str, Any]] = []
    fallback = client.get(f"{B}/action", headers=headers).json()
    assert fallback["source"] == "fallback"
    answers.append(fallback)
    r = client.post(f"{B}/hold", json={"setpoint_c": 22.0}, headers=headers)
    assert r.status_code == 201, r.text
    hold = client.get(f"{B}/action", headers=headers).json()
    assert hold["source"] == "hold"
    answers.append(hold)
    for answer in answers:
        assert answer["fallback_schedule"][0]["backup_allowed"] is allowed
        assert answer["backup_allowed"] is allowed, answer["source"]


def test_an_mpc_answer_never_allows_what_the_first_hour_forbids() -> None:
    def action(source: str, backup: bool) -> Action:
        return Action(
            setpoint_c=21.0, hvac_mode="heat", p_hp_kw=1.0, p_bh_kw=1.0 if backup else 0.0,
            backup_allowed=backup, valid_from=0, valid_until=H, generated_at=0, source=source,
            reason="", plan=(),
        )  # fmt: skip

    warm = (FallbackStep(ts=0, setpoint_c=21.0, backup_allowed=False),)
    cold = (FallbackStep(ts=0, setpoint_c=21.0, backup_allowed=True),)
    assert with_fallback_schedule(action("mpc", True), warm).backup_allowed is False
    assert with_fallback_schedule(action("mpc", True), cold).backup_allowed is True
    assert with_fallback_schedule(action("mpc", False), cold).backup_allowed is False
    assert with_fallback_schedule(action("fallback", True), warm).backup_allowed is False
    assert with_fallback_schedule(action("hold", True), cold).backup_allowed is True
