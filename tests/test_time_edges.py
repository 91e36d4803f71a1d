"""Time at its edges: daylight-saving transitions, gateway clock skew, a gap of days.

* DST: the comfort schedule is in the building's local time. Around the spring-forward
  and fall-back hours of America/New_York and Europe/Berlin, the fallback setpoint, the
  fail-safe schedule of ``/action`` and the cycle's MPC targets follow local hours: a
  skipped local hour is never used, a repeated one is used twice. The expected local
  hour comes from the offsets and switch instants written out below, not from zoneinfo.
* Skew: a gateway whose clock runs ahead has its samples accepted up to the tolerance
  and rejected beyond it, judged by the server's clock; receipts are stamped by the
  server; the cycle of an hour never uses a sample stamped after the hour started.
* A gap of several days: the cycle falls back with "no fresh indoor temperature" during
  it, then plans again, and learning resumes without ever learning over the gap.
"""

from __future__ import annotations

from collections import Counter
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from sqlalchemy import select
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.settings import CycleSettings, Settings
from service.cycle.storage.inputs import load_inputs
from service.cycle.timing import PhaseTimer
from service.db.models import Building, Telemetry
from service.repo.telemetry import get_hourly
from tests.helpers.api import BUILDING, auth
from tests.helpers.faults import F0, T0, TRUE, N, samples, simulate

SCHEDULE = [10.0 + 0.5 * h for h in range(24)]  # a distinct setpoint for every local hour


def epoch(text: str) -> int:
    return int(datetime.fromisoformat(text).timestamp())


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


# 2024's switches, by the rules (US: 2nd Sunday of March, 1st of November, at 02:00 local;
# EU: last Sundays of March and October at 01:00 UTC), and the standard/summer offsets.
ZONES: dict[str, dict[str, Any]] = {
    "America/New_York": {"std": -5, "dst": -4, "spring": epoch("2024-03-10T07:00:00+00:00"),
                         "fall": epoch("2024-11-03T06:00:00+00:00")},
    "Europe/Berlin": {"std": 1, "dst": 2, "spring": epoch("2024-03-31T01:00:00+00:00"),
                      "fall": epoch("2024-10-27T01:00:00+00:00")},
}  # fmt: skip


# Local midnight of each switch day (UTC) and the local hour skipped or repeated on it.
SWITCH_DAY: dict[tuple[str, str], tuple[str, int]] = {
    ("America/New_York", "spring"): ("2024-03-10T05:00:00Z", 2),
    ("America/New_York", "fall"): ("2024-11-03T04:00:00Z", 1),
    ("Europe/Berlin", "spring"): ("2024-03-30T23:00:00Z", 2),
    ("Europe/Berlin", "fall"): ("2024-10-26T22:00:00Z", 2),
}


def local_hour(zone: str, ts: int) -> int:
    z = ZONES[zone]
    offset = z["dst"] if z["spring"] <= ts < z["fall"] else z["std"]
    return (ts + offset * HOUR_S) // HOUR_S % 24


def expected_setpoints(zone: str, start: int, hours: int = 24) -> list[float]:
    return [SCHEDULE[local_hour(zone, start + k * HOUR_S)] for k in range(hours)]


@pytest.fixture
def dst_buildings(client: TestClient, operator_key: str) -> dict[str, str]:
    op = auth(operator_key)
    for zone in ZONES:
        bid = zone.split("/")[1].lower().replace("_", "-")
        body = {
            **BUILDING,
            "id": bid,
            "timezone": zone,
            "comfort_schedule_c": SCHEDULE,
            "min_indoor_c": 5.0,
        }  # no comfort floor lifts the 10 °C hours
        assert client.post("/v1/buildings", json=body, headers=op).status_code == 201
    return op


@pytest.mark.parametrize("zone", list(ZONES))
@pytest.mark.parametrize("switch", ["spring", "fall"])
def test_fallback_follows_local_hours_across_dst(
    client: TestClient, dst_buildings: dict[str, str], zone: str, switch: str
) -> None:
    bid = zone.split("/")[1].lower().replace("_", "-")
    instant = ZONES[zone][switch]
    for start in range(instant - 4 * HOUR_S, instant + 4 * HOUR_S, HOUR_S):
        for at in (start, start + 1799):  # any time in the hour: the hour's setpoint
            body = client.get(
                f"/v1/buildings/{bid}/action", params={"at": iso(at)}, headers=dst_buildings
            ).json()
            assert body["source"] == "fallback" and body["valid_from"] == iso(start)
            want = expected_setpoints(zone, start)
            assert body["setpoint_c"] == want[0], (iso(at), body["setpoint_c"], want[0])
            assert [s["t_in_c"] for s in body["plan"]] == want
            assert [s["setpoint_c"] for s in body["fallback_schedule"]] == want
            assert [s["ts"] for s in body["fallback_schedule"]] == [
                iso(start + k * HOUR_S) for k in range(24)
            ]
    # The 24 hours from local midnight of the switch day: spring skips a local hour,
    # fall repeats one.
    midnight, hour = SWITCH_DAY[(zone, switch)]
    body = client.get(
        f"/v1/buildings/{bid}/action", params={"at": midnight}, headers=dst_buildings
    ).json()
    used = Counter(SCHEDULE.index(s["t_in_c"]) for s in body["plan"])
    if switch == "spring":
        assert hour not in used and used[0] == 2  # 23 local hours, then the next midnight
    else:
        assert used[hour] == 2 and 23 not in used  # 25 local hours: the last is cut off


@pytest.mark.parametrize("zone", list(ZONES))
@pytest.mark.parametrize("switch", ["spring", "fall"])
def test_mpc_targets_follow_local_hours_across_dst(
    app: FastAPI, dst_buildings: dict[str, str], zone: str, switch: str
) -> None:
    """The cycle's targets: for the temperature at the end of each planned step, and at
    the start of each history hour (the imitation and calibration targets)."""
    bid = zone.split("/")[1].lower().replace("_", "-")
    settings = Settings(database_url="sqlite://", cycle=CycleSettings(history_days=3))
    instant = ZONES[zone][switch]
    for hour in range(instant - 3 * HOUR_S, instant + 3 * HOUR_S, HOUR_S):
        with app.state.sessionmaker() as s:
            inputs = load_inputs(
                s, building_id=bid, hour_ts=hour, settings=settings, timer=PhaseTimer()
            )
        ends = [hour + (k + 1) * HOUR_S for k in range(24)]
        assert inputs.plan_target_c.tolist() == [SCHEDULE[local_hour(zone, t)] for t in ends]
        starts = inputs.history.hour_ts.tolist()
        assert starts[-1] == hour - HOUR_S
        assert inputs.history_target_c.tolist() == [SCHEDULE[local_hour(zone, t)] for t in starts]


def _sample(ts: int) -> dict[str, Any]:
    return {"ts": iso(ts), "t_in_c": 20.0, "t_out_c": 2.0, "q_sol_wm2": 0.0, "p_hp_kw": 1.0,
            "p_bh_kw": 0.0}  # fmt: skip


def test_gateway_clock_skew_is_judged_by_the_servers_clock(db_url: str, make_key: Any) -> None:
    now = epoch("2024-01-15T10:50:00+00:00")
    clock = ManualClock(now)
    tolerance = 300
    app = create_app(Settings(database_url=db_url, future_tolerance_s=tolerance), clock=clock)
    with TestClient(app) as c:
        from service.repo.keys import create_key

        with app.state.sessionmaker() as s:
            op = create_key(s, role="operator")[1]
            s.commit()
        assert c.post("/v1/buildings", json=BUILDING, headers=auth(op)).status_code == 201
        with app.state.sessionmaker() as s:
            gw = auth(create_key(s, role="gateway", building_id="house-1")[1])
            s.commit()
        url = "/v1/buildings/house-1/telemetry"
        # A gateway 4 minutes ahead (within 5): its newest samples are "from the future".
        ahead = [now - 600 + 240, now - 300 + 240, now + 240, now + tolerance]
        out = c.post(url, json={"samples": [_sample(t) for t in ahead]}, headers=gw).json()
        assert (out["accepted"], out["rejected"]) == (4, 0)
        # Beyond the tolerance by a second, or by hours: rejected, naming the field.
        beyond = [now + tolerance + 1, now + 3 * HOUR_S]
        out = c.post(url, json={"samples": [_sample(t) for t in beyond]}, headers=gw).json()
        assert out["accepted"] == 0
        assert {(r["field"], r["reason"]) for r in out["rejections"]} == {
            ("samples[0].ts", "more than the allowed tolerance in the future"),
            ("samples[1].ts", "more than the allowed tolerance in the future"),
        }
        # The server's clock moves on: the same sample is now in the past and accepted.
        clock.advance(3 * HOUR_S)
        late = c.post(url, json={"samples": [_sample(now + 3 * HOUR_S)]}, headers=gw).json()
        assert late["accepted"] == 1
        # /action's "now" is the server's, not the gateway's.
        action = c.get("/v1/buildings/house-1/action", headers=gw).json()
        assert action["valid_from"] == iso((now + 3 * HOUR_S) // HOUR_S * HOUR_S)
        with app.state.sessionmaker() as s:
            received = {
                int(t): int(r) for t, r in s.execute(select(Telemetry.ts, Telemetry.received_ts))
            }
            assert (
                received[now + tolerance] == now and received[now + 3 * HOUR_S] == now + 3 * HOUR_S
            )
            # The 11:00 cycle starts from the newest sample before 11:00 (10:55 from the
            # skewed gateway), never from one stamped after the hour began (13:50).
            hour = (now + HOUR_S) // HOUR_S * HOUR_S
            inputs = load_inputs(
                s, building_id="house-1", hour_ts=hour, settings=app.state.settings,
                timer=PhaseTimer(),
            )  # fmt: skip
        assert inputs.x0_ts == now + tolerance and inputs.x0_ts < hour
    app.state.engine.dispose()


def test_a_gap_of_days_falls_back_then_learning_resumes(
    run_scenario: Any,
) -> None:
    gap = range(F0, F0 + 72)  # the gateway offline for three days
    x = simulate(((N, TRUE, 1.0),))
    run = run_scenario(samples(x, offline=gap), range(F0 + 1, N - 1, 4))
    during = [o for h, o in run.outcomes.items() if gap.start < h <= gap.stop]
    assert during and all(o.source == "fallback" for o in during)
    assert all("no fresh indoor temperature" in o.reason for o in during)
    # The reason names the newest sample there is: the last one before the gap.
    assert all(iso(T0 + gap.start * HOUR_S - 300) in o.reason for o in during)
    after = {h: o for h, o in run.outcomes.items() if h > gap.stop}
    assert {o.source for o in after.values()} == {"mpc"}  # plans from the first hour back
    statuses = [o.learning.get("online_update", {}).get("status") for o in after.values()]
    # Right after the gap the online window's training part is (nearly) all gap: no update;
    # once enough hours are back, updates are tried (accepted or refused by the guard).
    assert statuses[0] == "skipped"
    assert {"accepted", "rejected"} & set(statuses[-8:])
    with run.factory() as s:
        history = get_hourly(s, building_id="b", start_ts=T0, end_ts=T0 + N * HOUR_S)
        b = s.get(Building, "b")
        assert b is not None
    assert history.missing[gap.start : gap.stop].all()  # the gap was never observed
    assert b.learned_until_ts is not None and b.learned_until_ts > history.hour_ts[gap.stop]
    assert np.isfinite(history.values[gap.stop + 1 :, 0]).all()
