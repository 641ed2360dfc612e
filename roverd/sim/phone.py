"""A simulated phone: a SensorServer-compatible WebSocket server fed by the SimRover's phone sensors.

Paths as the SensorServer app serves them: `/sensor/connect?type=android.sensor.X` (one sensor, messages
without "type"), `/sensors/connect?types=["android.sensor.X",...]` (several, with "type"), and `/gps`
(location fixes; the text "getLastKnownLocation" is answered with the last fix marked lastKnowLocation).
Like the app (SensorServer v6.4.0), it completes every WebSocket handshake and then closes a request it cannot
serve with the app's code and reason (`CloseCode`: 4001 a sensor this phone lacks, 4002 an unknown path,
4003/4006/4007/4008 a malformed query, 4009 /gps without the location permission), matches paths and types
case-insensitively, and closes everything with 4004 "Server stopped" when it stops. `SimPhoneParams` makes it a
phone without any subset of its six sensors (accelerometer, gyroscope, magnetometer, rotation vector, game
rotation vector, geomagnetic rotation vector), without the location permission, or an app before 5
(/location instead of /gps).
The JSON is produced by roverd.protocol.sensorserver's encoders, timestamps on the phone's boot clock
(elapsedRealtimeNanos, with its own offset), values in the phone frame (sensors.py explains the frame).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import socket
from dataclasses import dataclass, field

import numpy as np
from aiohttp import WSMsgType, web

from roverd.protocol import sensorserver
from roverd.protocol.sensorserver import CloseCode, LocationReading, SensorKind
from roverd.protocol.sensorserver import SensorReading as PhoneEvent
from roverd.sim.physics import NormalBuffer
from roverd.sim.realtime import RealTimeRunner
from roverd.sim.sensors import GpsReading, ImuReading, SensorReading

log = logging.getLogger(__name__)

SENSOR_STATUS_ACCURACY_HIGH = 3


APP_DEFAULT_RATE_HZ = 5.0  # SensorServer's samplingRate default: 200000 us, one global setting in the app


@dataclass(frozen=True, slots=True)
class PhoneTiming:
    """When the simulated app delivers each sensor: Android runs every sensor on its own schedule and stamps
    each event with its own sensorEvent.timestamp, so at one rate the sensors still come at different times."""

    rate_hz: float = APP_DEFAULT_RATE_HZ
    # Each sensor's phase after the accelerometer (s): a phone's gyroscope and its fused rotation vector
    # come tens of ms after the accelerometer at SENSOR_DELAY_NORMAL.
    offsets_s: tuple[tuple[SensorKind, float], ...] = (
        ("accelerometer", 0.0), ("gyroscope", 0.037), ("rotation_vector", 0.113), ("magnetic_field", 0.071),
        ("geomagnetic_rotation_vector", 0.089), ("game_rotation_vector", 0.101))
    jitter_s: float = 0.001  # standard deviation of each event's time about its schedule

    @classmethod
    def shared(cls, rate_hz: float) -> PhoneTiming:
        """Every sensor at the same instant, without jitter (the simplest phone, for comparisons)."""
        return cls(rate_hz, tuple((k, 0.0) for k, _ in cls().offsets_s), 0.0)


_SHARED_JITTER = frozenset({"accelerometer", "gyroscope", "rotation_vector", "magnetic_field",
                            "geomagnetic_rotation_vector"})


class OrderedNormals:
    """Standard normal draws from a numpy Generator in the order it makes them, fetched in blocks: one numpy
    call per event costs more than the event's whole schedule. `standard_normal(n)` fills its array with the
    same draws, in the same order, as n calls of `standard_normal()`, so a stream drawn only through this is
    the one the calls would give (physics.NormalBuffer, which hands a block out from its end, is not)."""

    def __init__(self, rng: np.random.Generator, block: int = 256) -> None:
        self._rng = rng
        self._block = block
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        """The generator's next N(0, 1) draw."""
        if self._i == len(self._buf):
            self._buf = self._rng.standard_normal(self._block).tolist()
            self._i = 0
        z = self._buf[self._i]
        self._i += 1
        return z


class SensorTimeline:
    """Turns the simulator's IMU readings into each sensor's own events: at its rate and phase, the values
    interpolated to its own time between the two readings around it, stamped with that time."""

    def __init__(self, timing: PhoneTiming, rng: np.random.Generator) -> None:
        """Nothing scheduled until the first reading."""
        self.timing = timing
        self._rng = rng
        # The accelerometer, gyroscope, magnetometer and both magnetic rotation vectors draw their jitter from
        # one stream; every other sensor from a stream of its own, spawned from it, so that a sensor added to
        # the timing leaves the others' jitter (and every seeded run's IMU) as it was.
        self._rngs = {kind: rng.spawn(1)[0] for kind, _ in timing.offsets_s if kind not in _SHARED_JITTER}
        # Every jitter draw of each stream goes through its buffer, so each stream's order is as drawn one by one.
        self._shared_normals = OrderedNormals(rng)
        self._normals = {kind: OrderedNormals(r) for kind, r in self._rngs.items()}
        self._period = 1.0 / timing.rate_hz
        self._due: dict[SensorKind, float] = {}
        self._n: dict[SensorKind, int] = {}
        self._base = 0.0
        self._prev: ImuReading | None = None

    def _schedule(self, kind: SensorKind, offset_s: float) -> None:
        n = self._n[kind]
        j = self.timing.jitter_s
        normals = self._normals.get(kind, self._shared_normals)
        # rng.normal(0.0, j) is computed as 0.0 + j * standard_normal(): the same number, drawn in blocks
        e = min(max(0.0 + j * normals.next(), -self._period / 4), self._period / 4) if j > 0 else 0.0
        self._due[kind] = self._base + offset_s + n * self._period + e

    def events(self, r: ImuReading) -> list[tuple[SensorKind, ImuReading]]:
        """The sensor events that fall up to this reading, in time order."""
        prev = self._prev
        if prev is None:
            self._base = r.t_s
            for kind, off in self.timing.offsets_s:
                self._n[kind] = 0
                self._schedule(kind, off)
            prev = r
        out: list[tuple[float, SensorKind, ImuReading]] = []
        for kind, off in self.timing.offsets_s:
            while self._due[kind] <= r.t_s + 1e-9:
                t = self._due[kind]
                if t >= prev.t_s - 1e-9:
                    out.append((t, kind, _interpolate(prev, r, t)))
                self._n[kind] += 1
                self._schedule(kind, off)
        self._prev = r
        out.sort(key=lambda e: e[0])
        return [(k, v) for _, k, v in out]


def _interpolate(a: ImuReading, b: ImuReading, t_s: float) -> ImuReading:
    """The reading at t_s between a and b (linear; the quaternion normalised after)."""
    if abs(b.t_s - t_s) < 1e-6 or b.t_s <= a.t_s:
        return b
    if abs(a.t_s - t_s) < 1e-6:
        return a
    f = (t_s - a.t_s) / (b.t_s - a.t_s)
    # Written out term by term (~150 events a second): the same operations, in the same order, as a generic
    # lerp of each vector and sums over the quaternion's components would do.
    ua, va = a.accel_mps2, b.accel_mps2
    ug, vg = a.gyro_rps, b.gyro_rps
    ax, ay, az, aw = a.rotation_xyzw
    bx, by, bz, bw = b.rotation_xyzw
    sign = -1.0 if ax * bx + ay * by + az * bz + aw * bw < 0 else 1.0
    qx, qy, qz, qw = ax + f * (sign * bx - ax), ay + f * (sign * by - ay), az + f * (sign * bz - az), aw + f * (
        sign * bw - aw)
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    return ImuReading(
        t_s=t_s,
        boot_ns=round(a.boot_ns + f * (b.boot_ns - a.boot_ns)),
        accel_mps2=(ua[0] + f * (va[0] - ua[0]), ua[1] + f * (va[1] - ua[1]), ua[2] + f * (va[2] - ua[2])),
        gyro_rps=(ug[0] + f * (vg[0] - ug[0]), ug[1] + f * (vg[1] - ug[1]), ug[2] + f * (vg[2] - ug[2])),
        rotation_xyzw=(qx / n, qy / n, qz / n, qw / n),
        heading_accuracy_rad=a.heading_accuracy_rad + f * (b.heading_accuracy_rad - a.heading_accuracy_rad),
    )


@dataclass(frozen=True, slots=True)
class SimPhoneParams:
    """What the simulated phone app reports beyond the IMU/GPS models in sensors.py."""

    api_level: int = 34  # Android 14: every Location field SensorServer sends
    mag_horizontal_ut: float = 25.0  # Earth's field toward magnetic north (Sarasota, ~2017)
    mag_up_ut: float = -38.0  # vertical component, up positive (it points down in the north)
    mag_noise_ut: float = 0.5
    queue_size: int = 512  # per client; beyond it the oldest messages are dropped (a slow reader)
    location_permission: bool = True  # False: /gps is closed with 4009, as the app does without the permission
    missing_sensors: frozenset[str] = frozenset()  # SensorKind values this phone lacks (requests get 4001)
    serves_gps: bool = True  # False: an app before 5, which answers /gps with 4002
    timing: PhoneTiming = field(default_factory=PhoneTiming)  # the app's rate, each sensor's phase and jitter
    # The game rotation vector's world frame: turned about up from the magnetic one by this much (rad, CCW),
    # as a real one starts wherever the phone pointed when the sensor was enabled.
    game_yaw_offset_rad: float = 1.2


@dataclass(eq=False)
class _Client:
    kinds: frozenset[str]  # "gps" or SensorKind values
    multi: bool
    queue: asyncio.Queue[str] = field(default_factory=lambda: asyncio.Queue(maxsize=512))
    dropped: int = 0


def _qmul(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> tuple[
    float, float, float, float
]:
    """Hamilton product a * b of (x, y, z, w) quaternions: rotation b first, then a."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def _rotate_into_phone(q: tuple[float, float, float, float], v: tuple[float, float, float]) -> tuple[
    float, float, float
]:
    """World vector into the phone frame: R(q)^T v for a phone-to-world quaternion (x, y, z, w)."""
    x, y, z, w = -q[0], -q[1], -q[2], q[3]  # the conjugate rotates world -> phone
    # v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    cx, cy, cz = y * v[2] - z * v[1], z * v[0] - x * v[2], x * v[1] - y * v[0]
    ccx, ccy, ccz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx
    return (v[0] + 2 * (w * cx + ccx), v[1] + 2 * (w * cy + ccy), v[2] + 2 * (w * cz + ccz))


class SimPhone:
    """The phone's SensorServer app on 127.0.0.1; `await start()` returns its ws:// URL."""

    def __init__(
        self,
        runner: RealTimeRunner,
        params: SimPhoneParams | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        sock: socket.socket | None = None,
    ) -> None:
        self.runner = runner
        self.params = params or SimPhoneParams()
        self.host = host
        self.port = port
        self.url = ""
        self._clients: set[_Client] = set()
        self._last_fix: LocationReading | None = None
        self._runner: web.AppRunner | None = None
        self._sock: socket.socket | None = None
        if sock is not None:
            self._adopt(sock)
        self._sockets: set[web.WebSocketResponse] = set()
        # Its own stream, derived from the rover's seed, so the magnetometer does not reshuffle the IMU's noise.
        self._mag_noise = NormalBuffer(np.random.default_rng([runner.rover.seed or 0, 0x4D4147]))
        self._timeline = SensorTimeline(self.params.timing,
                                        np.random.default_rng([runner.rover.seed or 0, 0x54494D45]))
        self._remove_hook = runner.add_hook(self._on_step)
        self.messages_sent = 0
        self.refused: dict[int, int] = {}  # close code -> requests refused with it

    def bind(self) -> str:
        """Bind the listening socket now (no await needed) so the URL is known before serving starts."""
        if self._sock is None:
            self._adopt(bind_socket(self.host, self.port))
        return self.url

    def _adopt(self, sock: socket.socket) -> None:
        self._sock = sock
        self.host, self.port = sock.getsockname()[:2]
        self.url = f"ws://{self.host}:{self.port}"

    async def start(self) -> str:
        """Start serving (binding first if needed); returns the URL for roverd's --phone (ws://HOST:PORT)."""
        self.bind()
        assert self._sock is not None
        app = web.Application()
        app.router.add_get("/{path:.*}", self._route)
        self._runner = web.AppRunner(app, handle_signals=False, access_log=None)
        await self._runner.setup()
        await web.SockSite(self._runner, self._sock).start()
        return self.url

    async def close(self) -> None:
        """Close every WebSocket as the app's Stop does (4004 "Server stopped") and stop serving; safe twice."""
        for ws in list(self._sockets):
            with contextlib.suppress(Exception):
                await ws.close(code=CloseCode.SERVER_STOPPED, message=b"Server stopped")
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._remove_hook()

    @property
    def client_count(self) -> int:
        """Connected WebSocket clients."""
        return len(self._clients)

    # --- handlers ----------------------------------------------------------------------------------------

    async def _route(self, request: web.Request) -> web.StreamResponse:
        # As the app: every path and query completes the handshake; a request it cannot serve is then closed
        # with its own code and reason. Paths and sensor types are matched case-insensitively.
        path = request.path.lower()
        if path == "/sensor/connect":
            return await self._sensor(request)
        if path == "/sensors/connect":
            return await self._sensors(request)
        if path == ("/gps" if self.params.serves_gps else "/location"):
            return await self._gps(request)
        return await self._refuse(request, CloseCode.UNSUPPORTED_REQUEST, "unsupported request")

    def _find(self, name: str) -> SensorKind | None:
        kind = sensorserver.SENSOR_TYPES.get(name.lower())
        return None if kind is None or kind in self.params.missing_sensors else kind

    async def _sensor(self, request: web.Request) -> web.StreamResponse:
        name = request.query.get("type")
        if name is None:
            return await self._refuse(request, CloseCode.PARAMETER_MISSING, "<type> param required")
        if not name:
            return await self._refuse(request, CloseCode.NO_SENSOR_SPECIFIED, "No sensor specified")
        kind = self._find(name)
        if kind is None:
            return await self._refuse(request, CloseCode.SENSOR_NOT_FOUND, f"Sensor of type {name} not found")
        return await self._serve(request, _Client(frozenset({kind}), multi=False))

    async def _sensors(self, request: web.Request) -> web.StreamResponse:
        raw = request.query.get("types")
        if raw is None:
            return await self._refuse(request, CloseCode.PARAMETER_MISSING, "<Types> parameter required")
        try:
            types = json.loads(raw)
        except ValueError:
            types = None
        if not isinstance(types, list) or not all(isinstance(t, str) for t in types):
            return await self._refuse(request, CloseCode.INVALID_JSON_ARRAY,
                                      f"Syntax error : {raw} is not valid JSON array")
        if len(types) == 1:
            return await self._refuse(request, CloseCode.TOO_FEW_SENSORS, "At least two sensor types must be specified")
        if not types:
            return await self._refuse(request, CloseCode.NO_SENSOR_SPECIFIED, " No sensor specified")
        kinds: list[SensorKind] = []
        for t in types:
            kind = self._find(t)
            if kind is None:
                return await self._refuse(request, CloseCode.SENSOR_NOT_FOUND, f"sensor of type {t} not found")
            kinds.append(kind)
        return await self._serve(request, _Client(frozenset(kinds), multi=True))

    async def _gps(self, request: web.Request) -> web.StreamResponse:
        if not self.params.location_permission:
            return await self._refuse(request, CloseCode.PERMISSION_DENIED,
                                      "Location permission required. Please enable it in your device's App Settings.")
        return await self._serve(request, _Client(frozenset({"gps"}), multi=False))

    async def _refuse(self, request: web.Request, code: int, reason: str) -> web.StreamResponse:
        ws = web.WebSocketResponse()
        await ws.prepare(request)
        self.refused[code] = self.refused.get(code, 0) + 1
        await ws.close(code=code, message=reason.encode())
        return ws

    async def _serve(self, request: web.Request, client: _Client) -> web.StreamResponse:
        client.queue = asyncio.Queue(maxsize=self.params.queue_size)
        ws = web.WebSocketResponse()
        await ws.prepare(request)
        self._sockets.add(ws)
        self._clients.add(client)
        try:
            async with asyncio.TaskGroup() as tg:
                sender = tg.create_task(self._send_loop(ws, client), name="sim_phone_send")
                async for msg in ws:
                    if msg.type == WSMsgType.TEXT and "gps" in client.kinds and self._last_fix is not None:
                        if msg.data.lower() == "getlastknownlocation":
                            old = dataclasses.replace(self._last_fix, last_known=True)
                            self._put(client, sensorserver.encode_location(old, self.params.api_level))
                sender.cancel()
        finally:
            self._clients.discard(client)
            self._sockets.discard(ws)
        return ws

    async def _send_loop(self, ws: web.WebSocketResponse, client: _Client) -> None:
        while True:
            text = await client.queue.get()
            if ws.closed:
                return
            await ws.send_str(text)
            self.messages_sent += 1

    # --- feeding -----------------------------------------------------------------------------------------

    def _put(self, client: _Client, text: str) -> None:
        if client.queue.full():
            client.queue.get_nowait()  # keep the newest: a live sensor stream, not a log
            client.dropped += 1
        client.queue.put_nowait(text)

    def _on_step(self, t_s: float, readings: list[SensorReading]) -> None:
        for r in readings:
            if isinstance(r, ImuReading):
                # The timeline runs with no client too: each sensor keeps its phase, as on a phone.
                for kind, ev in self._timeline.events(r):
                    if self._clients:
                        self._publish_event(kind, ev)
            elif isinstance(r, GpsReading):
                loc = self._location(r)
                self._last_fix = loc
                for c in self._clients:
                    if "gps" in c.kinds:
                        self._put(c, sensorserver.encode_location(loc, self.params.api_level))

    def _publish_event(self, kind: SensorKind, r: ImuReading) -> None:
        text: dict[bool, str] = {}
        for c in self._clients:
            if kind in c.kinds:
                if c.multi not in text:
                    text[c.multi] = sensorserver.encode_sensor_event(self._event(kind, r), multi=c.multi)
                self._put(c, text[c.multi])

    def _event(self, kind: SensorKind, r: ImuReading) -> PhoneEvent:
        if kind == "game_rotation_vector":
            # R_game_phone = Rz(-a) R_mag_phone: the same attitude, its yaw from another reference
            h = -self.params.game_yaw_offset_rad / 2.0
            q = _qmul((0.0, 0.0, math.sin(h), math.cos(h)), r.rotation_xyzw)
            return PhoneEvent(kind, q, r.boot_ns, SENSOR_STATUS_ACCURACY_HIGH)
        if kind != "magnetic_field":
            return imu_event(kind, r)
        # magnetic_field: Earth's field seen through the phone's (noisy) orientation
        p = self.params
        b = _rotate_into_phone(r.rotation_xyzw, (0.0, p.mag_horizontal_ut, p.mag_up_ut))
        n = self._mag_noise
        values = tuple(c + p.mag_noise_ut * n.next() for c in b)
        return PhoneEvent(kind, values, r.boot_ns, SENSOR_STATUS_ACCURACY_HIGH)

    def _location(self, r: GpsReading) -> LocationReading:
        return location_of(r)


def imu_event(kind: SensorKind, r: ImuReading) -> PhoneEvent:
    """The app's event for one of the IMU sensors (not the magnetometer) of a reading."""
    if kind == "accelerometer":
        values: tuple[float, ...] = r.accel_mps2
    elif kind == "gyroscope":
        values = r.gyro_rps
    elif kind in sensorserver.ROTATION_VECTORS:
        # The geomagnetic one (a phone without a gyroscope) is given the same noisy orientation.
        values = (*r.rotation_xyzw, r.heading_accuracy_rad)
    else:
        raise ValueError(f"imu_event does not make {kind} events")
    return PhoneEvent(kind, values, r.boot_ns, SENSOR_STATUS_ACCURACY_HIGH)


def location_of(r: GpsReading) -> LocationReading:
    """The Android Location the app reports for a fix."""
    has_bearing = math.isfinite(r.bearing_deg)
    return LocationReading(
        latitude_deg=r.lat_deg,
        longitude_deg=r.lon_deg,
        altitude_m=r.alt_m,
        accuracy_m=r.accuracy_m,
        bearing_deg=r.bearing_deg if has_bearing else 0.0,  # Android: 0 when hasBearing() is false
        speed_mps=r.speed_mps,
        time_ms=r.utc_ms,
        elapsed_realtime_ns=r.boot_ns,
        vertical_accuracy_m=round(1.5 * r.accuracy_m, 1),
        speed_accuracy_mps=0.15,
        bearing_accuracy_deg=7.5 if has_bearing else 0.0,
        elapsed_realtime_age_ms=0,
        elapsed_realtime_uncertainty_ns=0.0,
    )


def bind_socket(host: str = "127.0.0.1", port: int = 0) -> socket.socket:
    """A listening TCP socket for SimPhone (port 0: a free one), bound synchronously."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(16)
    sock.setblocking(False)
    return sock
