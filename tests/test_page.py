"""Browser tests of the joystick page (roverd/web/) in Debian's headless Chromium through Playwright for Python.

No browser is downloaded: Playwright drives /usr/bin/chromium. These tests run the page against
tests/page_fixture_server.py (a fake rover speaking the /api/ws contract); `drive_page()` only looks at what the
page itself sees, so the same helper drives the real daemon:

    with DaemonProcess(["-m", "roverd", "run", "--port", "0"]) as d:      # see test_page_drives_the_daemon
        drive_page(page, d.url(), d.token(), screenshot=ARTIFACTS / "page-daemon.png")

Screenshots land in test-artifacts/page.png (mid-drive) and test-artifacts/page-phone.png; the two after a
20-minute drive (page-1280x800.png, page-390x844.png) go to test-artifacts/ too, or to the folder named by
ROVERD_SCREENSHOTS (`ROVERD_SCREENSHOTS=docs/img pytest tests/test_page.py` refreshes the ones in the docs).

No test reaches the internet: map tiles are answered by Playwright routes (a generated PNG, or a failure).
"""

from __future__ import annotations

import io
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.daemon import DaemonProcess
from tests.page_fixture_server import FixtureServer

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
SEND_RATE_HZ = 20.0
STOPPED_MPS = 0.05  # |odom.vx| below this counts as stopped
TILE_HOST = "https://tile.openstreetmap.org/"
TILE_RGB = (170, 211, 223)  # the generated tile's colour (OSM's water blue), told apart from the grid's near-white
TWENTY_MINUTES_S = 20 * 60.0
# A map pixel that is "plain": the canvas background or the grid (light and nearly grey). Sampled every 7th pixel.
PLAIN_FRACTION_JS = """() => {
  const c = document.getElementById('map'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let plain = 0, n = 0;
  for (let i = 0; i < d.length; i += 4 * 7) {
    n += 1;
    const r = d[i], g = d[i + 1], b = d[i + 2], a = d[i + 3], lo = Math.min(r, g, b), hi = Math.max(r, g, b);
    if (a === 0 || (lo >= 225 && hi - lo <= 12)) plain += 1;
  }
  return plain / n;
}"""
TILE_FRACTION_JS = """([r0, g0, b0]) => {
  const c = document.getElementById('map'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let hit = 0, n = 0;
  for (let i = 0; i < d.length; i += 4 * 7) {
    n += 1;
    if (Math.abs(d[i] - r0) < 6 && Math.abs(d[i + 1] - g0) < 6 && Math.abs(d[i + 2] - b0) < 6) hit += 1;
  }
  return hit / n;
}"""


def _unavailable(message: str) -> None:
    """Skip, except under CI=true where a missing browser or Playwright is a failure."""
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(autouse=True)
def _fail_on_leaked_tasks() -> None:
    """Overrides conftest's async leaked-task check for this module: these tests are synchronous and own no tasks,
    and Playwright's sync API keeps its own event loop running in this thread, so pytest-asyncio cannot start one."""


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium, headless, through Playwright (each launch gets a fresh temporary profile)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed (.venv/bin/pip install playwright; no browser download needed)")
    if not CHROMIUM.exists():
        _unavailable(f"{CHROMIUM} is missing (apt-get install chromium)")
    pw = sync_playwright().start()
    try:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()
    finally:
        pw.stop()


@pytest.fixture(scope="module")
def server() -> Iterator[FixtureServer]:
    """The page's files and a fake rover on an ephemeral loopback port."""
    s = FixtureServer(token="page-test-token")
    s.start()
    try:
        yield s
    finally:
        s.stop()


def _tile_png() -> bytes:
    """A 256 px map tile: flat TILE_RGB with a darker 1 px border (what the route answers for every tile)."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (256, 256), TILE_RGB)
    ImageDraw.Draw(img).rectangle((0, 0, 255, 255), outline=(120, 160, 175))
    out = io.BytesIO()
    img.save(out, format="PNG")
    return out.getvalue()


@dataclass
class TileServer:
    """Playwright's stand-in for tile.openstreetmap.org: answers with a generated PNG, or fails when told to."""

    failing: bool = False
    requests: list[tuple[str, str | None]] = field(default_factory=list)  # (url, Referer)

    def install(self, context: Any) -> None:
        png = _tile_png()

        def handle(route: Any) -> None:
            self.requests.append((route.request.url, route.request.headers.get("referer")))
            if self.failing:
                route.fulfill(status=503, body="tile server down", headers={"Access-Control-Allow-Origin": "*"})
            else:
                route.fulfill(status=200, body=png, content_type="image/png",
                              headers={"Access-Control-Allow-Origin": "*", "Cache-Control": "max-age=600"})

        context.route(TILE_HOST + "**", handle)

    def zxy(self) -> list[tuple[int, int, int]]:
        """The (z, x, y) of every tile asked for, in order."""
        out = []
        for url, _ in self.requests:
            z, x, y = url[len(TILE_HOST):].removesuffix(".png").split("/")
            out.append((int(z), int(x), int(y)))
        return out


@pytest.fixture
def tiles() -> TileServer:
    return TileServer()


@pytest.fixture
def page_problems() -> list[str]:
    """Uncaught page errors, console errors and requests that left the daemon, seen by the `page` fixture."""
    return []


@pytest.fixture
def page(browser: Any, server: FixtureServer, page_problems: list[str], tiles: TileServer) -> Iterator[Any]:
    """A desktop-sized page in a fresh context; fails the test on any page error, console error or request that
    goes neither to the daemon nor to the (routed) tile server."""
    server.reset()
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    tiles.install(context)
    p = context.new_page()
    _watch(p, server.base_url, page_problems)
    try:
        yield p
        assert p.evaluate("roverdPage.errors().count") == 0, p.evaluate("roverdPage.errors().last")
        assert page_problems == []
    finally:
        context.close()


def _watch(p: Any, base_url: str, problems: list[str]) -> None:
    """Note page errors, console errors and requests to anything but the daemon at base_url and the tile host."""
    p.on("pageerror", lambda err: problems.append(f"page error: {err}"))
    p.on("console", lambda m: problems.append(f"console {m.type}: {m.text} at {m.location.get('url')}")
         if m.type == "error" else None)
    p.on("request", lambda r: None if r.url.startswith((base_url, "ws://127.0.0.1", "data:", TILE_HOST))
         else problems.append(f"request off the daemon: {r.url}"))


# ---------------------------------------------------------------------------------------------------- helpers
def _state(page: Any) -> dict[str, Any]:
    doc = page.evaluate("roverdPage.state()")
    assert isinstance(doc, dict), "no state document received"
    return doc


def _odom_pose(page: Any) -> tuple[float, float, float]:
    odom = _state(page)["odom"]
    return float(odom["x"]), float(odom["y"]), float(odom["yaw"])


def _forward_m(start: tuple[float, float, float], end: tuple[float, float, float]) -> float:
    """How far (m) the rover went along the heading it had at start (odom frames need not have x forward)."""
    return (end[0] - start[0]) * math.cos(start[2]) + (end[1] - start[1]) * math.sin(start[2])


def _odom(page: Any, key: str) -> float:
    return float(_state(page)["odom"][key])


def _wait_stopped(page: Any, timeout_s: float = 3.0) -> None:
    page.wait_for_function(f"() => Math.abs(roverdPage.state()?.odom?.vx ?? 1) < {STOPPED_MPS}",
                           timeout=timeout_s * 1000)


def _shown(page: Any, predicate_js: str, timeout_ms: float = 2000) -> None:
    """Wait until the page's DOM satisfies predicate_js (a JS function of no arguments): the page renders a state
    on its next frames, not at once. On a timeout this returns all the same: the caller's assertions, which check
    what the predicate waits for, then say what the page showed instead."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(predicate_js, timeout=timeout_ms)
    except PlaywrightTimeout:
        pass


def _text_js(selector: str) -> str:
    return f"document.querySelector({selector!r}).innerText"


def _joy_geometry(page: Any) -> tuple[float, float, float]:
    """Joystick pad centre (CSS px) and the knob's travel radius (px)."""
    box = page.locator("#joy").bounding_box()
    knob = page.locator("#knob").bounding_box()
    assert box is not None and knob is not None
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2, box["width"] / 2 - knob["width"] / 2


def _sent(page: Any, kind: str, after_ms: float, before_ms: float = math.inf) -> list[dict[str, Any]]:
    return [m for m in page.evaluate("roverdPage.sent()")
            if m["type"] == kind and after_ms <= m["at_ms"] <= before_ms]


def _now_ms(page: Any) -> float:
    return float(page.evaluate("performance.now()"))


@dataclass
class DriveResult:
    """What drive_page measured (page clock for the page-side numbers, time.monotonic for the server side)."""

    joy_hold_start_s: float
    joy_hold_end_s: float
    joy_send_rate_hz: float
    joy_forward_m: float
    joy_linear_mps: float
    stop_after_release_s: float
    turn_yaw_gain_rad: float
    estop_drift_m: float
    key_forward_m: float


def drive_page(
    page: Any, base_url: str, token: str, hold_s: float = 1.5, screenshot: Path | None = None
) -> DriveResult:
    """Open the page with the token and drive it like a user (joystick, e-stop, keys); asserts what a user sees.

    screenshot: where to save a PNG taken mid-turn, joystick held (its folder is created).
    """
    page.goto(f"{base_url.rstrip('/')}/#token={token}")
    page.wait_for_function("() => roverdPage.connection() === 'live' && roverdPage.state() !== null", timeout=10_000)
    assert "token" not in page.evaluate("location.href"), "the token must leave the address bar"
    page.evaluate("""() => { window.__drive = [];
        roverdPage.onState(s => window.__drive.push({at: performance.now(), vx: s?.odom?.vx, x: s?.odom?.x,
                                                     t: s?.t, req: s?.drive?.request?.linear_mps})); }""")
    max_speed = float(page.evaluate("roverdPage.settings().maxSpeed"))
    _wait_stopped(page)
    cx, cy, radius = _joy_geometry(page)

    # 1. joystick straight up, past the rim: full forward at the max-speed slider's value
    start = _odom_pose(page)
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx, cy - 1.3 * radius, steps=4)
    hold_start_s, hold_start_ms = time.monotonic(), _now_ms(page)
    page.wait_for_timeout(hold_s * 1000)
    hold_end_s, hold_end_ms = time.monotonic(), _now_ms(page)
    joy_forward_m = _forward_m(start, _odom_pose(page))
    held = [m for m in _sent(page, "cmd_vel", hold_start_ms, hold_end_ms) if m["linear"] > 0]
    assert len(held) >= 2, "no forward cmd_vel while the joystick was held"
    rate_hz = (len(held) - 1) / ((held[-1]["at_ms"] - held[0]["at_ms"]) / 1000)
    assert 0.6 * SEND_RATE_HZ <= rate_hz <= 1.4 * SEND_RATE_HZ, f"cmd_vel at {rate_hz:.1f} Hz while held"
    assert all(abs(m["linear"] - max_speed) < 0.01 and abs(m["angular"]) < 1e-6 for m in held), held[:3]
    assert joy_forward_m > 0.3 * max_speed * hold_s, f"the rover went only {joy_forward_m:.3f} m forward"

    # 2. release: a zero goes out at once and the rover stops
    page.mouse.up()
    _wait_stopped(page)
    zeros = [m for m in _sent(page, "cmd_vel", hold_end_ms) if m["linear"] == 0 and m["angular"] == 0]
    assert zeros, "releasing the joystick sent no zero cmd_vel"
    released_ms = zeros[0]["at_ms"]
    log = page.evaluate("window.__drive")
    stopped = next(i for i, e in enumerate(log) if e["at"] >= released_ms and abs(e["vx"]) < STOPPED_MPS)
    stop_s = (log[stopped]["at"] - released_ms) / 1000
    # The rover's own stop, on the daemon's clock: from the last state before the one that carries the zero
    # request (the zero arrived after it) to the first one at rest. The page's view adds the WebSocket both
    # ways, which a machine whose other core runs another test stretches; that end-to-end stop gets 1 s.
    # The stop itself is 0.36 s on virtual time (test_drive_sim's zero-command test holds it to 0.5 s); here
    # the daemon, its simulator and Chromium share two cores with the other test worker, and a preempted
    # simulator step or state push showed it as 0.50-0.62 s: the wall clock gets 0.75 s.
    zero = next((i for i, e in enumerate(log) if e["at"] >= released_ms and e.get("req") == 0), None)
    if zero is not None and zero > 0 and log[stopped].get("t") is not None:
        daemon_stop_s = log[stopped]["t"] - log[zero - 1]["t"]
        assert daemon_stop_s <= 0.75, (f"stopped {daemon_stop_s:.2f} s after the daemon had the zero",
                                       log[zero - 1:stopped + 1])
        assert stop_s <= 1.0, f"the page saw the stop {stop_s:.2f} s after release"
    else:  # a rover without the drive block: the page's view alone
        assert stop_s <= 0.5, f"stopped {stop_s:.2f} s after release"
    page.wait_for_timeout(300)
    assert not [m for m in _sent(page, "cmd_vel", released_ms + 1) if m["linear"] or m["angular"]], \
        "motion commands after release"

    # 3. joystick up and to the left: forward and counter-clockwise (REP-103: positive angular, yaw grows)
    yaw0 = _odom(page, "yaw")
    t_ms = _now_ms(page)
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx - 0.6 * radius, cy - 0.8 * radius, steps=3)
    page.wait_for_timeout(700)
    if screenshot is not None:
        screenshot.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(screenshot))
    page.wait_for_timeout(300)
    page.mouse.up()
    turning = [m for m in _sent(page, "cmd_vel", t_ms) if m["linear"] or m["angular"]]
    assert turning and all(m["linear"] > 0 and m["angular"] > 0 for m in turning[1:]), turning[:3]
    _wait_stopped(page)
    dyaw = _odom(page, "yaw") - yaw0
    turn_yaw_gain = math.atan2(math.sin(dyaw), math.cos(dyaw))  # heading west, yaw wraps at +-pi
    assert turn_yaw_gain > 0.2, f"yaw changed {turn_yaw_gain:.3f} rad turning left"

    # 4. e-stop while W is held: the rover stops, stays stopped, the button offers the release
    page.keyboard.down("w")
    page.wait_for_function("() => (roverdPage.state()?.odom?.vx ?? 0) > 0.1", timeout=3000)
    t_estop_ms = _now_ms(page)
    page.click("#estop")
    page.wait_for_function("() => roverdPage.state()?.safety?.estop === true", timeout=2000)
    _wait_stopped(page, 1.0)
    latched = _odom_pose(page)
    page.wait_for_timeout(800)
    now = _odom_pose(page)
    estop_drift_m = math.hypot(now[0] - latched[0], now[1] - latched[1])
    assert estop_drift_m < 0.02, f"moved {estop_drift_m:.3f} m while e-stopped with W held"
    doc = _state(page)
    assert doc["mode"] == "estop" and doc["safety"]["estop"] is True
    assert page.inner_text("#estop").strip() == "RELEASE E-STOP"
    assert page.get_attribute("#s-estop", "data-on") == "true"
    assert "released" not in page.inner_text("#notice")
    assert [m for m in page.evaluate("roverdPage.sent()") if m["type"] == "estop" and m["at_ms"] >= t_estop_ms][0][
        "engaged"] is True
    estop_sent_ms = next(m["at_ms"] for m in _sent(page, "estop", t_estop_ms))
    assert not [m for m in _sent(page, "cmd_vel", estop_sent_ms + 1) if m["linear"] or m["angular"]], \
        "the page kept commanding motion during the e-stop"
    page.keyboard.up("w")
    page.click("#estop")
    page.wait_for_function("() => roverdPage.state()?.safety?.estop === false", timeout=2000)
    page.wait_for_function("() => document.getElementById('estop').textContent.trim() === 'E-STOP'", timeout=1000)

    # 5. keyboard W drives again once released, and stops on key up
    start = _odom_pose(page)
    page.keyboard.down("w")
    page.wait_for_timeout(1000)
    page.keyboard.up("w")
    _wait_stopped(page)
    key_forward_m = _forward_m(start, _odom_pose(page))
    assert key_forward_m > 0.2 * max_speed, f"W moved the rover only {key_forward_m:.3f} m forward"
    return DriveResult(hold_start_s, hold_end_s, rate_hz, joy_forward_m, held[0]["linear"], stop_s, turn_yaw_gain,
                       estop_drift_m, key_forward_m)


# ---------------------------------------------------------------------------------------------------- tests
def test_page_drives_the_daemon(browser: Any) -> None:
    """The Done-when: the real `roverd run` (built-in simulator) driven from the page in Chromium."""
    with DaemonProcess(["-m", "roverd", "run", "--port", "0"]) as daemon:
        base_url, token = daemon.url(), daemon.token()
        context = browser.new_context(viewport={"width": 1280, "height": 800})
        TileServer().install(context)  # the simulator's GPS gives the map a datum: tiles from the route, not the net
        try:
            page = context.new_page()
            errors: list[str] = []
            _watch(page, base_url, errors)
            result = drive_page(page, base_url, token, screenshot=ARTIFACTS / "page-daemon.png")
            # drive_page holds the stop to its bounds (the daemon's own stop, and the page's view of it)
            print(f"page on the daemon: stopped {result.stop_after_release_s:.3f} s after release")
            assert page.evaluate("roverdPage.errors().count") == 0
            assert errors == []
            assert page.inner_text("#l-arduino").startswith("connected")
            # the daemon stops: the page must not go on calling the Arduino connected
            daemon.stop()
            page.wait_for_function("() => roverdPage.connection() !== 'live'", timeout=5000)
            _shown(page, f"() => {_text_js('#l-arduino')}.startsWith('unknown')")
            assert page.inner_text("#l-arduino").startswith("unknown")
            assert page.get_attribute("#h-arduino-dot", "data-state") == "unknown"
            # Chromium logs the refused reconnects on the console: expected now, nothing else is
            assert all("WebSocket" in e or "ERR_CONNECTION_REFUSED" in e for e in errors), errors
        finally:
            context.close()


def test_page_drives_fake_rover_and_latches_estop(page: Any, server: FixtureServer) -> None:
    result = drive_page(page, server.base_url, server.token, screenshot=ARTIFACTS / "page.png")
    # what arrived at the server during the joystick hold: forward commands at ~20 Hz
    held = [r for r in server.received("cmd_vel", result.joy_hold_start_s)
            if r.t_s <= result.joy_hold_end_s and r.msg["linear"] > 0]
    rate_hz = (len(held) - 1) / (held[-1].t_s - held[0].t_s)
    assert 0.6 * SEND_RATE_HZ <= rate_hz <= 1.4 * SEND_RATE_HZ
    after = [r.msg for r in server.received("cmd_vel", result.joy_hold_end_s)]
    assert {"type": "cmd_vel", "linear": 0, "angular": 0} in after
    # one message per press: engage on the first click, release on the second
    assert [r.msg["engaged"] for r in server.received("estop")] == [True, False]
    # readouts show the numbers of the state document
    _shown(page, f"() => {_text_js('#l-arduino')}.startsWith('connected') && {_text_js('#r-gps')}.endsWith('m') "
                 f"&& {_text_js('#w-l-command')} !== '—'")
    assert page.inner_text("#l-arduino").startswith("connected")
    assert page.inner_text("#r-gps").endswith("m") and page.inner_text("#w-l-command") != "—"


def test_token_is_asked_for_and_a_bad_one_refused(page: Any, server: FixtureServer, page_problems: list[str]) -> None:
    page.goto(server.base_url + "/")
    page.wait_for_selector("#token-overlay:not([hidden])", timeout=3000)
    page.fill("#token-input", "wrong")
    page.click("#token-form button[type=submit]")
    page.wait_for_function("() => roverdPage.connection() === 'auth'", timeout=5000)
    assert "refused" in page.inner_text("#token-why")
    # Chromium logs the refused upgrade and the 401 probe on the console: expected here, nothing else is
    assert all("401" in p or "Authentication failed" in p for p in page_problems), page_problems
    page_problems.clear()
    assert page.is_visible("#token-overlay")
    page.fill("#token-input", server.token)
    page.press("#token-input", "Enter")
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    assert page.is_hidden("#token-overlay")
    # kept for this tab: a reload reconnects without asking
    page.reload()
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    assert page.is_hidden("#token-overlay")


def test_null_and_missing_fields_render_without_errors(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.state() !== null", timeout=5000)

    def nulls(doc: dict[str, Any]) -> dict[str, Any]:
        doc.update(map=None, gps=None, sonar={"angle_deg": 10.0, "range_m": None, "scan": [[0.1, None], "x"]})
        doc.pop("sim")
        doc["odom"]["cov_xy"] = None
        return doc

    server.state_filter = nulls
    page.wait_for_function("() => roverdPage.state().map === null", timeout=2000)
    _shown(page, f"() => {_text_js('#r-map')} === '—' && {_text_js('#r-gps')} === 'no fix' "
                 f"&& {_text_js('#r-sonar')}.startsWith('no echo')")
    assert page.inner_text("#r-map") == "—" and page.inner_text("#r-gps") == "no fix"
    assert page.inner_text("#r-sonar").startswith("no echo")
    server.state_filter = lambda doc: {"t": doc["t"]}  # a document with almost nothing in it
    page.wait_for_function("() => roverdPage.state().odom === undefined", timeout=2000)
    _shown(page, f"() => {_text_js('#r-speed')} === '—' && {_text_js('#w-r-measured')} === '—' "
                 f"&& {_text_js('#mode')} === 'mode —'")
    assert page.inner_text("#r-speed") == "—" and page.inner_text("#w-r-measured") == "—"
    assert page.inner_text("#mode") == "mode —"


def test_reconnects_after_a_dropped_connection(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    # every state the connection chip shows, as it changes (the retry comes 0.4-0.6 s after the drop: a read
    # of the chip after the wait could already see the next state)
    page.evaluate("""() => { const chip = document.querySelector('#conn'); window.__conn = [];
        new MutationObserver(() => window.__conn.push(chip.getAttribute('data-state')))
            .observe(chip, {attributes: true, attributeFilter: ['data-state']}); }""")
    server.drop_clients()
    page.wait_for_function("() => window.__conn.includes('lost')", timeout=3000)
    t_ms = _now_ms(page)
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    shown = page.evaluate("window.__conn")
    assert shown[0] == "lost" and shown[-1] == "live" and "connecting" in shown, shown
    page.evaluate("() => new Promise(resolve => { const off = roverdPage.onState(() => { off(); resolve(); }); })")
    assert _now_ms(page) > t_ms


def test_blur_and_hidden_page_send_zero(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    cx, cy, radius = _joy_geometry(page)
    for trigger in ("window.dispatchEvent(new Event('blur'))",
                    "Object.defineProperty(document, 'hidden', {value: true, configurable: true}); "
                    "document.dispatchEvent(new Event('visibilitychange'))"):
        page.mouse.move(cx, cy)
        page.mouse.down()
        page.mouse.move(cx, cy - radius, steps=2)
        page.wait_for_timeout(300)
        # the clock and the trigger in one call: a 20 Hz tick must not fall in between
        t_ms = page.evaluate(f"() => {{ const t = performance.now(); {trigger}; return t; }}")
        page.wait_for_timeout(400)  # the button is still down: nothing but the zero may go out
        after = _sent(page, "cmd_vel", t_ms)
        assert after and after[0]["linear"] == 0 and after[0]["angular"] == 0
        assert all(m["linear"] == 0 for m in after), after
        page.mouse.up()
        page.evaluate("delete document.hidden")


def test_phone_layout_and_touch_joystick(browser: Any, server: FixtureServer) -> None:
    server.reset()
    context = browser.new_context(viewport={"width": 390, "height": 844}, device_scale_factor=2, is_mobile=True,
                                  has_touch=True)
    TileServer().install(context)
    problems: list[str] = []
    try:
        page = context.new_page()
        _watch(page, server.base_url, problems)
        page.goto(f"{server.base_url}/#token={server.token}")
        page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
        boxes = {sel: page.locator(sel).bounding_box() for sel in ("#map", "#joy", "#estop")}
        assert all(b is not None for b in boxes.values())
        # portrait: the map on top, joystick and e-stop below it and all within the first screen
        assert boxes["#map"]["y"] + boxes["#map"]["height"] <= min(boxes["#joy"]["y"], boxes["#estop"]["y"])
        assert max(b["y"] + b["height"] for b in boxes.values()) <= 844
        assert boxes["#estop"]["height"] >= 88 and boxes["#joy"]["width"] >= 180
        # a real touch drag through CDP: touch pointer events, captured by the pad
        cx, cy, radius = _joy_geometry(page)
        cdp = context.new_cdp_session(page)
        start_s = time.monotonic()
        cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": cx, "y": cy}]})
        for k in range(1, 5):
            cdp.send("Input.dispatchTouchEvent", {"type": "touchMove",
                                                  "touchPoints": [{"x": cx, "y": cy - k * radius / 4}]})
        page.wait_for_function("() => (roverdPage.state()?.odom?.vx ?? 0) > 0.2", timeout=3000)
        page.wait_for_timeout(600)
        end_s = time.monotonic()
        cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
        _wait_stopped(page)
        forward = [r for r in server.received("cmd_vel", start_s) if r.t_s <= end_s and r.msg["linear"] > 0.4]
        assert len(forward) >= 10
        assert {"type": "cmd_vel", "linear": 0, "angular": 0} in [r.msg for r in server.received("cmd_vel", end_s)]
        page.wait_for_timeout(300)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "page-phone.png"))
        assert page.evaluate("roverdPage.errors().count") == 0
        assert problems == []
    finally:
        context.close()


def test_space_engages_estop_and_never_releases_it(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    page.keyboard.press("Space")
    page.wait_for_function("() => roverdPage.state()?.safety?.estop === true", timeout=2000)
    # with the RELEASE button focused, Space must not click it
    page.focus("#estop")
    page.keyboard.press("Space")
    page.keyboard.press("Escape")
    page.wait_for_timeout(400)
    assert _state(page)["safety"]["estop"] is True
    assert [r.msg["engaged"] for r in server.received("estop")] == [True, True, True]
    assert page.inner_text("#estop").strip() == "RELEASE E-STOP"
    page.click("#estop")
    page.wait_for_function("() => roverdPage.state()?.safety?.estop === false", timeout=2000)


FRAMES_JS = """() => {
  const apply = (T, p) => [T.x + T.c * p[0] - T.s * p[1], T.y + T.s * p[0] + T.c * p[1]];
  const w = new RoverMap.World();
  // a global estimate: map pose (10, 5) facing north, odom pose (1, 0) facing x; GPS datum on the map pose
  const lat0 = 27.3858, lon0 = -82.5572;
  w.add({t: 1, odom: {x: 1, y: 0, yaw: 0}, map: {x: 10, y: 5, yaw: Math.PI / 2, lat: lat0, lon: lon0},
         sonar: {angle_deg: 0, range_m: 2, scan: [[0, 2]]}, gps: {lat: lat0 + 1e-4, lon: lon0, accuracy_m: 2, t: 1}});
  const T = w.transforms();
  const out = {frame: T.frame, odomPose: apply(T.odom, [1, 0]), ahead: apply(T.odom, [2, 0]),
               scan: apply(T.odom, w.scan[0]), gps: apply(T.gps, [w.gps[0].e, w.gps[0].n])};
  // no global estimate: truth from the simulator's world frame, the rover at (50, 32.1) facing west
  const v = new RoverMap.World();
  v.add({t: 1, odom: {x: 0, y: 0, yaw: 0}, map: null, sim: {truth: {x: 50, y: 32.1, yaw: Math.PI}}});
  const U = v.transforms();
  out.frame2 = U.frame;
  out.truthStart = apply(U.truth, [50, 32.1]);
  out.truthWest = apply(U.truth, [49, 32.1]);
  return out;
}"""


def test_map_places_estimates_truth_sonar_and_gps_in_one_frame(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => window.RoverMap !== undefined")
    r = page.evaluate(FRAMES_JS)
    assert r["frame"] == "map" and r["frame2"] == "odom"
    # odom is drawn through map <- odom: the odom pose lands on the map pose, 1 m ahead of it is 1 m north
    assert r["odomPose"] == pytest.approx([10, 5], abs=1e-9)
    assert r["ahead"] == pytest.approx([10, 6], abs=1e-9)
    # the sonar echo 2 m dead ahead of the rover is 2 m north of the map pose
    assert r["scan"] == pytest.approx([10, 7], abs=1e-9)
    # a fix 1e-4 deg of latitude north of the map's own lat/lon is 11.1 m north of the map pose
    assert r["gps"] == pytest.approx([10, 5 + 11.12], abs=0.01)
    # without a map, truth is aligned to odom at the start: the start is the origin, 1 m west is 1 m forward
    assert r["truthStart"] == pytest.approx([0, 0], abs=1e-9)
    assert r["truthWest"] == pytest.approx([1, 0], abs=1e-9)


def test_record_button_toggles_the_daemons_recorder(page: Any, server: FixtureServer) -> None:
    server.recording = False
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    button = page.locator("#record")
    assert button.text_content() == "● Rec"
    button.click()
    page.wait_for_function("() => document.querySelector('#record').dataset.recording === 'true'", timeout=3000)
    assert server.recording and button.text_content() == "■ Stop rec"
    # the file's name and size on the map, without hovering (a phone cannot)
    status = page.locator("#rec-status")
    assert status.is_visible() and status.inner_text() == "● REC fixture.mcap · 2.4 MB"
    box = status.bounding_box()
    assert box is not None and 0 <= box["y"] and box["y"] + box["height"] <= 800
    button.click()
    page.wait_for_function("() => document.querySelector('#record').dataset.recording === 'false'", timeout=3000)
    assert not server.recording and status.is_hidden()


def test_fusion_counts_and_a_rejection_warning_are_shown(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.state() !== null", timeout=5000)
    counts = {"odom": {"fused": 500, "rejected": 0, "rejected_streak_s": 0.0},
              "gps": {"fused": 40, "rejected": 2, "rejected_streak_s": 0.0}}

    def fusion(warnings: list[str]) -> Callable[[dict[str, Any]], dict[str, Any]]:
        return lambda doc: {**doc, "fusion": {"config": "wheel+imu+gps", "sensors": counts, "warnings": warnings}}

    server.state_filter = fusion([])
    page.wait_for_function("() => roverdPage.state().fusion !== undefined", timeout=2000)
    _shown(page, f"() => {_text_js('#r-fusion')} === 'odom 500/0 · gps 40/2 fused/rejected' "
                 "&& document.querySelector('#r-fusion').dataset.warn === 'false'")
    assert page.inner_text("#r-fusion") == "odom 500/0 · gps 40/2 fused/rejected"
    assert page.get_attribute("#r-fusion", "data-warn") == "false"
    server.state_filter = fusion(["gps: 25 fixes rejected in a row"])
    page.wait_for_function("() => roverdPage.state().fusion.warnings.length === 1", timeout=2000)
    _shown(page, f"() => {_text_js('#r-fusion')} === '⚠ gps: 25 fixes rejected in a row' "
                 "&& document.querySelector('#r-fusion').dataset.warn === 'true'")
    assert page.inner_text("#r-fusion") == "⚠ gps: 25 fixes rejected in a row"
    assert page.get_attribute("#r-fusion", "data-warn") == "true"


def test_the_phone_apps_problem_is_shown_with_the_phone_link(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.state() !== null", timeout=5000)
    problem = ("location permission missing on the phone (allow Location for SensorServer in Android's app "
               "settings): no GPS from the phone, the IMU goes on; asking again every 5 s")

    def refused(doc: dict[str, Any]) -> dict[str, Any]:
        doc["links"]["phone"]["problem"] = problem
        return doc

    server.state_filter = refused
    page.wait_for_function("() => roverdPage.state().links.phone.problem !== undefined", timeout=2000)
    _shown(page, f"() => {_text_js('#l-phone')}.endsWith(' · ' + {problem!r})")
    text = page.inner_text("#l-phone")
    assert text.startswith("connected") and text.endswith(" · " + problem)
    server.state_filter = None
    page.wait_for_function("() => roverdPage.state().links.phone.problem === undefined", timeout=2000)
    _shown(page, f"() => !{_text_js('#l-phone')}.includes('permission')")
    assert "permission" not in page.inner_text("#l-phone")


# ---------------------------------------------------------------------------------------------------- a long drive
def _screenshot(page: Any, name: str) -> Path:
    """A CSS-pixel screenshot, palette-quantised to stay small, into $ROVERD_SCREENSHOTS or test-artifacts/."""
    from PIL import Image

    folder = Path(os.environ.get("ROVERD_SCREENSHOTS") or ARTIFACTS)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    img = Image.open(io.BytesIO(page.screenshot(scale="css"))).convert("RGB")
    img.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(path, optimize=True)
    return path


def _drive_twenty_minutes(page: Any, server: FixtureServer) -> None:
    """Laps of the parking lot for 20 simulated minutes; returns when the page has the last state."""
    t0_s = float(_state(page)["t"])
    server.fast_forward(TWENTY_MINUTES_S)
    page.wait_for_function(f"() => roverdPage.state().t >= {t0_s + TWENTY_MINUTES_S}", timeout=5000)
    # past the burst: the live states flow again (the links read "connected") and the auto-fit has eased in
    page.wait_for_function("() => document.getElementById('l-arduino').textContent.startsWith('connected')",
                           timeout=3000)
    page.wait_for_timeout(300)


def test_map_stays_readable_after_twenty_minutes(page: Any, server: FixtureServer, tiles: TileServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.state() !== null && roverdPage.connection() === 'live'", timeout=5000)
    page.click("#tiles")  # the grid, so that "plain" means the map background
    assert page.get_attribute("#tiles", "aria-pressed") == "false"
    requested = len(tiles.requests)
    _drive_twenty_minutes(page, server)
    cov = _state(page)["odom"]["cov_xy"]
    # the dead-reckoning ellipse is now wider than the lot (2 sigma across > 15 m): filled, it would cover the map
    assert 2 * math.sqrt(min(cov[0][0], cov[1][1])) > 10.0, cov
    plain = page.evaluate(PLAIN_FRACTION_JS)
    print(f"after 20 simulated minutes {plain:.1%} of the map is background or grid")
    assert plain >= 0.85, f"only {plain:.1%} of the map is un-tinted"
    assert len(tiles.requests) == requested, "tiles were fetched with the layer switched off"
    _screenshot(page, "page-1280x800.png")


def test_phone_after_twenty_minutes_keeps_the_essentials_on_screen(browser: Any, server: FixtureServer) -> None:
    server.reset()
    context = browser.new_context(viewport={"width": 390, "height": 844}, device_scale_factor=2, is_mobile=True,
                                  has_touch=True)
    tile_server = TileServer()
    tile_server.install(context)
    problems: list[str] = []
    try:
        page = context.new_page()
        _watch(page, server.base_url, problems)
        page.goto(f"{server.base_url}/#token={server.token}&tiles=off")
        page.wait_for_function("() => roverdPage.state() !== null && roverdPage.connection() === 'live'",
                               timeout=5000)
        assert page.is_hidden(".hint"), "the keyboard hint shows on a touch screen"
        _drive_twenty_minutes(page, server)
        plain = page.evaluate(PLAIN_FRACTION_JS)
        print(f"phone: after 20 simulated minutes {plain:.1%} of the map is background or grid")
        assert plain >= 0.75, f"only {plain:.1%} of the map is un-tinted"
        # hold the joystick forward with a finger, as a driver does
        cx, cy, radius = _joy_geometry(page)
        cdp = context.new_cdp_session(page)
        cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": cx, "y": cy}]})
        for k in range(1, 5):
            cdp.send("Input.dispatchTouchEvent", {"type": "touchMove",
                                                  "touchPoints": [{"x": cx, "y": cy - k * radius / 4}]})
        page.wait_for_function("() => (roverdPage.state()?.odom?.vx ?? 0) > 0.3", timeout=3000)
        page.wait_for_timeout(300)
        header = page.locator("#top").bounding_box()
        assert header is not None and header["height"] <= 48, f"the header wraps: {header}"
        for sel in ("#conn", "#mode", "#h-speed", "#h-links", "#h-batt", "#estop", "#record"):
            box = page.locator(sel).bounding_box()
            assert box is not None and page.is_visible(sel), sel
            assert box["x"] >= 0 and box["x"] + box["width"] <= 390 and box["y"] >= 0 and \
                box["y"] + box["height"] <= 844, f"{sel} is off the screen: {box}"
        assert page.inner_text("#mode") == "teleop"
        speed = float(page.inner_text("#h-speed").removesuffix(" m/s"))
        assert speed > 0.3, page.inner_text("#h-speed")
        assert page.get_attribute("#h-arduino-dot", "data-state") == "up"
        assert page.inner_text("#h-batt") == "77%"  # the laptop's battery after 20 minutes off the charger
        assert page.evaluate("scrollY") == 0
        _screenshot(page, "page-390x844.png")
        assert tile_server.requests == [] and page.get_attribute("#map", "data-tiles") == "off"
        cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
        _wait_stopped(page)
        assert page.evaluate("roverdPage.errors().count") == 0
        assert problems == []
    finally:
        context.close()


# ---------------------------------------------------------------------------------------------------- states
def test_the_laptops_battery_shows_in_the_header_and_turns_red_when_low(page: Any, server: FixtureServer) -> None:
    batteries: dict[str, Any] = {"battery_pct": 64.4, "charging": True, "on_mains": True, "low": False}
    server.state_filter = lambda doc: {**doc, "host": dict(batteries)}
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => document.getElementById('h-batt-v').textContent === '64%+'", timeout=5000)
    assert page.is_visible("#h-batt") and page.get_attribute("#h-batt", "data-level") == ""
    assert page.inner_text("#r-battery") == "64%+ (charging)"
    batteries.update(battery_pct=12.0, charging=False, on_mains=False, low=True)  # the daemon says it is low
    page.wait_for_function("() => document.getElementById('h-batt').dataset.level === 'low'", timeout=5000)
    assert page.inner_text("#h-batt") == "12%"
    assert page.inner_text("#r-battery") == "12% · LOW"
    color = page.evaluate("getComputedStyle(document.getElementById('h-batt')).color")
    assert color == "rgb(255, 129, 130)", color
    # a computer without a battery (a desktop, a Pi): nothing in the header, and the readout says why
    batteries.update(battery_pct=None, charging=None, on_mains=True, low=False)
    page.wait_for_function("() => document.getElementById('h-batt').hidden", timeout=5000)
    assert page.inner_text("#r-battery") == "on mains, no battery"


def test_idle_reads_as_idle_and_a_missing_command_as_a_warning(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.state()?.safety?.deadman_expired === true", timeout=5000)
    _shown(page, f"() => {_text_js('#mode')} === 'mode idle' "
                 "&& document.querySelector('#s-deadman').dataset.level === 'idle'")
    flag = page.locator("#s-deadman")
    neutral = page.locator("#s-obstacle").evaluate("e => getComputedStyle(e).backgroundColor")
    assert page.inner_text("#mode") == "mode idle"
    assert "expired" not in flag.inner_text() and flag.inner_text().startswith("idle")
    assert flag.get_attribute("data-level") == "idle"
    assert flag.evaluate("e => getComputedStyle(e).backgroundColor") == neutral == "rgb(234, 238, 242)"
    assert page.inner_text("#s-estop") == "e-stop off"
    assert page.is_visible(".hint"), "the keyboard hint is missing on a desktop"
    page.keyboard.down("w")
    page.wait_for_function("() => roverdPage.state().mode === 'teleop'", timeout=2000)
    _shown(page, f"() => {_text_js('#s-deadman')} === 'driving' "
                 "&& document.querySelector('#s-deadman').dataset.level === 'ok'")
    assert flag.inner_text() == "driving" and flag.get_attribute("data-level") == "ok"
    # commands held on the page but the daemon says none arrive: that is the warning
    server.state_filter = lambda doc: {**doc, "safety": {**doc["safety"], "deadman_expired": True}}
    _shown(page, f"() => {_text_js('#s-deadman')} === 'commands not arriving (deadman)' "
                 "&& document.querySelector('#s-deadman').dataset.level === 'warn'")
    assert flag.inner_text() == "commands not arriving (deadman)" and flag.get_attribute("data-level") == "warn"
    assert flag.evaluate("e => getComputedStyle(e).backgroundColor") != neutral
    page.keyboard.up("w")


def test_estop_greys_out_the_joystick_and_it_sends_nothing(page: Any, server: FixtureServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    joy = page.locator("#joy")
    assert joy.get_attribute("aria-disabled") == "false" and page.is_hidden("#joy-lock")
    page.click("#estop")
    page.wait_for_function("() => roverdPage.state()?.safety?.estop === true", timeout=2000)
    assert joy.get_attribute("aria-disabled") == "true" and page.is_visible("#joy-lock")
    assert page.inner_text("#joy-lock").replace("\n", " ") == "E-STOP latched"
    assert float(page.locator("#knob").evaluate("e => getComputedStyle(e).opacity")) <= 0.3
    cx, cy, radius = _joy_geometry(page)
    t_ms, t_s = _now_ms(page), time.monotonic()
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx, cy - radius, steps=3)
    page.wait_for_timeout(500)
    assert page.locator("#knob").evaluate("e => e.style.transform") == "", "the knob followed the finger"
    assert not [m for m in _sent(page, "cmd_vel", t_ms) if m["linear"] or m["angular"]]
    assert not [r for r in server.received("cmd_vel", t_s) if r.msg["linear"] or r.msg["angular"]]
    page.mouse.up()
    page.click("#estop")
    page.wait_for_function("() => document.getElementById('joy').getAttribute('aria-disabled') === 'false'",
                           timeout=2000)
    assert page.is_hidden("#joy-lock")


def test_links_go_stale_when_their_data_does(page: Any, server: FixtureServer, page_problems: list[str]) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.connection() === 'live'", timeout=5000)
    _shown(page, f"() => {_text_js('#l-arduino')}.startsWith('connected')")
    assert page.inner_text("#l-arduino").startswith("connected")
    # 1. the daemon still says "connected", but the Arduino's frame counter stopped
    server.state_filter = lambda doc: {**doc, "links": {**doc["links"], "arduino": {
        "connected": True, "frames": 1234, "crc_errors": 0}}}
    page.wait_for_function("() => document.getElementById('l-arduino').textContent.startsWith('STALE')",
                           timeout=3000)
    assert page.get_attribute("#h-arduino-dot", "data-state") == "stale"
    assert page.inner_text("#l-phone").startswith("connected")
    server.state_filter = None
    page.wait_for_function("() => document.getElementById('l-arduino').textContent.startsWith('connected')",
                           timeout=2000)
    # 2. the daemon hangs: the socket stays open, no state arrives
    server.silent = True
    t_ms = _now_ms(page)
    page.wait_for_function("() => document.getElementById('l-arduino').textContent.startsWith('unknown')",
                           timeout=3000)
    assert _now_ms(page) - t_ms < 2100, "the stale links took too long to show"
    assert page.inner_text("#h-speed") == "— m/s" and page.get_attribute("#h-phone-dot", "data-state") == "unknown"
    # 3. the daemon is gone: the socket drops and every reconnect is refused
    server.silent, server.refuse_ws = False, True
    server.drop_clients()
    page.wait_for_function("() => roverdPage.connection() === 'lost'", timeout=3000)
    _shown(page, f"() => {_text_js('#l-arduino')}.startsWith('unknown · no news from the daemon for') "
                 f"&& !{_text_js('#l-phone')}.startsWith('connected')")
    assert page.inner_text("#l-arduino").startswith("unknown · no news from the daemon for")
    assert not page.inner_text("#l-phone").startswith("connected")
    # Chromium logs the refused upgrades and the 503 answers on the console: expected here, nothing else is
    assert all("503" in p or "WebSocket" in p for p in page_problems), page_problems
    page_problems.clear()
    server.refuse_ws = False


# ---------------------------------------------------------------------------------------------------- map tiles
def _tile_of(lat: float, lon: float, z: int) -> tuple[int, int]:
    n = 2**z
    lat_r = math.radians(lat)
    return int((lon + 180) / 360 * n), int((1 - math.asinh(math.tan(lat_r)) / math.pi) / 2 * n)


def test_osm_tiles_under_the_track_with_attribution(page: Any, server: FixtureServer, tiles: TileServer) -> None:
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => document.getElementById('map').dataset.tiles === 'shown'", timeout=5000)
    attrib = page.locator("#map-attrib")
    assert attrib.is_visible() and attrib.inner_text() == "© OpenStreetMap contributors"
    assert attrib.locator("a").get_attribute("href") == "https://www.openstreetmap.org/copyright"
    _shown(page, f"() => ({TILE_FRACTION_JS})({list(TILE_RGB)}) > 0.5")  # the tiles drawn under the track
    share = page.evaluate(TILE_FRACTION_JS, list(TILE_RGB))
    assert share > 0.5, f"tiles cover only {share:.0%} of the map"
    # the tile under the rover was asked for, at a zoom of about one tile pixel per screen pixel (4 m in 900 px)
    doc = _state(page)
    zs = {z for z, _, _ in tiles.zxy()}
    assert zs and min(zs) >= 17, zs
    z = max(zs)
    assert (z, *_tile_of(doc["map"]["lat"], doc["map"]["lon"], z)) in tiles.zxy()
    # each tile once (kept in memory), and only the page's origin as the Referer: no path, no token
    assert len(tiles.zxy()) == len(set(tiles.zxy()))
    assert {ref for _, ref in tiles.requests} == {server.base_url + "/"}


def test_a_failing_tile_server_falls_back_to_the_grid(page: Any, server: FixtureServer, tiles: TileServer,
                                                      page_problems: list[str]) -> None:
    tiles.failing = True
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => document.getElementById('map').dataset.tiles === 'unavailable'", timeout=5000)
    page.wait_for_function("() => roverdPage.state() !== null", timeout=2000)
    page.wait_for_timeout(800)
    assert tiles.requests, "no tile was asked for"
    asked = len(tiles.requests)
    assert page.is_hidden("#map-attrib")
    assert page.evaluate(PLAIN_FRACTION_JS) > 0.85
    # no hammering: after the first failures the page waits before asking again
    page.wait_for_timeout(1000)
    assert len(tiles.requests) == asked <= 6
    assert all("503" in p and TILE_HOST in p for p in page_problems), page_problems
    page_problems.clear()


def test_no_tiles_without_a_datum(page: Any, server: FixtureServer, tiles: TileServer) -> None:
    # a global estimate without lat/lon, then none at all (no GPS): nothing to place a tile by
    server.state_filter = lambda doc: {**doc, "map": {**doc["map"], "lat": None, "lon": None}}
    page.goto(f"{server.base_url}/#token={server.token}")
    page.wait_for_function("() => roverdPage.state() !== null", timeout=5000)
    page.wait_for_timeout(700)
    assert page.get_attribute("#map", "data-tiles") == "nodatum"
    server.state_filter = lambda doc: {**doc, "map": None, "gps": None}
    page.wait_for_function("() => roverdPage.state().map === null", timeout=2000)
    page.wait_for_timeout(700)
    assert tiles.requests == [] and page.is_hidden("#map-attrib")
    assert page.get_attribute("#map", "data-tiles") == "nodatum"


def test_the_link_chooses_the_tile_server(page: Any, server: FixtureServer, tiles: TileServer) -> None:
    template = TILE_HOST + "custom/{z}/{x}/{y}.png"
    page.goto(f"{server.base_url}/#token={server.token}&tiles={template}")
    page.wait_for_function("() => document.getElementById('map').dataset.tiles === 'shown'", timeout=5000)
    assert "tiles" not in page.evaluate("location.href")
    assert page.inner_text("#notice") == "map tiles from tile.openstreetmap.org"
    assert tiles.requests and all(url.startswith(TILE_HOST + "custom/") for url, _ in tiles.requests)
    # remembered: a reload without it asks the same server
    tiles.requests.clear()
    page.goto(f"{server.base_url}/")
    page.wait_for_function("() => document.getElementById('map').dataset.tiles === 'shown'", timeout=5000)
    assert tiles.requests and all(url.startswith(TILE_HOST + "custom/") for url, _ in tiles.requests)
