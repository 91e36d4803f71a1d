"""The home's settings through run_cycle on a fitted building: hold, away with pre-heating
for the return, a day/night tariff, lockouts and cap, and implausible readings."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy.orm import Session, sessionmaker

from controller.units import HOUR_S
from service.cycle.scheduling.runner import run_cycle
from service.db.models import Building
from service.repo.home import add_away, start_hold, store_prices
from service.repo.telemetry import add_samples
from tests.helpers.cycle import FIT_H, fast_settings, plan_row

AT = FIT_H + HOUR_S + 120  # the hour after the first fit


@pytest.fixture
def fitted(fitted_template: Path, tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    import shutil

    from service.db.engine import make_engine
    from service.db.session import make_sessionmaker

    target = tmp_path / "db.sqlite"
    shutil.copyfile(fitted_template, target)
    engine = make_engine(f"sqlite:///{target}")
    yield make_sessionmaker(engine)
    engine.dispose()


def cycle(factory: sessionmaker[Session]):  # type: ignore[no-untyped-def]
    return run_cycle(factory, building_id="h1", at_ts=AT, settings=fast_settings("x"))


def steps(factory: sessionmaker[Session]) -> tuple[np.ndarray, np.ndarray]:
    plan = plan_row(factory, "h1", FIT_H + HOUR_S)
    x = np.array([s["t_in_c"] for s in plan.steps])
    u = np.array([[s["p_hp_kw"], s["p_bh_kw"]] for s in plan.steps])
    return x, u


def test_a_hold_is_the_target_for_its_window(fitted: sessionmaker[Session]) -> None:
    with fitted() as s:
        start_hold(s, building_id="h1", setpoint_c=24.0, start_ts=FIT_H, end_ts=FIT_H + 7 * HOUR_S,
                   actor="test")  # fmt: skip
        s.commit()
    out = cycle(fitted)
    assert out.source == "mpc" and out.reason.startswith("Hold at 24 °C active until")
    x, _ = steps(fitted)
    assert x[1:5].mean() > 23.0  # steps ending within the hold track 24 °C
    assert x[6:].max() < 23.0  # afterwards the plan optimises for the schedule again
    assert out.action["fallback_schedule"][0]["setpoint_c"] == 24.0


def test_away_ends_with_the_house_back_at_the_comfort_target(
    fitted: sessionmaker[Session],
) -> None:
    hour = FIT_H + HOUR_S
    with fitted() as s:
        b = s.get(Building, "h1")
        assert b is not None
        back = hour + 14 * HOUR_S  # the schedule's day target by then
        add_away(s, building_id="h1", setpoint_c=12.0, start_ts=hour - 48 * HOUR_S, end_ts=back,
                 actor="test", now_ts=hour - 48 * HOUR_S)  # fmt: skip
        s.commit()
    out = cycle(fitted)
    assert out.source == "mpc" and out.reason.startswith("Away until"), out.reason
    x, u = steps(fitted)
    k_back = 13  # step 13 ends at the return
    assert x[:10].max() < 18.0  # the house is left to cool while away
    # Warmer than the away target costs nothing, so it is pre-heated over the last away
    # hours (one-sided discomfort, controller.solver.one_sided) and near 21 °C on return.
    assert x[k_back - 3 : k_back].min() > x[:10].min() + 0.5
    assert x[k_back] > 20.5 and u[k_back - 3 : k_back + 1].sum() > 0


def test_a_day_night_tariff_shifts_heating_into_cheap_hours(
    fitted: sessionmaker[Session],
) -> None:
    hour = FIT_H + HOUR_S
    cycle(fitted)
    _, u_flat = steps(fitted)
    cheap = np.zeros(24, dtype=bool)
    cheap[:6] = True  # the next six hours are cheap
    with fitted() as s:
        store_prices(s, building_id="h1", now_ts=hour, actor="test", prices=[
            (hour + k * HOUR_S, 0.04 if cheap[k] else 0.45) for k in range(24)
        ])  # fmt: skip
        s.commit()
    out = cycle(fitted)
    assert out.source == "mpc" and "cheap price" in out.reason
    _, u = steps(fitted)
    share = u[cheap].sum() / max(u.sum(), 1e-9)
    share_flat = u_flat[cheap].sum() / max(u_flat.sum(), 1e-9)
    assert share >= share_flat


def test_cap_and_backup_lockout_in_the_stored_plan(fitted: sessionmaker[Session]) -> None:
    with fitted() as s:
        b = s.get(Building, "h1")
        assert b is not None
        b.power_cap_kw, b.bh_lockout_above_c, b.hp_min_kw = 2.0, -50.0, 0.8
        s.commit()
    out = cycle(fitted)
    assert out.source == "mpc"
    _, u = steps(fitted)
    assert (u.sum(1) <= 2.0 + 1e-6).all() and (u[:, 1] == 0).all()
    assert ((u[:, 0] == 0) | (u[:, 0] >= 0.8 - 1e-6)).all()
    assert "backup locked out" in out.reason


def test_stuck_indoor_readings_fall_back(fitted: sessionmaker[Session]) -> None:
    hour = FIT_H + HOUR_S
    with fitted() as s:
        rows = [(t, 20.25, -1.0 + 0.01 * i, 0.0, 1.0 * (i % 3 == 0), 0.0, False)
                for i, t in enumerate(range(hour - 7 * HOUR_S, hour, 300))]  # fmt: skip
        from sqlalchemy import delete

        from service.db.models import Telemetry

        s.execute(delete(Telemetry).where(Telemetry.building_id == "h1",
                                          Telemetry.ts >= hour - 7 * HOUR_S))  # fmt: skip
        add_samples(s, building_id="h1", samples=rows, received_ts=0)
        s.commit()
    out = cycle(fitted)
    assert out.source == "fallback" and out.learning["fallback_kind"] == "implausible-temperature"
    assert "stuck" in out.reason


def test_params_in_words_after_learning(fitted: sessionmaker[Session]) -> None:
    from service.api.routers.params import params_in_words
    from service.repo.params import latest_param_version

    cycle(fitted)
    with fitted() as s:
        v = latest_param_version(s, building_id="h1")
        assert v is not None
        words = params_in_words(s, v)
    assert words["learning"].startswith("learning: first fit on 95 hours of history")
    assert words["confidence"] is not None and set(words["confidence"]) == set(
        v.identifiability or {}
    ) - {"summary"}
    assert all(("±" in c) or ("bound" in c) or ("not determined" in c)
               for c in words["confidence"].values())  # fmt: skip
    assert words["summary"] == (v.identifiability or {})["summary"]
