"""The dashboard in a real browser: headless Debian Chromium driven by Playwright.

A real server (uvicorn in a thread on a free loopback port) serves a SQLite database
seeded like the demo building. The tests sign in as an operator and as a homeowner, check
that every chart draws its data, that the console stays clean, that the key never appears
in a URL, and that changing w_c on the page changes the stored value. Screenshots of each
page go to ``out/screenshots/`` (git-ignored) for review.

Playwright drives ``/usr/bin/chromium`` (never a downloaded browser); without it, or
without the ``playwright`` package, these tests skip and say why.
"""

from __future__ import annotations

import shutil
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
    auth_headers: int = 0


@pytest.fixture
def watched(browser: Any) -> Iterator[Watched]:
    context = browser.new_context(viewport={"width": 1280, "height": 900})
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
    events = page.locator("#events-table").inner_text()
    assert "solver did not converge" in events and "no-plan" in events
    assert not page.locator(".notice.forbidden").count()
    _shot(page, "2-building-operator")
    assert watched.errors == []
    _key_never_in_urls(watched, site)


def test_homeowner_sees_plan_and_sets_w_c(site: Site, watched: Watched) -> None:
    page = watched.page
    page.goto(f"{site.url}/dashboard")
    page.wait_for_selector("body[data-loaded='signin']")
    page.fill("#key", "bldg_0000_not-a-key")
    page.click("#signin-form button[type=submit]")
    page.wait_for_selector("#signin-error:has-text('does not know this key')")
    _sign_in(watched, site, "homeowner")
    page.wait_for_selector("body[data-loaded='building']")
    assert page.url.endswith(f"#/b/{site.seeded.building_id}")
    charts = _charts(page)
    assert set(charts) == {"plan"} and charts["plan"]["points"][0] == 24
    forbidden = page.locator(".notice.forbidden")
    assert forbidden.count() == 4  # KPIs, history, parameters, events: operator only
    assert "403" in forbidden.first.inner_text()
    plan_loads = sum("/plan" in u for u in watched.urls)
    page.fill("#wc-input", "0.55")
    page.click("#wc-save")
    page.wait_for_selector("#wc-status:has-text('Saved')")
    with site.app.state.sessionmaker() as session:
        building = get_building(session, building_id=site.seeded.building_id)
        assert building.w_c == pytest.approx(0.55)
        assert building.calibration_needed
    assert sum("/plan" in u for u in watched.urls) > plan_loads  # the plan was reloaded
    assert "Recalibration pending" in page.locator("#plan-text").inner_text()
    _shot(page, "3-building-homeowner")
    page.goto(f"{site.url}/dashboard#/b/empty")  # not this key's building
    page.wait_for_selector(".notice.forbidden:has-text('This key may not see this building')")
    # The only console errors are Chromium's notes on the refused key and the 403 answers.
    assert watched.errors and all("401" in e or "403" in e for e in watched.errors)
    _key_never_in_urls(watched, site)
