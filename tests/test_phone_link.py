"""The phone link against real sockets: a SensorServer-shaped WebSocket server replaying recorded-style
fixtures, NMEA logs from real receivers over TCP and UDP, bad input, and a phone that goes away."""

from __future__ import annotations

import asyncio
import json
import math
import socket
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from aiohttp import web
from aiohttp.test_utils import TestServer

from roverd.bus import Bus
from roverd.config import PhoneConfig
from roverd.links.phone import PhoneLink, PhoneUrl, PhoneUrlError
from roverd.topics import PHONE_GPS, PHONE_IMU

FIXTURES = Path(__file__).parent / "fixtures" / "phone"
NMEA = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "nmea"
FAST = PhoneConfig(reconnect_min_s=0.1, reconnect_max_s=0.2)


def fixture(name: str) -> list[str]:
    return [m["text"] for m in json.loads((FIXTURES / name).read_text())["messages"]]


class FakeSensorServer:
    """Serves /sensors/connect and /gps like the app; extra messages may be injected."""

    def __init__(self, imu: list[str], gps: list[str]) -> None:
        self.imu, self.gps = imu, gps
        self.paths: list[str] = []
        self.sockets: list[web.WebSocketResponse] = []
        app = web.Application()
        app.router.add_get("/sensors/connect", self.handler)
        app.router.add_get("/gps", self.handler)
        self.server = TestServer(app)

    async def handler(self, request: web.Request) -> web.WebSocketResponse:
        self.paths.append(request.path_qs)
        ws = web.WebSocketResponse()
        await ws.prepare(request)
        self.sockets.append(ws)
        for text in self.gps if request.path == "/gps" else self.imu:
            await ws.send_str(text)
            await asyncio.sleep(0.001)
        async for _ in ws:
            pass
        return ws

    async def drop_all(self) -> None:
        for ws in list(self.sockets):
            await ws.close()
        self.sockets.clear()


async def run_link(link: PhoneLink) -> AsyncIterator[None]:
    task = asyncio.create_task(link.run())
    try:
        yield
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_sensorserver_stream_gives_imu_samples_and_fixes() -> None:
    phone = FakeSensorServer(fixture("sensorserver_multi_flat_east.json"), fixture("sensorserver_gps.json"))
    await phone.server.start_server()
    bus = Bus()
    imu = bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=10_000)
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    link = PhoneLink(bus, PhoneConfig(magnetic_declination_deg=10.0),
                     [f"ws://127.0.0.1:{phone.server.port}"])
    async for _ in run_link(link):
        await asyncio.sleep(1.0)
    await phone.server.close()
    samples = imu.drain()
    fixes = gps.drain()
    assert any(p.startswith("/sensors/connect?types=") for p in phone.paths) and "/gps" in phone.paths
    full = [s for s in samples if s.orientation_xyzw and s.angular_velocity_rps and s.linear_accel_mps2]
    assert len(full) >= 20
    # Flat phone, rover facing true east, declination +10 deg: yaw 0 in ENU; gravity along +z.
    x, y, z, w = full[-1].orientation_xyzw  # type: ignore[misc]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    assert abs(yaw) < math.radians(3)
    assert full[-1].linear_accel_mps2[2] == pytest.approx(9.81, abs=0.2)  # type: ignore[index]
    assert len(fixes) >= 3 and all(48.0 < f.lat_deg < 48.3 for f in fixes)
    assert link.out["connected"] is False or link.out["imu_samples"] == len(samples)


async def test_bad_messages_are_counted_and_never_produce_samples() -> None:
    bad = ['{"values": [1, 2', '{"values": [NaN, 1, 2], "timestamp": 5, "type": "android.sensor.gyroscope"}',
           '{"values": "x", "timestamp": 5, "type": "android.sensor.gyroscope"}',
           '{"values": [1,2,3], "timestamp": 5, "type": "android.sensor.teleporter"}',
           '{"values": [1,2,3], "timestamp": 5, "type": "android.sensor.gyroscope", "pad": "' + "x" * 70_000 + '"}',
           "[]", "null"]
    phone = FakeSensorServer(bad, ['{"latitude": "north"}', '{"latitude": 91.0, "longitude": 0, "altitude": 0}'])
    await phone.server.start_server()
    bus = Bus()
    imu = bus.get(PHONE_IMU).subscribe("t", policy="all")
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    link = PhoneLink(bus, PhoneConfig(), [f"ws://127.0.0.1:{phone.server.port}"])
    async for _ in run_link(link):
        await asyncio.sleep(0.5)
        assert link.stats.streams[f"ws://127.0.0.1:{phone.server.port}"], "bad input must not drop the link"
    await phone.server.close()
    assert imu.drain() == [] and gps.drain() == []
    assert link.stats.rejected == len(bad) + 2


async def test_phone_gone_is_reported_and_reconnect_resumes() -> None:
    phone = FakeSensorServer(fixture("sensorserver_multi_flat_east.json")[:20], [])
    await phone.server.start_server()
    bus = Bus()
    imu = bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=10_000)
    url = f"ws://127.0.0.1:{phone.server.port}"
    link = PhoneLink(bus, FAST, [url])
    async for _ in run_link(link):
        await asyncio.sleep(0.4)
        first = len(imu.drain())
        assert first > 0 and link.out["connected"]
        await phone.drop_all()
        for _ in range(50):
            await asyncio.sleep(0.02)
            if not link.out["connected"]:
                break
        assert link.out["connected"] is False or len(phone.paths) > 2
        for _ in range(100):  # it comes back by itself and the stream resumes
            await asyncio.sleep(0.05)
            if len(imu) > 0:
                break
    await phone.server.close()
    assert len(imu.drain()) > 0 and link.stats.reconnects >= 1


def nmea_lines(name: str) -> bytes:
    return b"".join(line + b"\r\n" for line in (NMEA / name).read_bytes().splitlines()
                    if line.strip() and not line.startswith(b"#"))


async def test_nmea_over_tcp_from_a_real_receiver_log() -> None:
    data = nmea_lines("ublox-neo-m8n.log")
    finished = asyncio.Event()
    handlers: list[asyncio.Task[None]] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        handlers.append(asyncio.current_task())  # type: ignore[arg-type]
        for i in range(0, len(data), 97):  # odd chunk sizes split sentences
            writer.write(data[i:i + 97])
            await writer.drain()
            await asyncio.sleep(0.001)
        await finished.wait()
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    bus = Bus()
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    link = PhoneLink(bus, FAST, [f"nmea+tcp://127.0.0.1:{port}"])
    async for _ in run_link(link):
        await asyncio.sleep(0.5)
        finished.set()
        await asyncio.gather(*handlers)
    server.close()
    await server.wait_closed()
    fixes = gps.drain()
    assert len(handlers) == 1
    assert len(fixes) == 23  # every fix of the log, as tests/test_nmea.py counts them
    assert all(f.source == "nmea" and math.isfinite(f.lat_deg) for f in fixes)
    assert link.stats.rejected == 0


async def test_nmea_over_udp_no_fix_log_gives_no_fix_at_the_origin() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    bus = Bus()
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    link = PhoneLink(bus, FAST, [f"nmea+udp://127.0.0.1:{port}"])
    async for _ in run_link(link):
        await asyncio.sleep(0.2)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for line in nmea_lines("sirf-trig-beidou-nofix-start.log").splitlines():
                tx.sendto(line + b"\r\n", ("127.0.0.1", port))
            tx.sendto(b"$GPGGA,garbage*00\r\n", ("127.0.0.1", port))
        await asyncio.sleep(0.3)
    fixes = gps.drain()
    assert all(abs(f.lat_deg) > 1 and abs(f.lon_deg) > 1 for f in fixes)  # never (0, 0)
    assert link.stats.rejected >= 1


@pytest.mark.parametrize("url", ["http://phone:8080", "nmea+tcp://:10110", "nmea+udp://host", "ws://host:99999"])
def test_bad_urls_are_refused_with_what_is_allowed(url: str) -> None:
    with pytest.raises(PhoneUrlError):
        PhoneUrl.parse(url)


def test_good_urls() -> None:
    assert PhoneUrl.parse("ws://10.0.0.5") == PhoneUrl("ws", "10.0.0.5", 8080)
    assert PhoneUrl.parse("sensagram+udp://:8081") == PhoneUrl("sensagram+udp", "", 8081)
