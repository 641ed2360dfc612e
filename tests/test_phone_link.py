"""The phone link against real sockets: a SensorServer-shaped WebSocket server replaying recorded-style
fixtures, NMEA logs from real receivers over TCP and UDP, bad input, and a phone that goes away."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import socket
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from aiohttp import web
from aiohttp.test_utils import TestServer
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.bus import Bus
from roverd.clock import VirtualClock
from roverd.config import PhoneConfig
from roverd.links import phone as phone_link
from roverd.links.phone import (
    BATCH,
    UDP_QUEUE,
    DatagramQueue,
    PhoneLink,
    PhoneUrl,
    PhoneUrlError,
)
from roverd.links.phone_conversion import RateBudget
from roverd.links.silence import SilenceWatchdog
from roverd.messages import GpsFix
from roverd.protocol.nmea import NmeaStream, sentence
from roverd.protocol.sensorserver import LocationReading, SensorReading, decode, encode_sensagram_event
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


async def _read_until_silent(gaps: list[float], silence_s: float, watchdog: bool,
                             clock: VirtualClock) -> tuple[int, float]:
    """Frames arrive after `gaps` (s), then none: (frames read, loop time from the last frame to the
    TimeoutError), with one SilenceWatchdog or with a timeout around every read, on the clock's virtual time
    (a 0.19 s gap against a 0.2 s silence is then exactly that, however loaded the machine)."""
    loop = asyncio.get_running_loop()
    frames = iter(gaps)
    n = 0
    last = loop.time()

    async def read() -> None:
        gap = next(frames, None)
        await asyncio.sleep(3600.0 if gap is None else gap)

    async def with_watchdog() -> None:
        nonlocal n, last
        async with asyncio.timeout(None) as deadline:
            with SilenceWatchdog(deadline, silence_s, clock) as dog:
                while True:
                    dog.restart()
                    await read()
                    n, last = n + 1, loop.time()

    async def per_read() -> None:
        nonlocal n, last
        while True:
            async with asyncio.timeout(silence_s):
                await read()
            n, last = n + 1, loop.time()

    with pytest.raises(TimeoutError):
        await (with_watchdog() if watchdog else per_read())
    return n, loop.time() - last


@pytest.mark.parametrize("gaps", [[0.01] * 30, [0.0] * 50 + [0.15, 0.19, 0.02], [0.19, 0.19, 0.19], []])
def test_silence_watchdog_times_out_like_a_timeout_around_every_read(gaps: list[float]) -> None:
    silence_s = 0.2
    clock = VirtualClock()
    n_dog, after_dog = clock.run(_read_until_silent(gaps, silence_s, watchdog=True, clock=clock))
    n_per_read, after_per_read = clock.run(_read_until_silent(gaps, silence_s, watchdog=False, clock=clock))
    # every frame that came within the silence is read, and the silence after the last is detected as soon
    assert n_dog == n_per_read == len(gaps)
    assert after_dog == pytest.approx(silence_s, abs=1e-9)
    assert after_per_read == pytest.approx(silence_s, abs=1e-9)


async def test_a_phone_socket_that_goes_silent_is_dropped_after_the_silence_and_reconnected(
        monkeypatch: pytest.MonkeyPatch) -> None:
    silence_s = 0.4  # below the 2 s heartbeat: no ping or pong comes within it either
    monkeypatch.setattr(phone_link, "WS_SILENCE_S", silence_s)
    phone = FakeSensorServer(fixture("sensorserver_multi_flat_east.json")[:20], [])
    ended: list[tuple[str, float]] = []
    loop = asyncio.get_running_loop()
    sent_last: list[float] = []

    async def handler(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse()
        await ws.prepare(request)
        for text in phone.imu if request.path == "/sensors/connect" else []:
            await ws.send_str(text)
        sent_last.append(loop.time())
        async for _ in ws:  # the socket stays open and answers pings, but sends nothing more
            pass
        ended.append((request.path, loop.time() - sent_last[-1]))
        return ws

    app = web.Application()
    app.router.add_get("/sensors/connect", handler)
    app.router.add_get("/gps", handler)
    phone.server = TestServer(app)
    await phone.server.start_server()
    link = PhoneLink(Bus(), FAST, [f"ws://127.0.0.1:{phone.server.port}"])
    async for _ in run_link(link):
        for _ in range(100):
            await asyncio.sleep(0.05)
            if sum(1 for p, _ in ended if p == "/sensors/connect") >= 2:
                break
    await phone.server.close()
    imu_ends = [dt for p, dt in ended if p == "/sensors/connect"]
    assert len(imu_ends) >= 2 and link.stats.reconnects >= 2  # dropped, reconnected, dropped again
    # each time within the silence (plus the close handshake), never before it
    assert all(silence_s - 0.02 <= dt < silence_s + 0.5 for dt in imu_ends[:2]), imu_ends
    assert link.stats.imu_samples > 0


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
    # The log's 298 lines arrive within a few tenths of a second, far faster than the receiver sent them.
    replay = FAST.model_copy(update={"max_nmea_lines_per_s": 10_000.0})
    link = PhoneLink(bus, replay, [f"nmea+tcp://127.0.0.1:{port}"])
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
    assert link.stats.rejected == 0 and link.stats.overrun == 0


async def test_nmea_over_tcp_faster_than_the_line_budget_is_cut_and_counted() -> None:
    lines = b"".join(gga(i) for i in range(2000))

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(lines)
        await writer.drain()
        await reader.read()  # until the link closes
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = PhoneLink(Bus(), FAST, [f"nmea+tcp://127.0.0.1:{port}"])
    async for _ in run_link(link):
        for _ in range(200):
            await asyncio.sleep(0.01)
            s = link.stats
            if s.gps_fixes + s.rejected + s.overrun >= 2000:
                break
    server.close()
    await server.wait_closed()
    s = link.stats
    assert s.gps_fixes + s.rejected + s.overrun == 2000  # every line published or counted
    assert s.overrun >= 2000 - 2 * PhoneConfig().max_nmea_lines_per_s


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


# --- bounded work, binds and senders ------------------------------------------------------------------------


def gga(i: int, lat: str = "4807.038") -> bytes:
    """A valid GGA of a distinct epoch (i seconds after midnight)."""
    h, rem = divmod(i % 86400, 3600)
    return (sentence(f"GPGGA,{h:02d}{rem // 60:02d}{rem % 60:02d}.00,{lat},N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
            + "\r\n").encode()


async def flood(link: PhoneLink, url: str, datagrams: list[bytes]) -> tuple[int, list[int]]:
    """Hand every datagram to the UDP protocol at once, then let the consumer run; returns the number of
    datagrams decoded and the number decoded between successive loop iterations (seen by a probe task)."""
    parsed = PhoneUrl.parse(url)
    queue = DatagramQueue(parsed, link.stats)
    for d in datagrams:
        queue.datagram_received(d, ("127.0.0.1", 40000))
    handled = [0]
    handle = link.handle_datagram

    def counting(*args: Any) -> None:
        handled[0] += 1
        handle(*args)

    link.handle_datagram = counting  # type: ignore[method-assign]
    consumer = asyncio.create_task(link.consume_datagrams(parsed, queue))
    per_iteration = []
    seen = 0
    for _ in range(10_000):  # one loop iteration per sleep(0)
        await asyncio.sleep(0)
        per_iteration.append(handled[0] - seen)
        seen = handled[0]
        if not queue.items and consumer.done() is False and per_iteration[-1] == 0 and seen:
            break
    consumer.cancel()
    await asyncio.gather(consumer, return_exceptions=True)
    return handled[0], per_iteration


async def test_udp_nmea_flood_work_per_wakeup_is_bounded_and_every_drop_counted() -> None:
    bus = Bus()
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all", maxlen=20_000)
    link = PhoneLink(bus, PhoneConfig(), ["nmea+udp://:10110"])
    n = 10_000
    handled, per_iteration = await flood(link, "nmea+udp://:10110", [gga(i) for i in range(n)])
    assert handled == UDP_QUEUE  # the queue kept the newest; the older datagrams were dropped and counted
    assert max(per_iteration) <= BATCH
    s = link.stats
    # each datagram is one fix-making line: published, rejected or dropped unread, nothing uncounted
    assert s.gps_fixes + s.rejected + s.overrun == n
    assert s.gps_fixes == len(gps.drain()) <= PhoneConfig().max_gps_fixes_per_s + 5
    assert s.overrun >= n - UDP_QUEUE


async def test_udp_sensagram_flood_work_per_wakeup_is_bounded_and_every_drop_counted() -> None:
    bus = Bus()
    link = PhoneLink(bus, PhoneConfig(max_sensor_messages_per_s=100.0), ["sensagram+udp://:8081"])
    readings = [0]
    on_reading = link.on_reading

    def counting(*args: Any) -> None:
        readings[0] += 1
        on_reading(*args)

    link.on_reading = counting  # type: ignore[method-assign]
    n = 10_000
    msgs = [encode_sensagram_event(SensorReading("accelerometer", (0.1, 0.2, 9.8), 10**9 + i * 5_000_000)).encode()
            for i in range(n)]
    handled, per_iteration = await flood(link, "sensagram+udp://:8081", msgs)
    assert handled == UDP_QUEUE and max(per_iteration) <= BATCH
    assert readings[0] <= 100 + 5  # the decoding budget: about one second's worth
    assert readings[0] + link.stats.rejected + link.stats.overrun == n


def test_udp_binds_loopback_unless_a_host_is_given() -> None:
    assert PhoneUrl.parse("nmea+udp://:10110").bind_host == "127.0.0.1"
    assert PhoneUrl.parse("sensagram+udp://:8081").bind_host == "127.0.0.1"
    assert PhoneUrl.parse("nmea+udp://0.0.0.0:10110").bind_host == "0.0.0.0"
    assert PhoneUrl.parse("nmea+udp://192.168.43.100:10110").bind_host == "192.168.43.100"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


async def test_empty_host_listens_on_loopback_only() -> None:
    port = free_udp_port()
    link = PhoneLink(Bus(), FAST, [f"nmea+udp://:{port}"])
    async for _ in run_link(link):
        for _ in range(100):
            await asyncio.sleep(0.01)
            if link.out["connected"]:
                break
        assert link.out["connected"]
        # Bound to 127.0.0.1 only, so another loopback address's port is still free (not with 0.0.0.0).
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
            other.bind(("127.0.0.2", port))


async def test_from_restricts_udp_senders_and_counts_the_others() -> None:
    port = free_udp_port()
    bus = Bus()
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    link = PhoneLink(bus, FAST, [f"nmea+udp://127.0.0.1:{port}?from=127.0.0.2,10.0.0.0/8"])
    async for _ in run_link(link):
        for _ in range(100):
            await asyncio.sleep(0.01)
            if link.out["connected"]:
                break
        for sender, i in (("127.0.0.1", 1), ("127.0.0.2", 2), ("127.0.0.3", 3)):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                tx.bind((sender, 0))
                tx.sendto(gga(i), ("127.0.0.1", port))
        for _ in range(100):
            await asyncio.sleep(0.01)
            if link.stats.refused_senders == 2 and link.stats.gps_fixes == 1:
                break
    assert link.stats.refused_senders == 2 and link.stats.gps_fixes == 1 and len(gps.drain()) == 1


async def test_credentials_in_a_phone_url_never_reach_the_log_or_the_statistics(
        caplog: pytest.LogCaptureFixture) -> None:
    port = free_udp_port()
    caplog.set_level(logging.DEBUG)
    with pytest.raises(PhoneUrlError) as refused:
        PhoneUrl.parse("ws://user:s3cret-pw@phone.local:99999")
    assert "s3cret-pw" not in str(refused.value) and "phone.local" in str(refused.value)
    link = PhoneLink(Bus(), FAST, [f"nmea+udp://user:s3cret-pw@127.0.0.1:{port}"])
    async for _ in run_link(link):
        for _ in range(100):
            await asyncio.sleep(0.01)
            if link.out["connected"]:
                break
    assert link.out["connected"] or "phone_listening" in caplog.text
    assert "s3cret-pw" not in caplog.text and "s3cret-pw" not in repr(link.out)
    assert f"nmea+udp://127.0.0.1:{port}" in caplog.text


@pytest.mark.parametrize("url", ["nmea+udp://:10110?from=phone", "nmea+udp://:10110?to=1.2.3.4",
                                 "sensagram+udp://:8081?from=300.1.1.1", "nmea+udp://:10110?from"])
def test_bad_from_is_refused(url: str) -> None:
    with pytest.raises(PhoneUrlError):
        PhoneUrl.parse(url)


def test_sender_allowed() -> None:
    u = PhoneUrl.parse("sensagram+udp://0.0.0.0:8081?from=192.168.43.1&from=10.1.0.0/16,fe80::1")
    assert u.sender_allowed("192.168.43.1") and u.sender_allowed("10.1.2.3") and u.sender_allowed("fe80::1%wlan0")
    assert u.sender_allowed("::ffff:192.168.43.1")
    assert not u.sender_allowed("192.168.43.2") and not u.sender_allowed("garbage")
    assert PhoneUrl.parse("nmea+udp://:1").sender_allowed("8.8.8.8")


def test_rate_budget() -> None:
    b = RateBudget(10.0)
    assert b.available(0.0) == 10 and b.take(0.0, 10) and not b.take(0.0)
    assert b.available(0.35) == 3 and b.available(100.0) == 10  # refills at the rate, up to the burst
    assert b.available(50.0) == 10  # a clock going backwards refills nothing


async def test_fix_far_from_the_previous_ones_is_rejected_and_counted() -> None:
    bus = Bus()
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    link = PhoneLink(bus, PhoneConfig(), [])
    home = LocationReading(48.1, 11.5, 500.0, 5.0)
    link.on_reading(home, 10.0)
    link.on_reading(LocationReading(-33.9, 151.2, 20.0, 5.0), 11.0)  # Sydney one second later
    link.on_reading(LocationReading(48.10001, 11.50001, 500.0, 5.0), 12.0)
    assert [(f.lat_deg, f.lon_deg) for f in gps.drain()] == [(48.1, 11.5), (48.10001, 11.50001)]
    assert link.stats.rejected == 1


# --- any bytes into the UDP receive path ----------------------------------------------------------------------


def valid_fix(f: GpsFix) -> bool:
    return (-90.0 <= f.lat_deg <= 90.0 and -180.0 <= f.lon_deg <= 180.0
            and (math.isnan(f.alt_m) or -1000.0 <= f.alt_m <= 20000.0)
            and math.isfinite(f.accuracy_m) and f.accuracy_m >= 0.0 and all(map(math.isfinite, f.cov_enu_m2))
            and (math.isnan(f.speed_mps) or 0.0 <= f.speed_mps <= 1000.0)
            and (math.isnan(f.bearing_deg) or 0.0 <= f.bearing_deg <= 360.0))


nmea_like = st.builds(
    lambda fields: sentence(",".join(fields)).encode(),
    st.lists(st.one_of(st.sampled_from(["GPGGA", "GNRMC", "GNGNS", "GPGST", "A", "N", "E", "W", "1", "M", ""]),
                       st.from_regex(r"[0-9]{4,6}(\.[0-9]{0,3})?", fullmatch=True),
                       st.floats(allow_nan=True).map(str)), min_size=1, max_size=16),
)


@settings(max_examples=150, deadline=None)
@given(scheme=st.sampled_from(["nmea+udp", "sensagram+udp"]),
       datagrams=st.lists(st.one_of(st.binary(max_size=200), nmea_like,
                                    st.dictionaries(st.sampled_from(["type", "values", "timestamp", "latitude",
                                                                     "longitude", "altitude", "accuracy"]),
                                                    st.one_of(st.floats(), st.integers(), st.text(max_size=30),
                                                              st.lists(st.floats(), max_size=4)))
                                    .map(lambda d: json.dumps(d).encode())), max_size=30))
def test_any_datagrams_are_counted_or_give_valid_messages(scheme: str, datagrams: list[bytes]) -> None:
    bus = Bus()
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all", maxlen=1000)
    imu = bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=1000)
    link = PhoneLink(bus, PhoneConfig(), [])
    url = PhoneUrl.parse(f"{scheme}://:9")
    stream = NmeaStream()
    budget = RateBudget(1000.0)
    readings = [0]
    on_reading = link.on_reading

    def counting(*args: Any) -> None:
        readings[0] += 1
        on_reading(*args)

    link.on_reading = counting  # type: ignore[method-assign]
    for i, d in enumerate(datagrams):
        link.handle_datagram(url, stream, budget, d, float(i))
    link.conversion.flush()
    assert all(valid_fix(f) for f in gps.drain())
    for s in imu.drain():
        assert all(math.isfinite(v) for part in (s.orientation_xyzw, s.angular_velocity_rps, s.linear_accel_mps2)
                   if part is not None for v in part)
    if scheme == "sensagram+udp":
        assert readings[0] + link.stats.rejected + link.stats.overrun == len(datagrams)


def test_the_apps_fixes_reach_the_bus_with_unknown_altitude_bearing_and_speed_as_nan() -> None:
    # SensorServer v6.4.0's /gps text (tests/fixtures/phone/apps): a moving fix, then one where Android had no
    # altitude, bearing or speed and wrote 0.0 for each
    doc = json.loads((Path(__file__).parent / "fixtures" / "phone" / "apps" / "sensorserver_v6.4.0_gps.json")
                     .read_text())
    bus = Bus()
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    link = PhoneLink(bus, PhoneConfig(), ["ws://127.0.0.1:9"])
    for i, m in enumerate(doc["messages"][:2]):
        r = decode(m["text"], "android.gps")
        assert isinstance(r, LocationReading)
        link.on_reading(r, 100.0 + i)
    moving, standing = gps.drain()
    assert isinstance(moving, GpsFix) and isinstance(standing, GpsFix)
    assert moving.alt_m == pytest.approx(5.3) and moving.bearing_deg == pytest.approx(271.5)
    assert math.isnan(standing.alt_m) and math.isnan(standing.bearing_deg) and math.isnan(standing.speed_mps)
