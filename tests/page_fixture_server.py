"""TEST ONLY: a small aiohttp server that serves roverd/web/ and speaks the /api/ws contract with a fake rover.

It exists so the browser page can be tested without the daemon. The fake rover is a unicycle: it drives at the
last cmd_vel (acceleration-limited) while commands keep arriving within the 0.5 s deadman, stops and latches on
e-stop, and reports every state-document field (odom with drift, map, wheels, sonar sweep, links, GPS, sim truth).
Every received cmd_vel/estop message is recorded with its arrival time so tests can check what the page sent.

Run it by hand to look at the page:  .venv/bin/python -m tests.page_fixture_server --port 8081
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hmac
import json
import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

WEB_DIR = Path(__file__).resolve().parent.parent / "roverd" / "web"
DATUM_LAT_DEG = 52.0
DATUM_LON_DEG = 4.37
EARTH_RADIUS_M = 6_371_008.8
DEADMAN_S = 0.5
TRACK_WIDTH_M = 0.30
MAX_WHEEL_MPS = 1.26
MAX_ACCEL_MPS2 = 2.0
MAX_ANG_ACCEL_RPS3 = 6.0
SONAR_MAX_RANGE_M = 3.0
WALL_HALF_SIZE_M = 4.0  # the fake world: a square yard around the start, plus one post
POST_XY_M = (2.0, 1.0)
POST_RADIUS_M = 0.3
# The local estimate has no absolute fix: its position variance grows with the distance rolled (m^2 per m), along
# and across the track, so that after a 20-minute drive its 2-sigma ellipse is as big as the lot driven in.
VAR_ALONG_PER_M = 0.05
VAR_ACROSS_PER_M = 0.1
# fast_forward's drive: laps of a 30 m x 15 m parking-lot loop at 0.5 m/s, (duration s, linear m/s, angular rad/s)
LAP = ((60.0, 0.5, 0.0), (math.pi, 0.5, 0.5), (30.0, 0.5, 0.0), (math.pi, 0.5, 0.5)) * 2
LAP_S = sum(seg[0] for seg in LAP)
FAST_STEP_S = 0.1  # fast_forward's physics step: the accelerations settle within it, the laps stay closed


def lap_command(t_s: float) -> tuple[float, float]:
    """The (linear m/s, angular rad/s) of the parking-lot lap at t_s seconds into the drive."""
    t = t_s % LAP_S
    for duration_s, lin, ang in LAP:
        if t < duration_s:
            return lin, ang
        t -= duration_s
    return LAP[-1][1], LAP[-1][2]
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8"}
# The page must work under this policy (no inline script, nothing from elsewhere but the default map tiles); the
# daemon may send it too.
PAGE_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; "
            "img-src 'self' data: https://tile.openstreetmap.org; "
            "connect-src 'self' ws: wss:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


@dataclass
class Received:
    """One message the fake server got from a page: monotonic arrival time (s) and the decoded JSON."""

    t_s: float
    msg: dict[str, Any]


def _ray_range_m(x: float, y: float, heading_rad: float) -> float | None:
    """Distance (m) from (x, y) along heading to the yard wall or the post, None beyond sonar range."""
    dx, dy = math.cos(heading_rad), math.sin(heading_rad)
    best = math.inf
    for d, p in ((dx, x), (dy, y)):
        if abs(d) > 1e-9:
            for wall in (-WALL_HALF_SIZE_M, WALL_HALF_SIZE_M):
                t = (wall - p) / d
                if t > 0:
                    best = min(best, t)
    # ray-circle intersection for the post
    ox, oy = x - POST_XY_M[0], y - POST_XY_M[1]
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - POST_RADIUS_M**2
    disc = b * b - c
    if disc >= 0:
        t = -b - math.sqrt(disc)
        if t > 0:
            best = min(best, t)
    return best if best <= SONAR_MAX_RANGE_M else None


@dataclass
class FakeRover:
    """The fake state generator: truth, drifting odometry, a GPS-corrected map pose, wheels and sonar."""

    seed: int = 1
    t_s: float = 0.0
    truth: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    odom: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    vx_mps: float = 0.0
    vyaw_rps: float = 0.0
    cmd: tuple[float, float] = (0.0, 0.0)
    cmd_at_s: float = -math.inf
    estop: bool = False
    sonar_angle_deg: float = 0.0
    sonar_dir: int = 1
    scan: dict[int, float] = field(default_factory=dict)
    frames: int = 0
    imu_samples: int = 0
    gps_fixes: int = 0
    gps: dict[str, Any] | None = None
    path_m: float = 0.0  # distance rolled, for the odometry covariance

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def on_cmd_vel(self, linear_mps: float, angular_rps: float) -> None:
        """Hold a teleop command for the deadman time (uses the rover clock t_s)."""
        self.cmd = (linear_mps, angular_rps)
        self.cmd_at_s = self.t_s

    def on_estop(self, engaged: bool) -> None:
        """Latch or release the e-stop."""
        self.estop = engaged

    def deadman_expired(self) -> bool:
        """True when the last command is older than the deadman timeout."""
        return self.t_s - self.cmd_at_s > DEADMAN_S

    def step(self, dt_s: float) -> None:
        """Advance the fake rover by dt_s seconds."""
        self.t_s += dt_s
        want_v, want_w = (0.0, 0.0) if (self.estop or self.deadman_expired()) else self.cmd
        self.vx_mps += max(-MAX_ACCEL_MPS2 * dt_s, min(MAX_ACCEL_MPS2 * dt_s, want_v - self.vx_mps))
        self.vyaw_rps += max(-MAX_ANG_ACCEL_RPS3 * dt_s, min(MAX_ANG_ACCEL_RPS3 * dt_s, want_w - self.vyaw_rps))
        self.path_m += abs(self.vx_mps) * dt_s
        x, y, yaw = self.truth
        self.truth = [x + self.vx_mps * math.cos(yaw) * dt_s, y + self.vx_mps * math.sin(yaw) * dt_s,
                      yaw + self.vyaw_rps * dt_s]
        # odometry over-reads distance by 3 % and drifts in yaw, so the local path visibly departs from truth
        ox, oy, oyaw = self.odom
        oyaw += (self.vyaw_rps + 0.02 * abs(self.vx_mps)) * dt_s
        self.odom = [ox + 1.03 * self.vx_mps * math.cos(oyaw) * dt_s, oy + 1.03 * self.vx_mps * math.sin(oyaw) * dt_s,
                     oyaw]
        self.frames += 1
        self.imu_samples += 5
        self._step_sonar()
        if int(self.t_s) != int(self.t_s - dt_s):  # one GPS fix a second
            self.gps_fixes += 1
            lat, lon = self._latlon(self.truth[0] + self.rng.gauss(0, 0.4), self.truth[1] + self.rng.gauss(0, 0.4))
            self.gps = {"lat": lat, "lon": lon, "alt": 3.0, "accuracy_m": 1.5 + self.rng.random(), "t": self.t_s}

    def _step_sonar(self) -> None:
        self.sonar_angle_deg += 10 * self.sonar_dir
        if abs(self.sonar_angle_deg) >= 90:
            self.sonar_dir = -self.sonar_dir
        bearing = math.radians(self.sonar_angle_deg)
        x, y, yaw = self.truth
        r = _ray_range_m(x, y, yaw + bearing)
        key = round(self.sonar_angle_deg)
        if r is None:
            self.scan.pop(key, None)
        else:
            self.scan[key] = r
        self.sonar_range_m = r

    @staticmethod
    def _latlon(x_m: float, y_m: float) -> tuple[float, float]:
        lat = DATUM_LAT_DEG + math.degrees(y_m / EARTH_RADIUS_M)
        lon = DATUM_LON_DEG + math.degrees(x_m / (EARTH_RADIUS_M * math.cos(math.radians(DATUM_LAT_DEG))))
        return lat, lon

    def host(self) -> dict[str, Any]:
        """The laptop riding the rover: its battery drains half a point a minute from 87 %, off the charger."""
        pct = max(3.0, 87.0 - 0.5 * self.t_s / 60.0)
        return {"battery_pct": round(pct, 1), "charging": False, "on_mains": False, "low": pct < 15.0}

    def state(self) -> dict[str, Any]:
        """The state document of ../shared/DESIGN.md for the current instant."""
        v, w = self.vx_mps, self.vyaw_rps
        tl, tr = (0.0, 0.0) if (self.estop or self.deadman_expired()) else (
            self.cmd[0] - self.cmd[1] * TRACK_WIDTH_M / 2, self.cmd[0] + self.cmd[1] * TRACK_WIDTH_M / 2)
        ml, mr = v - w * TRACK_WIDTH_M / 2, v + w * TRACK_WIDTH_M / 2
        mx, my, myaw = self.truth[0] + 0.05, self.truth[1] - 0.03, self.truth[2] + 0.01
        lat, lon = self._latlon(mx, my)
        d = self.path_m
        var_along, var_lat = 0.01 + VAR_ALONG_PER_M * d, 0.01 + VAR_ACROSS_PER_M * d
        co, si = math.cos(self.odom[2]), math.sin(self.odom[2])
        cxx, cxy, cyy = co * co * var_along + si * si * var_lat, co * si * (var_along - var_lat), \
            si * si * var_along + co * co * var_lat
        mode = "estop" if self.estop else ("idle" if self.deadman_expired() else "teleop")
        return {
            "t": round(self.t_s, 3),
            "mode": mode,
            "odom": {"x": self.odom[0], "y": self.odom[1], "yaw": self.odom[2], "vx": v, "vyaw": w,
                     "cov_xy": [[cxx, cxy], [cxy, cyy]],
                     "var_yaw": 0.001},
            "map": {"x": mx, "y": my, "yaw": myaw, "lat": lat, "lon": lon,
                    "cov_xy": [[0.25, 0.0], [0.0, 0.16]], "var_yaw": 0.002},
            "wheels": {"left": {"target_mps": tl, "measured_mps": ml, "command": tl / MAX_WHEEL_MPS},
                       "right": {"target_mps": tr, "measured_mps": mr, "command": tr / MAX_WHEEL_MPS}},
            "sonar": {"angle_deg": self.sonar_angle_deg, "range_m": getattr(self, "sonar_range_m", None),
                      "scan": [[math.radians(k), r] for k, r in sorted(self.scan.items())]},
            "links": {"arduino": {"connected": True, "frames": self.frames, "crc_errors": 0},
                      "phone": {"connected": True, "imu_samples": self.imu_samples, "gps_fixes": self.gps_fixes,
                                "rejected": 0}},
            "gps": self.gps,
            "safety": {"estop": self.estop, "deadman_expired": self.deadman_expired(), "obstacle_hold": False},
            "host": self.host(),
            "sim": {"truth": {"x": self.truth[0], "y": self.truth[1], "yaw": self.truth[2]}},
        }


class FixtureServer:
    """TEST ONLY: the page's static files plus a fake /api/ws, /api/state and /api/estop, run in its own thread."""

    def __init__(self, token: str = "test-token", rate_hz: float = 20.0, seed: int = 1) -> None:
        self.token = token
        self.rate_hz = rate_hz
        self.recording = False
        self.rover = FakeRover(seed=seed)
        # Applied to every state document before sending (tests use it to send nulls and partial documents).
        self.state_filter: Callable[[dict[str, Any]], dict[str, Any]] | None = None
        self.silent = False      # True: keep the sockets open but send no state (a daemon that hangs)
        self.refuse_ws = False   # True: answer WebSocket upgrades with 503 (a daemon that is gone)
        self._received: list[Received] = []
        self._lock = threading.Lock()
        # each open WebSocket and its TCP transport (aborted to fake a network drop)
        self._clients: dict[web.WebSocketResponse, asyncio.Transport | None] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self.base_url = ""

    # -- what tests read
    def received(self, msg_type: str | None = None, since_s: float = -math.inf) -> list[Received]:
        """Messages received from pages (optionally of one type, arrived at or after since_s monotonic)."""
        with self._lock:
            return [r for r in self._received if (msg_type is None or r.msg.get("type") == msg_type)
                    and r.t_s >= since_s]

    def reset(self) -> None:
        """Forget received messages and put the fake rover back at the origin, e-stop released."""
        with self._lock:
            self._received.clear()
            self.rover = FakeRover(seed=self.rover.seed)
        self.state_filter = None
        self.silent = False
        self.refuse_ws = False

    def fast_forward(self, sim_s: float, doc_every_s: float = 1.0, timeout_s: float = 30.0) -> None:
        """Drive laps of the parking-lot loop for sim_s simulated seconds as fast as the page takes the states
        (one every doc_every_s of simulated time); returns when the last one is sent."""
        assert self._loop is not None
        asyncio.run_coroutine_threadsafe(self._fast_forward(sim_s, doc_every_s), self._loop).result(timeout_s)

    async def _fast_forward(self, sim_s: float, doc_every_s: float) -> None:
        rover = self.rover
        start_s, next_doc_s = rover.t_s, rover.t_s + doc_every_s
        while rover.t_s - start_s < sim_s:
            rover.on_cmd_vel(*lap_command(rover.t_s - start_s))
            rover.step(FAST_STEP_S)
            if rover.t_s >= next_doc_s:
                next_doc_s += doc_every_s
                await self._send_state()
        rover.on_cmd_vel(0.0, 0.0)

    async def _send_state(self) -> None:
        text = json.dumps({"type": "state", **self._doc()})
        for ws in list(self._clients):
            if not ws.closed:
                with contextlib.suppress(ConnectionError, RuntimeError):
                    await ws.send_str(text)

    def drop_clients(self) -> None:
        """Close every WebSocket as a network drop would (abnormal close), to exercise reconnect."""
        assert self._loop is not None
        self._loop.call_soon_threadsafe(self._abort_clients)

    def _abort_clients(self) -> None:
        for transport in list(self._clients.values()):
            if transport is not None:
                transport.abort()

    # -- HTTP handlers
    def _authorised(self, request: web.Request, allow_query: bool) -> bool:
        header = request.headers.get("Authorization", "")
        supplied = header[7:].strip() if header.startswith("Bearer ") else ""
        if not supplied and allow_query:
            supplied = request.query.get("token", "")
        return bool(supplied) and hmac.compare_digest(supplied.encode(), self.token.encode())

    @staticmethod
    def _unauthorised() -> web.Response:
        return web.json_response({"error": "unauthorized", "detail": "bad token"}, status=401)

    async def _static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info.get("name", "index.html")
        path = (WEB_DIR / name).resolve()
        if path.parent != WEB_DIR or not path.is_file():
            raise web.HTTPNotFound()
        return web.FileResponse(path, headers={"Content-Type": CONTENT_TYPES.get(path.suffix, "text/plain"),
                                               "Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff",
                                               "Content-Security-Policy": PAGE_CSP})

    async def _state(self, request: web.Request) -> web.Response:
        if not self._authorised(request, allow_query=False):
            return self._unauthorised()
        return web.json_response(self._doc())

    async def _estop(self, request: web.Request) -> web.Response:
        if not self._authorised(request, allow_query=False):
            return self._unauthorised()
        body = await request.json()
        self._record({"type": "estop", "engaged": bool(body.get("engaged")), "via": "http"})
        self.rover.on_estop(bool(body.get("engaged")))
        return web.json_response({"estop": self.rover.estop})

    async def _record_toggle(self, request: web.Request) -> web.Response:
        # The daemon's recorder as the page sees it: GET the state, POST {"recording": bool} to toggle.
        if not self._authorised(request, allow_query=False):
            return self._unauthorised()
        if request.method == "POST":
            body = await request.json()
            self.recording = bool(body.get("recording"))
            self._record({"type": "record", "recording": self.recording, "via": "http"})
        return web.json_response({"recording": self.recording, "available": True,
                                  "path": "recordings/fixture.mcap" if self.recording else None,
                                  "bytes": 2_400_000 if self.recording else 0})

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        if not self._authorised(request, allow_query=True):
            return self._unauthorised()
        if self.refuse_ws:
            return web.json_response({"error": "unavailable", "detail": "the fake daemon is down"}, status=503)
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            return web.json_response({"error": "forbidden_origin", "detail": origin}, status=403)
        ws = web.WebSocketResponse(heartbeat=0.5)
        await ws.prepare(request)
        self._clients[ws] = request.transport
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                reply = self._on_ws_text(msg.data)
                if reply is not None:
                    await ws.send_json(reply)
        finally:
            self._clients.pop(ws, None)
        return ws

    def _on_ws_text(self, text: str) -> dict[str, Any] | None:
        try:
            msg = json.loads(text)
        except ValueError:
            return {"type": "error", "error": "invalid_message", "detail": "not JSON"}
        if not isinstance(msg, dict):
            return {"type": "error", "error": "invalid_message", "detail": "not an object"}
        self._record(msg)
        if msg.get("type") == "estop" and isinstance(msg.get("engaged"), bool):
            self.rover.on_estop(msg["engaged"])
            return None
        if msg.get("type") == "cmd_vel":
            lin, ang = msg.get("linear"), msg.get("angular")
            if not isinstance(lin, int | float) or not isinstance(ang, int | float):
                return {"type": "error", "error": "invalid_message", "detail": "linear/angular must be numbers"}
            if self.rover.estop and (lin or ang):
                return {"type": "error", "error": "estop_engaged", "detail": "release the e-stop first"}
            self.rover.on_cmd_vel(float(lin), float(ang))
            return None
        return {"type": "error", "error": "invalid_message", "detail": "unknown type"}

    def _record(self, msg: dict[str, Any]) -> None:
        with self._lock:
            self._received.append(Received(time.monotonic(), msg))

    def _doc(self) -> dict[str, Any]:
        doc = self.rover.state()
        return self.state_filter(doc) if self.state_filter is not None else doc

    async def _run_sim(self) -> None:
        period = 1.0 / self.rate_hz
        loop = asyncio.get_running_loop()
        last = loop.time()
        while True:
            await asyncio.sleep(period)
            now = loop.time()
            self.rover.step(now - last)
            last = now
            if not self.silent:
                await self._send_state()

    def make_app(self) -> web.Application:
        """The aiohttp application (GET /, /{file}, /api/state, POST /api/estop, GET /api/ws)."""
        app = web.Application()
        app.router.add_get("/", self._static)
        app.router.add_get("/api/state", self._state)
        app.router.add_post("/api/estop", self._estop)
        app.router.add_get("/api/record", self._record_toggle)
        app.router.add_post("/api/record", self._record_toggle)
        app.router.add_get("/api/ws", self._ws)
        app.router.add_get("/{name:[A-Za-z0-9_.-]+\\.(?:js|css|html)}", self._static)
        return app

    async def serve(self, host: str = "127.0.0.1", port: int = 0, ready: Callable[[str], None] | None = None) -> None:
        """Serve until stop() (or cancellation); calls ready(base_url) once listening."""
        self._stop = asyncio.Event()
        runner = web.AppRunner(self.make_app(), shutdown_timeout=0.5)
        await runner.setup()
        site = web.TCPSite(runner, host, port)
        await site.start()
        bound_port = runner.addresses[0][1]
        self.base_url = f"http://{host}:{bound_port}"
        sim = asyncio.create_task(self._run_sim(), name="fixture_sim")
        if ready is not None:
            ready(self.base_url)
        try:
            await self._stop.wait()
        finally:
            sim.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sim
            for ws in list(self._clients):
                await ws.close()
            await runner.cleanup()

    def start(self) -> str:
        """Run the server in a background thread with its own event loop; returns the base URL."""
        started = threading.Event()

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                loop.run_until_complete(self.serve(ready=lambda _url: started.set()))
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name="page_fixture_server", daemon=True)
        self._thread.start()
        if not started.wait(10):
            raise RuntimeError("page fixture server did not start")
        return self.base_url

    def stop(self) -> None:
        """Stop the server thread and wait for it."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)


def main() -> None:
    """Serve the page with the fake rover until Ctrl-C, printing the page URL with the token."""
    parser = argparse.ArgumentParser(description="TEST ONLY: the roverd page against a fake rover")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8081)
    parser.add_argument("--token", default="test-token")
    args = parser.parse_args()
    server = FixtureServer(token=args.token)

    def ready(url: str) -> None:
        print(f"page: {url}/#token={args.token}", flush=True)

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(server.serve(args.host, args.port, ready))


if __name__ == "__main__":
    main()
