"""The history a building's cycle reads (service.cycle.storage.window): a steady-state building
reads only the newest hours its hour uses, and decides exactly as on the full history;
a building that needs a first fit or an initial recalibration, or whose stuck-reading
rule may depend on older hours, reads the full ``cycle_history_days``; the resample step
scans the same look-back.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from sqlalchemy import Engine, select, update
from sqlalchemy.orm import Session, sessionmaker

import service.cycle.storage.inputs as inputs_module
from controller.units import HOUR_S
from service.core.settings import Settings
from service.cycle.planning.batch import compute_many
from service.cycle.planning.config import agent_config
from service.cycle.scheduling.runner import run_cycle
from service.cycle.storage.bulk_inputs import refresh_chunk
from service.cycle.storage.inputs import CycleInputs, load_inputs_many
from service.cycle.storage.window import ambiguous_runs, steady_history_h
from service.cycle.timing import PhaseTimer
from service.db.engine import make_engine
from service.db.models import Building, TelemetryHourly
from service.db.session import make_sessionmaker
from tests.helpers.cycle import START, fast_settings, new_building, thermostat_samples
from tests.helpers.database import clone_building, raw_insert

DAYS = 10  # cycle_history_days: 240 h, more than a steady-state hour's 168 h
FIT = START + 96 * HOUR_S
HOUR = START + 216 * HOUR_S  # five days of hours learned since the first fit
STEADY = ("h1", "h2", "h6")
FULL = ("h3", "h4", "h5")


def _settings(url: str) -> Settings:
    return fast_settings(url, history_days=DAYS)


def _freeze(engine: Engine, building_id: str, start: int, end: int) -> None:
    """A thermostat whose hourly mean stopped changing in [start, end) (while the
    weather and the heating did)."""
    with engine.begin() as conn:
        conn.execute(
            update(TelemetryHourly)
            .where(
                TelemetryHourly.building_id == building_id,
                TelemetryHourly.hour_ts >= start,
                TelemetryHourly.hour_ts < end,
            )
            .values(t_in_c=19.25)
        )


@pytest.fixture
def fleet(db_url: str) -> Iterator[tuple[Engine, sessionmaker[Session], str]]:
    """h1 fitted at FIT with ten days of telemetry; clones: h2 as h1; h3 a frozen reading
    from before the short read into the online window; h4 initial calibration mode with
    changed weights; h6 a frozen reading that ends before the window; h5 never fitted."""
    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    samples = thermostat_samples(DAYS)
    new_building(factory, "h1", samples)
    first = run_cycle(factory, building_id="h1", at_ts=FIT, settings=_settings(db_url))
    assert first.source == "mpc", first.reason
    for b in ("h2", "h3", "h4", "h6"):
        clone_building(engine, "h1", b)
    new_building(factory, "h5", samples)
    _freeze(engine, "h3", HOUR - 190 * HOUR_S, HOUR - 90 * HOUR_S)
    _freeze(engine, "h6", HOUR - 190 * HOUR_S, HOUR - 150 * HOUR_S)
    with factory() as s:
        b4 = s.get(Building, "h4")
        assert b4 is not None
        b4.calibration_mode, b4.w_c = "initial", float(b4.w_c) * 2
        s.commit()
    yield engine, factory, db_url
    engine.dispose()


def _load(factory: sessionmaker[Session], settings: Settings) -> dict[str, CycleInputs]:
    with factory() as s:
        got, errors = load_inputs_many(
            s, building_ids=[*STEADY, *FULL], hour_ts=HOUR, settings=settings, timer=PhaseTimer()
        )
    assert not errors
    return got


def _full_starts(monkeypatch: pytest.MonkeyPatch, settings: Settings) -> None:
    """Every building read from the full look-back (the reference)."""
    full = HOUR - DAYS * 24 * HOUR_S

    def starts(buildings: Any, ids: Any, **_: Any) -> dict[str, int]:
        return dict.fromkeys(ids, full)

    monkeypatch.setattr(inputs_module, "history_starts", starts)


def test_steady_buildings_read_the_recent_hours_and_decide_as_on_the_full_history(
    fleet: tuple[Engine, sessionmaker[Session], str], monkeypatch: pytest.MonkeyPatch
) -> None:
    _, factory, url = fleet
    settings = _settings(url)
    short = _load(factory, settings)
    with monkeypatch.context() as m:
        _full_starts(m, settings)
        full = _load(factory, settings)
    n_short, n_full = steady_history_h(settings), DAYS * 24
    assert n_short == 168 < n_full
    for b in STEADY:
        assert len(short[b].history.hour_ts) == n_short, b
    for b in FULL:  # a refit, a recalibration, a never-fitted building; h3's frozen run
        assert len(short[b].history.hour_ts) == n_full, b
    for b in (*STEADY, *FULL):
        hs, hf = short[b].history, full[b].history
        k = len(hf.hour_ts) - len(hs.hour_ts)
        assert_array_equal(hs.hour_ts, hf.hour_ts[k:], err_msg=b)
        assert_array_equal(hs.missing, hf.missing[k:], err_msg=b)  # stuck hours included
        assert_array_equal(hs.values, hf.values[k:], err_msg=b)
        assert_array_equal(short[b].history_target_c, full[b].history_target_c[k:], err_msg=b)
        assert short[b].forecast.source == full[b].forecast.source, b
        assert_array_equal(short[b].forecast.t_out_c, full[b].forecast.t_out_c, err_msg=b)
        assert_array_equal(short[b].forecast.q_sol_wm2, full[b].forecast.q_sol_wm2, err_msg=b)
    # The frozen runs are stuck hours in both reads (h6's begins before the short read).
    assert full["h6"].history.missing[-n_short:][:18].all()
    assert full["h3"].history.missing[-96:][:5].all()
    cfg = agent_config(settings)
    kwargs = {"min_history_h": settings.cycle.min_history_h,
              "online_window_h": settings.cycle.online_window_h}  # fmt: skip
    ids = list(STEADY)
    got = compute_many([short[b] for b in ids], cfg, PhaseTimer(), **kwargs)
    ref = compute_many([full[b] for b in ids], cfg, PhaseTimer(), **kwargs)
    for b, d, r in zip(ids, got, ref, strict=True):
        assert d.error is None and r.error is None, (b, d.error, r.error)
        assert d.x_c is not None and r.x_c is not None
        assert d.u_kw is not None and r.u_kw is not None
        assert_allclose(d.x_c, r.x_c, rtol=1e-9, atol=1e-12, err_msg=b)
        assert_allclose(d.u_kw, r.u_kw, rtol=1e-9, atol=1e-12, err_msg=b)
        assert d.new_version is not None and r.new_version is not None
        assert d.new_version.reason == r.new_version.reason == "online-update+online-calibration"
        for name in ("theta_state", "theta_cost"):
            a, e = getattr(d.new_version, name), getattr(r.new_version, name)
            assert a.keys() == e.keys()
            assert_allclose([a[k] for k in a], [e[k] for k in a], rtol=1e-9, err_msg=b)
        assert d.learning["online_update"] == r.learning["online_update"], b
        assert d.new_version.learned_until_ts == r.new_version.learned_until_ts == HOUR - HOUR_S


def test_ambiguous_runs_are_the_runs_from_the_first_hour_into_the_needed_hours() -> None:
    t = np.array([[5.0, 5, 5, 5, 1, 2], [5, 5, 1, 2, 3, 4], [5, 5, 5, 5, 5, 5]])
    missing = np.zeros_like(t, dtype=bool)
    got = ambiguous_runs(t, missing, needed_h=3)  # the needed hours are 3, 4, 5
    assert got.tolist() == [True, False, True]
    missing[0, 0] = True  # a missing first hour starts no run
    assert ambiguous_runs(t, missing, needed_h=3).tolist() == [False, False, True]


def test_the_resample_scans_the_look_back_each_building_reads(
    fleet: tuple[Engine, sessionmaker[Session], str],
) -> None:
    _, factory, url = fleet
    settings = _settings(url)
    recent, old = HOUR - 100 * HOUR_S, HOUR - 200 * HOUR_S  # inside / outside the short read
    with factory() as s:
        for b in ("h2", "h4"):
            for hour in (recent, old):
                raw_insert(s, b, [(hour + 150, 30.0, 0.0, 0.0, 0.0, 0.0, False)], 4_000_000_000)
        s.commit()
    with factory() as s:
        got = refresh_chunk(s, ["h2", "h4"], hour_ts=HOUR, settings=settings, now_ts=HOUR)
        s.commit()
    assert got == {"h2": [recent], "h4": [old, recent]}
    with factory() as s:
        h = TelemetryHourly
        stmt = select(h.building_id, h.hour_ts, h.n_samples).where(h.hour_ts.in_([recent, old]))
        rows = {(b, hour): n for b, hour, n in s.execute(stmt)}
    assert rows[("h2", recent)] == rows[("h4", recent)] == rows[("h4", old)] == 13
    assert rows[("h2", old)] == 12  # not read by h2's steady-state hour: left for a full read
