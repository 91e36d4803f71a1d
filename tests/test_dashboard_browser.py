"""The dashboard in a real browser: headless Debian Chromium driven by Playwright.

A real server (uvicorn in a thread on a free loopback port) serves a SQLite database
seeded like the demo building. The tests sign in as an operator and as a homeowner, check
that every chart draws its data, that the console stays clean, that the key never appears
in a URL, and that the homeowner's page (its own: no operator-only card) changes w_c, the
hold, away periods and the comfort band in the database, and shows °F when asked.
Screenshots of each page go to ``out/screenshots/`` (git-ignored) for review.

Playwright drives ``/usr/bin/chromium`` (never a downloaded browser); without it, or
without the ``playwright`` package, these tests skip and say why.
"""

from __future__ import annotations

import json
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import pytest
import uvicorn

from service.api.app import create_app
from service.core.settings import Settings
from service.repo.buildings import create_building, get_building
from service.repo.keys import create_key
from tests.helpers.dashboard import Seeded, seed_demo_like

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
SHOTS = Path(__file__).resolve().parents[1] / "out" / "screenshots"
TIMEOUT_MS = 15_000

sync_api = pytest.importorskip(
    "playwright.sync_api", reason="the dev extra's `playwright` package is not installed"
)
if not CHROMIUM.exists():
    pytest.skip(
        f"{CHROMIUM} is missing: `make test` installs Debian's chromium when run as root "
        "with apt-get; elsewhere run `apt-get install chromium`",
        allow_module_level=True,
    )
pytestmark = pytest.mark.slow


@dataclass
class Site:
    url: str
    settings: Settings
    seeded: Seeded
    keys: dict[str, str]
    app: Any = field(repr=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> Iterator[Site]:
    db = tmp_path_factory.mktemp("dashboard") / "dashboard.db"
    shutil.copyfile(sqlite_template, db)
    settings = Settings(database_url=f"sqlite:///{db}", log_level="warning")
    app = create_app(settings)
    with app.state.sessionmaker() as session:
        seeded = seed_demo_like(session)
        create_building(session, building_id="empty", name="No data yet", timezone="UTC",
                        p_hp_max_kw=2.0, p_bh_max_kw=0.0)  # fmt: skip
        keys = {}
        for role, building in [("operator", None), ("homeowner", seeded.building_id)]:
            _, keys[role] = create_key(session, role=role, building_id=building)
        session.commit()
    port = _free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="none")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
        time.sleep(0.05)
    yield Site(f"http://127.0.0.1:{port}", settings, seeded, keys, app)
    server.should_exit = True
    thread.join(timeout=10)
    app.state.engine.dispose()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS, headless=True)
        yield b
        b.close()


@dataclass
class Watched:
    page: Any
    errors: list[str] = field(default_factory=list)
    urls: list[str] = field(default_factory=list)
    refused: list[tuple[int, str]] = field(default_factory=list)  # (status, url) of 4xx/5xx
    auth_headers: int = 0


@pytest.fixture
def watched(browser: Any) -> Iterator[Watched]:
    context = browser.new_context(viewport={"width": 1280, "height": 900}, timezone_id="UTC")
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    w = Watched(page)

    def on_request(request: Any) -> None:
        w.urls.append(request.url)
        if request.headers.get("authorization", "").startswith("Bearer "):
            w.auth_headers += 1

    page.on("console", lambda m: w.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda exc: w.errors.append(f"uncaught: {exc}"))
    page.on("request", on_request)
    page.on("response", lambda r: w.refused.append((r.status, r.url)) if r.status >= 400 else None)
    yield w
    context.close()


def _shot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def _sign_in(w: Watched, site: Site, role: str) -> None:
    page = w.page
    page.goto(f"{site.url}/dashboard")
    page.wait_for_selector("body[data-loaded='signin']")
    page.fill("#key", site.keys[role])
    page.click("#signin-form button[type=submit]")


def _charts(page: Any) -> dict[str, dict[str, Any]]:
    """Per registered uPlot chart: points per series and its canvas size."""
    script = """() => Object.fromEntries(Object.entries(window.bldgctlCharts).map(([name, u]) => {
        const canvas = u.root.querySelector("canvas");
        return [name, {
            points: u.data.slice(1).map(s => s.filter(v => v !== null && v !== undefined).length),
            x: u.data[0].length, width: canvas.width, height: canvas.height,
        }];
    }))"""
    charts: dict[str, dict[str, Any]] = page.evaluate(script)
    return charts


def _only_the_missing_savings_failed(w: Watched) -> None:
    """The console's only errors are the 404s of the savings endpoint this daemon lacks."""
    assert all("404" in e for e in w.errors), w.errors
    assert all(status == 404 and "/savings?" in url for status, url in w.refused), w.refused


def _key_never_in_urls(w: Watched, site: Site) -> None:
    for key in site.keys.values():
        assert not any(key in url for url in w.urls)
    assert w.auth_headers > 0


def test_operator_fleet_and_building(site: Site, watched: Watched) -> None:
    page = watched.page
    page.goto(f"{site.url}/dashboard")
    page.wait_for_selector("body[data-loaded='signin']")
    _shot(page, "0-sign-in")
    _sign_in(watched, site, "operator")
    page.wait_for_selector("body[data-loaded='fleet']")
    row = page.locator("#fleet-table tr[data-building='demo']")
    assert "fresh" in row.inner_text() and "mpc" in row.inner_text()
    assert "no data" in page.locator("#fleet-table tr[data-building='empty']").inner_text()
    _shot(page, "1-fleet")
    row.locator("a").click()
    page.wait_for_selector("body[data-loaded='building']")
    charts = _charts(page)
    expected = {"plan", "history-temperature", "history-power", "theta-cost"}
    expected |= {f"param-{n}" for n in ("C", "R_m", "R_out", "T_m", "eta", "alpha")}
    assert expected <= set(charts)
    for name, chart in charts.items():
        assert chart["width"] > 200 and chart["height"] > 100, name
        assert chart["points"][0] > 0, name
    assert charts["history-temperature"]["x"] == 7 * 24
    assert charts["history-temperature"]["points"][0] > 3 * 24  # indoor: days of data
    assert charts["history-power"]["points"][1] > 3 * 24  # stacked heat pump + backup
    assert charts["param-C"]["x"] == site.seeded.versions
    assert page.locator(".kpi[data-kpi='since the first data']").inner_text().count("$") >= 1
    assert "not identified" in page.locator(".param[data-param='eta']").inner_text()
    eta = page.locator(".param[data-param='eta']").inner_text()
    assert "efficiency of the backup heater" in eta
    # Indoor and target on their own axis, outdoor on another.
    scales = page.evaluate(
        "() => window.bldgctlCharts['history-temperature'].series.slice(1).map(s => s.scale)"
    )
    assert scales == ["in", "in", "out"]
    assert page.locator("#plan-reason").inner_text().startswith("Why: ")
    # The month's savings card: the report, or that the month has no data yet; no error.
    page.wait_for_selector("#savings-headline, #savings-none")
    assert not page.locator("#savings-box .notice.error, #savings-unavailable").count()
    events = page.locator("#events-table").inner_text()
    assert "solver did not converge" in events and "no-plan" in events
    assert not page.locator(".notice.forbidden").count()
    _shot(page, "2-building-operator")
    _only_the_missing_savings_failed(watched)
    _key_never_in_urls(watched, site)


OPERATOR_ONLY_PATHS = ("/telemetry", "/kpis", "/params", "/events", "/fleet")


def _local(ts: int) -> str:
    """``datetime-local`` text of ``ts`` in the browser's zone (the context runs in UTC)."""
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M")


def test_homeowner_page_is_the_homes_own(site: Site, watched: Watched) -> None:
    page = watched.page
    page.goto(f"{site.url}/dashboard")
    page.wait_for_selector("body[data-loaded='signin']")
    page.fill("#key", "bldg_0000_not-a-key")
    page.click("#signin-form button[type=submit]")
    page.wait_for_selector("#signin-error:has-text('does not know this key')")
    _sign_in(watched, site, "homeowner")
    page.wait_for_selector("body[data-loaded='home']")
    bid = site.seeded.building_id
    assert page.url.endswith(f"#/b/{bid}")
    # No card the key cannot use: no 403 on the page, no operator-only endpoint asked.
    assert not page.locator(".notice.forbidden").count()
    api_urls = [u for u in watched.urls if "/v1/" in u]
    assert api_urls and not [u for u in api_urls if any(x in u for x in OPERATOR_ONLY_PATHS)]
    charts = _charts(page)
    assert set(charts) == {"plan"} and charts["plan"]["points"][0] == 24
    # Now: indoor (the newest sample), setpoint and the reason, also for an MPC plan.
    assert "°C" in page.locator("#now-indoor").inner_text()
    assert page.locator("#now-reason").inner_text() == "Why: mpc plan (seeded)"
    assert "bldgctl's plan" in page.locator("#now-mode").inner_text()
    page.wait_for_selector("#savings-headline, #savings-none")
    assert not page.locator("#savings-unavailable").count()
    _shot(page, "3-home-celsius")

    # The price of discomfort.
    plan_loads = sum("/plan" in u for u in watched.urls)
    page.fill("#wc-input", "0.55")
    page.click("#wc-save")
    page.wait_for_selector("#wc-status:has-text('Saved')")
    with site.app.state.sessionmaker() as session:
        building = get_building(session, building_id=bid)
        assert building.w_c == pytest.approx(0.55) and building.calibration_needed
    assert sum("/plan" in u for u in watched.urls) > plan_loads  # the plan was reloaded

    # The comfort band (a homeowner setting), in °C.
    page.fill("#band-input", "0.5")
    page.click("#band-save")
    page.wait_for_selector("#band-status:has-text('Saved')")
    with site.app.state.sessionmaker() as session:
        assert get_building(session, building_id=bid).comfort_band_c == pytest.approx(0.5)

    # A hold: the answer switches to it at once, and it can be ended.
    now = int(time.time())
    page.fill("#hold-setpoint", "22.5")
    page.fill("#hold-until", _local(now + 3 * 3600))
    page.click("#hold-save")
    page.wait_for_selector("#hold-active")
    assert "22.5 °C" in page.locator("#hold-active").inner_text()
    page.wait_for_selector("#now-mode:has-text('your hold')")
    assert "hold at 22.5 °C" in page.locator("#now-reason").inner_text()

    # An away period, listed once saved.
    page.fill("#away-start", _local(now + 2 * 86400))
    page.fill("#away-end", _local(now + 5 * 86400))
    page.fill("#away-setpoint", "15")
    page.click("#away-save")
    page.wait_for_selector("#away-table")
    with site.app.state.sessionmaker() as session:
        from service.repo.home import list_away

        rows = list_away(session, building_id=bid, after_ts=now)
        assert [r.setpoint_c for r in rows] == [15.0]
        assert abs(rows[0].start_ts - (now + 2 * 86400)) < 60

    # The comfort floor and the schedule: the page shows the controls and says what the
    # daemon answered, whether or not it has those settings yet.
    page.fill("#floor-input", "17")
    page.click("#floor-save")
    page.wait_for_selector("#floor-status:has-text('aved')")  # Saved / Not saved
    inputs = page.locator("#schedule-grid input")
    assert inputs.count() == 24
    page.click("#schedule-save")
    page.wait_for_selector("#schedule-status:has-text('aved')")
    _shot(page, "4-home-controls")

    # °F on the page, kept across a reload; the API stays °C.
    page.select_option("#unit-select", "°F")
    page.wait_for_selector("#now-setpoint:has-text('°F')")
    assert "72.5 °F" in page.locator("#hold-active").inner_text()  # 22.5 °C
    assert "°F" in page.locator("#now-reason").inner_text()
    first_hour = float(page.locator("#schedule-grid input").first.input_value())
    with site.app.state.sessionmaker() as session:
        sched = get_building(session, building_id=bid).comfort_schedule_c
    assert first_hour == pytest.approx(sched[0] * 1.8 + 32, abs=0.06)
    page.fill("#band-input", "1.8")  # ± 1.8 °F = ± 1 °C
    page.click("#band-save")
    page.wait_for_selector("#band-status:has-text('1.8 °F')")
    with site.app.state.sessionmaker() as session:
        assert get_building(session, building_id=bid).comfort_band_c == pytest.approx(1.0)
    page.reload()
    page.wait_for_selector("body[data-loaded='home']")
    assert "°F" in page.locator("#now-indoor").inner_text()
    page.click("#hold-end")
    page.wait_for_selector("#hold-none")
    _shot(page, "5-home-fahrenheit")
    page.select_option("#unit-select", "°C")

    page.goto(f"{site.url}/dashboard#/b/empty")  # not this key's building
    page.wait_for_selector(".notice.forbidden:has-text('This key may not see this building')")
    # The only console errors are Chromium's notes on the refused key, the missing
    # savings endpoint (404), the daemon's refusals of settings it lacks and the 403.
    assert watched.errors and all(
        any(c in e for c in ("401", "403", "404", "422")) for e in watched.errors
    )
    # 404: no savings endpoint here, or no hold in force; 403/422: a setting this daemon
    # does not let a homeowner change (yet), or another building.
    allowed = [(401, "/whoami"), (403, "/empty/"), (404, "/savings?"), (404, "/hold"),
               (422, "/v1/buildings/demo"), (403, "/v1/buildings/demo")]  # fmt: skip
    assert all(
        any(status == c and part in url for c, part in allowed) for status, url in watched.refused
    ), watched.refused
    _key_never_in_urls(watched, site)


# A test double of the savings endpoint (another branch builds it): the shape its
# contract names, served by route interception, to check that the page shows it.
FAKE_SAVINGS = {
    "building_id": "demo", "period": "month", "currency": "USD",
    "method": "calibrated simulation of the previous thermostat (IPMVP Option D)",
    "periods": [{
        "start": "2026-12-01T00:00:00-05:00", "end": "2027-01-01T00:00:00-05:00",
        "phase": "controlled", "bill_usd": 81.25, "energy_kwh": 541.7, "backup_kwh": 12.0,
        "discomfort_degc_h": 3.5,
        "baseline": {"bill_usd": 97.1, "energy_kwh": 647.3, "backup_kwh": 40.2,
                     "discomfort_degc_h": 6.0},
        "savings_usd": 15.85, "savings_pct": 16.3, "savings_pct_band": [12.1, 20.4],
    }],
    "totals": {},
}  # fmt: skip


def test_homeowner_page_shows_the_savings(site: Site, watched: Watched) -> None:
    page = watched.page
    asked: list[str] = []

    def fake(route: Any) -> None:
        asked.append(route.request.url)
        route.fulfill(status=200, content_type="application/json", body=json.dumps(FAKE_SAVINGS))

    page.route("**/v1/buildings/*/savings?*", fake)
    _sign_in(watched, site, "homeowner")
    page.wait_for_selector("body[data-loaded='home']")
    page.wait_for_selector("#savings-headline")
    assert "You saved $15.85 (16.3 %)" in page.locator("#savings-headline").inner_text()
    assert "between 12.1 and 20.4 %" in page.locator("#savings-headline").inner_text()
    table = page.locator("#savings-table").inner_text()
    assert "$81.25" in table and "without bldgctl: $97.10" in table
    assert "Option D" in page.locator("#month").inner_text()
    # It asks for this month, by months, from the month's start in the building's zone.
    query = parse_qs(urlparse(asked[0]).query)
    assert query["period"] == ["month"]
    assert query["from"][0].endswith("-01T00:00:00-05:00") or query["from"][0].endswith(
        "-01T00:00:00-04:00"
    )
    _shot(page, "6-home-savings")
    # Console errors: only the 404 of GET …/hold (no hold in force).
    assert all("404" in e for e in watched.errors)
    assert all(s == 404 and url.endswith("/hold") for s, url in watched.refused), watched.refused
