"""Weather: TMY3 and EPW reading through pvlib, periodic interpolation, clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pvlib import iotools

from controller.sim.weather import (
    BUILTIN_WEATHER,
    WeatherError,
    WeatherYear,
    day_start_h,
    load_weather,
    read_epw,
    step_times_h,
)


@pytest.fixture(scope="module")
def greensboro() -> WeatherYear:
    return load_weather("greensboro")


def test_builtin_name_reads_the_pvlib_tmy3_file(greensboro: WeatherYear) -> None:
    data, meta = iotools.read_tmy3(str(BUILTIN_WEATHER["greensboro"]), map_variables=True)
    assert greensboro.hours == len(data) == 8760
    assert greensboro.utc_offset_h == meta["TZ"]
    assert_allclose(greensboro.t_out_c, data["temp_air"].to_numpy())
    assert_allclose(greensboro.ghi_wm2, data["ghi"].to_numpy())
    assert load_weather("GREENSBORO").name == "greensboro"


def test_interpolation_hits_the_hourly_values_at_their_conventional_times(
    greensboro: WeatherYear,
) -> None:
    i = np.arange(greensboro.hours)
    # Temperature is read at the end of hour i, irradiance is its mean, placed mid-hour.
    assert_allclose(greensboro.t_out_at(i + 1.0), greensboro.t_out_c)
    assert_allclose(greensboro.ghi_at(i + 0.5), greensboro.ghi_wm2)


def test_five_minute_values_lie_between_neighbouring_hours(greensboro: WeatherYear) -> None:
    t = step_times_h(20, 3)
    assert t.shape == (3 * 288,)
    assert_allclose(np.diff(t), 5.0 / 60.0)
    t_out = greensboro.t_out_at(t)
    lower = np.minimum(greensboro.t_out_at(np.floor(t)), greensboro.t_out_at(np.ceil(t)))
    upper = np.maximum(greensboro.t_out_at(np.floor(t)), greensboro.t_out_at(np.ceil(t)))
    assert np.all((t_out >= lower - 1e-12) & (t_out <= upper + 1e-12))
    assert np.all(greensboro.ghi_at(t) >= 0.0)


def test_the_year_wraps_around(greensboro: WeatherYear) -> None:
    t = step_times_h(365, 2)  # 31 December into 1 January
    assert_allclose(greensboro.t_out_at(t), greensboro.t_out_at(t - greensboro.hours))
    # Between the year's last reading (24:00 on 31 Dec) and its first (01:00 on 1 Jan).
    halfway = greensboro.t_out_at([greensboro.hours + 0.5])[0]
    assert_allclose(halfway, 0.5 * (greensboro.t_out_c[-1] + greensboro.t_out_c[0]))
    stamps = greensboro.timestamps([0.0, day_start_h(365) + 24.0 + 1.0])
    assert [s.isoformat() for s in stamps] == [
        "2023-01-01T00:00:00-05:00",
        "2024-01-01T01:00:00-05:00",
    ]


def _write_epw(path: Path, weather: WeatherYear) -> None:
    header = [
        "LOCATION,Test City,NC,USA,TMY3,723170,36.10,-79.95,-5.0,273.0",
        "DESIGN CONDITIONS,0",
        "TYPICAL/EXTREME PERIODS,0",
        "GROUND TEMPERATURES,0",
        "HOLIDAYS/DAYLIGHT SAVINGS,No,0,0,0",
        "COMMENTS 1,written by the test",
        "COMMENTS 2,",
        "DATA PERIODS,1,1,Data,Sunday,1/1,12/31",
    ]
    days_in_month = [31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31]
    months = np.repeat(np.arange(1, 13), np.array(days_in_month) * 24)
    days = np.concatenate([np.repeat(np.arange(1, n + 1), 24) for n in days_in_month])
    lines = []
    for i in range(weather.hours):
        fields = [1999, months[i], days[i], i % 24 + 1, 60, "A7A7"]
        fields += [weather.t_out_c[i], 0.0, 50, 101325, 0, 0, 300, weather.ghi_wm2[i], 0, 0]
        fields += [0] * 19
        lines.append(",".join(str(f) for f in fields))
    path.write_text("\n".join(header + lines) + "\n", encoding="utf-8")


def test_epw_file_reads_like_the_tmy3_it_was_written_from(
    tmp_path: Path, greensboro: WeatherYear
) -> None:
    path = tmp_path / "site.epw"
    _write_epw(path, greensboro)
    for year in (read_epw(path), load_weather(path)):
        assert year.utc_offset_h == -5.0
        assert_allclose(year.t_out_c, greensboro.t_out_c)
        assert_allclose(year.ghi_wm2, greensboro.ghi_wm2)


def test_unknown_names_and_unreadable_files_raise_weather_error(tmp_path: Path) -> None:
    with pytest.raises(WeatherError, match="neither a built-in name"):
        load_weather("atlantis")
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("not,a,weather\nfile\n", encoding="utf-8")
    with pytest.raises(WeatherError, match="TMY3"):
        load_weather(garbage)
    bad_epw = tmp_path / "bad.epw"
    bad_epw.write_text("LOCATION,x\n", encoding="utf-8")
    with pytest.raises(WeatherError, match="EPW"):
        load_weather(bad_epw)
    with pytest.raises(WeatherError, match="URL"):
        load_weather("https://example.org/weather.epw")


def test_implausible_series_and_periods_are_rejected() -> None:
    hours = np.arange(8760.0)
    good_t, good_ghi = 10 + 0 * hours, 0 * hours
    with pytest.raises(WeatherError, match="temperature"):
        WeatherYear("x", np.where(hours == 5, np.nan, good_t), good_ghi)
    with pytest.raises(WeatherError, match="irradiance"):
        WeatherYear("x", good_t, good_ghi + 9999.0)
    with pytest.raises(WeatherError, match="start_day"):
        day_start_h(0)
    with pytest.raises(WeatherError, match="days"):
        step_times_h(10, 0)
    with pytest.raises(WeatherError, match="whole number"):
        step_times_h(10, 0.001)
