"""The simulated phone: SensorServer paths and JSON over a real local WebSocket, accepted by roverd's phone link."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
from collections.abc import AsyncIterator, Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar

import aiohttp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from roverd.bus import Bus
from roverd.clock import VirtualClock
from roverd.config import PhoneConfig
from roverd.links.phone import PhoneLink
from roverd.messages import ImuSample
from roverd.protocol import sensorserver
from roverd.protocol.sensorserver import LocationReading, SensorReading
from roverd.sim.phone import OrderedNormals, PhoneTiming, SensorTimeline, SimPhone, SimPhoneParams, _interpolate
from roverd.sim.realtime import RealTimeRunner
from roverd.sim.rover import RoverParams, SimRover, heading_from_rotation
from roverd.sim.sensors import ImuReading
from roverd.topics import PHONE_GPS, PHONE_IMU

T = TypeVar("T")
SPEED = 5.0
TIMEOUT_S = 5.0
TYPES = ["android.sensor.accelerometer", "android.sensor.gyroscope", "android.sensor.rotation_vector",
         "android.sensor.magnetic_field"]


@dataclass
class Rig:
    rover: SimRover
    phone: SimPhone
    session: aiohttp.ClientSession


@pytest.fixture
def rover() -> SimRover:
    """Built outside the event loop: loading a world and its geodesy takes tens of ms."""
    return SimRover(params=RoverParams().noiseless(), seed=3)


@pytest.fixture
async def rig(rover: SimRover) -> AsyncIterator[Rig]:
    runner = RealTimeRunner(rover, speed=SPEED)
    phone = SimPhone(runner)
    await phone.start()
    task = asyncio.create_task(runner.run(), name="sim_runner")
    async with aiohttp.ClientSession() as session:
        yield Rig(rover, phone, session)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    await phone.close()
    await phone.close()  # safe twice


async def receive(ws: aiohttp.ClientWebSocketResponse, n: int) -> list[str]:
    out: list[str] = []
    async with asyncio.timeout(TIMEOUT_S):
        while len(out) < n:
            msg = await ws.receive()
            assert msg.type == aiohttp.WSMsgType.TEXT, msg
            out.append(msg.data)
    return out


async def test_sensors_socket_streams_the_imu_in_the_phone_frame(rig: Rig) -> None:
    path = "/sensors/connect?types=" + json.dumps(TYPES)
    async with rig.session.ws_connect(rig.phone.url + path) as ws:
        texts = await receive(ws, 80)
    assert all(json.loads(t)["type"] in TYPES for t in texts)
    readings = [sensorserver.decode(t) for t in texts]
    assert all(isinstance(r, SensorReading) for r in readings)
    by_kind: dict[str, list[SensorReading]] = {}
    for r in readings:
        assert isinstance(r, SensorReading)
        by_kind.setdefault(r.kind, []).append(r)
    assert set(by_kind) == {"accelerometer", "gyroscope", "rotation_vector", "magnetic_field"}
    acc = by_kind["accelerometer"]
    # Standing still, noiseless: specific force is gravity along phone +z (float32 on the wire).
    assert acc[-1].values == pytest.approx((0.0, 0.0, 9.80665), abs=1e-5)
    # The app's default 5 Hz on the phone's boot clock (which has its own large offset), each sensor at its
    # own phase with a little jitter, as Android stamps sensor events.
    stamps = [r.timestamp_ns for r in acc]
    assert all(abs(b - a - 200_000_000) < 5_000_000 for a, b in zip(stamps, stamps[1:], strict=False))
    assert stamps[0] > rig.rover.params.sensors.clock.boot_offset_s * 1e9
    gyro = [r.timestamp_ns for r in by_kind["gyroscope"]]
    phase = [(g - a) % 200_000_000 for a, g in zip(stamps, gyro, strict=False)]
    assert all(abs(p - 37_000_000) < 5_000_000 for p in phase), phase
    rot = by_kind["rotation_vector"][-1]
    assert len(rot.values) == 5 and rot.values[3] >= 0.0
    # Facing west in truth; the quaternion is referenced to magnetic north (declination -5.6 deg).
    decl = rig.rover.world.datum.declination_rad
    assert heading_from_rotation(rot.values[:4], decl) == pytest.approx(math.pi, abs=1e-4) or \
        heading_from_rotation(rot.values[:4], decl) == pytest.approx(-math.pi, abs=1e-4)
    # The magnetometer sees Earth's field pointing to magnetic north through the same orientation.
    mag = by_kind["magnetic_field"][-1].values
    world = Rotation.from_quat(rot.values[:4]).apply(mag)
    assert math.degrees(math.atan2(world[0], world[1])) == pytest.approx(0.0, abs=5.0)
    assert math.hypot(*mag) == pytest.approx(math.hypot(25.0, 38.0), abs=2.0)


async def closed_with(session: aiohttp.ClientSession, url: str) -> tuple[int | None, str]:
    """Open a socket as the app accepts every handshake, then return the close code and reason it sends."""
    async with session.ws_connect(url) as ws:
        async with asyncio.timeout(TIMEOUT_S):
            msg = await ws.receive()
    assert msg.type == aiohttp.WSMsgType.CLOSE, msg
    return msg.data, msg.extra


async def test_single_sensor_socket_has_no_type_field_and_bad_types_are_refused(rig: Rig) -> None:
    async with rig.session.ws_connect(rig.phone.url + "/sensor/connect?type=android.sensor.gyroscope") as ws:
        texts = await receive(ws, 5)
    assert all("type" not in json.loads(t) for t in texts)
    gyro = sensorserver.decode(texts[-1], "android.sensor.gyroscope")
    assert isinstance(gyro, SensorReading) and gyro.kind == "gyroscope"
    url = rig.phone.url
    assert await closed_with(rig.session, url + "/sensor/connect?type=android.sensor.light") == (
        4001, "Sensor of type android.sensor.light not found")
    assert await closed_with(rig.session, url + "/sensors/connect?types=oops") == (
        4006, "Syntax error : oops is not valid JSON array")


# The app's refusals, from SensorWebSocketServer.kt (v6.4.0): the handshake completes, then a close with its code.
@pytest.mark.parametrize(("path", "code"), [
    ("/nothing", 4002),
    ("/sensor/connect", 4003),
    ("/sensor/connect?type=", 4008),
    ("/sensors/connect", 4003),
    ('/sensors/connect?types=["android.sensor.gyroscope"]', 4007),
    ("/sensors/connect?types=[]", 4008),
    ('/sensors/connect?types=["android.sensor.gyroscope","android.sensor.light"]', 4001),
])
async def test_bad_requests_are_closed_after_the_handshake_with_the_apps_codes(
        rig: Rig, path: str, code: int) -> None:
    got, _ = await closed_with(rig.session, rig.phone.url + path)
    assert got == code


async def test_paths_and_types_are_matched_without_case_as_the_app_does(rig: Rig) -> None:
    path = '/SENSORS/Connect?types=["ANDROID.SENSOR.Gyroscope","android.sensor.ACCELEROMETER"]'
    async with rig.session.ws_connect(rig.phone.url + path) as ws:
        texts = await receive(ws, 4)
    assert {json.loads(t)["type"] for t in texts} <= set(TYPES)


async def test_missing_sensors_permission_and_stop_close_as_the_app_does(rig: Rig) -> None:
    rig.phone.params = dataclasses.replace(rig.phone.params, missing_sensors=frozenset({"gyroscope"}),
                                           location_permission=False)
    url = rig.phone.url
    code, reason = await closed_with(rig.session, url + "/sensors/connect?types=" + json.dumps(TYPES[:3]))
    assert (code, reason) == (4001, "sensor of type android.sensor.gyroscope not found")
    assert sensorserver.missing_sensor(reason) == "gyroscope"
    assert (await closed_with(rig.session, url + "/gps"))[0] == 4009
    async with rig.session.ws_connect(url + "/sensors/connect?types=" + json.dumps(TYPES[::2])) as ws:
        await receive(ws, 2)
        await rig.phone.close()
        async with asyncio.timeout(TIMEOUT_S):
            while (msg := await ws.receive()).type == aiohttp.WSMsgType.TEXT:
                pass
    assert (msg.type, msg.data, msg.extra) == (aiohttp.WSMsgType.CLOSE, 4004, "Server stopped")


async def test_gps_socket_sends_fixes_and_answers_last_known_location(rig: Rig) -> None:
    async with rig.session.ws_connect(rig.phone.url + "/gps") as ws:
        texts = await receive(ws, 2)
        fixes = [sensorserver.decode(t, "android.gps") for t in texts]
        await ws.send_str("getLastKnownLocation")
        (last_text,) = await receive(ws, 1)
    for fix in fixes:
        assert isinstance(fix, LocationReading) and not fix.last_known
    a, b = fixes
    assert isinstance(a, LocationReading) and isinstance(b, LocationReading)
    assert b.time_ms is not None and a.time_ms is not None and b.time_ms - a.time_ms == 1000
    assert b.elapsed_realtime_ns is not None and a.elapsed_realtime_ns is not None
    assert b.elapsed_realtime_ns - a.elapsed_realtime_ns == 1_000_000_000
    w = rig.rover.world
    x, y = w.from_geodetic(b.latitude_deg, b.longitude_deg)
    assert (x, y) == pytest.approx((w.start.x_m, w.start.y_m), abs=1e-3)  # noiseless
    last = sensorserver.decode(last_text, "android.gps")
    assert isinstance(last, LocationReading) and last.last_known


# PhoneLink's own connection setup can exceed the 50 ms budget on a loaded machine; that is covered by
# its tests, here the point is that it accepts the simulator unchanged.
@pytest.mark.allow_blocking
async def test_the_daemons_phone_link_accepts_the_simulated_phone(rig: Rig) -> None:
    bus = Bus()
    imu = bus.get(PHONE_IMU).subscribe("t", policy="all")
    gps = bus.get(PHONE_GPS).subscribe("t", policy="all")
    decl_deg = math.degrees(rig.rover.world.datum.declination_rad)
    link = PhoneLink(bus, PhoneConfig(magnetic_declination_deg=decl_deg), [rig.phone.url])
    task = asyncio.create_task(link.run(), name="phone_link")
    try:
        async with asyncio.timeout(TIMEOUT_S):
            async for sample in imu:
                if sample.orientation_xyzw is not None:
                    break
        # With the world's declination configured, the link's ENU yaw is the true yaw: facing west.
        yaw = Rotation.from_quat(sample.orientation_xyzw).as_euler("xyz")[2]
        assert abs(math.remainder(yaw - math.pi, math.tau)) < math.radians(1.0)
        async with asyncio.timeout(TIMEOUT_S):
            fix = await anext(aiter(gps))
        x, y = rig.rover.world.from_geodetic(fix.lat_deg, fix.lon_deg)
        assert math.hypot(x - rig.rover.world.start.x_m, y - rig.rover.world.start.y_m) < 0.01
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def _on_virtual_time(clock: VirtualClock, main: Coroutine[Any, Any, T]) -> T:
    """clock.run(main), failing as conftest does for a test's own loop when main leaves a task running
    (asyncio.Runner would cancel it without a word)."""

    async def checked() -> T:
        result = await main
        me = asyncio.current_task()
        leaked = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
        assert not leaked, f"tasks left running: {[t.get_name() for t in leaked]}"
        return result

    return clock.run(checked())


def _link_against(rover: SimRover, params: SimPhoneParams, seconds: float,
                  config: PhoneConfig, speed: float = 1.0) -> tuple[dict[str, Any], SimPhone, list[ImuSample]]:
    """Run the daemon's phone link for `seconds` against a phone so made, on virtual time: the simulator, the
    app's WebSocket server and the link share one VirtualClock (real loopback sockets, time jumping whenever all
    of them wait), so the counts below carry no scheduling noise of a loaded machine."""
    clock = VirtualClock()

    async def run() -> tuple[dict[str, Any], SimPhone, list[ImuSample]]:
        runner = RealTimeRunner(rover, speed=speed, clock=clock)
        phone = SimPhone(runner, params)
        await phone.start()
        bus = Bus()
        imu = bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=100_000)
        link = PhoneLink(bus, config, [phone.url], clock=clock)
        tasks = [asyncio.create_task(runner.run(), name="sim_runner"), asyncio.create_task(link.run(), name="link")]
        try:
            await asyncio.sleep(seconds)
            out = dict(link.out)  # the state while it runs
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await phone.close()
        return out, phone, imu.drain()

    return _on_virtual_time(clock, run())


FAST_RETRY = PhoneConfig(reconnect_min_s=0.05, reconnect_max_s=0.2)
AT_50_HZ = PhoneTiming(rate_hz=50.0)  # the app set to 20000 us, each sensor at its own phase


def test_a_gps_socket_closed_for_the_permission_leaves_the_imu_at_its_full_rate(rover: SimRover) -> None:
    params = SimPhoneParams(location_permission=False, timing=AT_50_HZ)
    link, phone, samples = _link_against(rover, params, 3.0, FAST_RETRY)
    full = [s for s in samples if s.orientation_xyzw and s.angular_velocity_rps and s.linear_accel_mps2]
    # 3 s at the simulated phone's 50 Hz is 150 samples; with both sockets tied to one another each 4009
    # would drop the IMU socket too, and reconnecting it over and over leaves a handful.
    assert len(full) >= 120, len(full)
    assert phone.refused.get(4009, 0) >= 2  # the GPS socket was asked again, on its own
    assert link["connected"] is True
    assert link["problem"] is not None and link["problem"].startswith("location permission missing")


def test_a_phone_without_a_gyroscope_streams_the_rest_and_says_so(rover: SimRover) -> None:
    params = SimPhoneParams(missing_sensors=frozenset({"gyroscope"}), timing=AT_50_HZ)
    link, phone, samples = _link_against(rover, params, 1.5, FAST_RETRY)
    assert phone.refused == {4001: 1}  # asked once, then without the gyroscope
    with_heading = [s for s in samples if s.orientation_xyzw and s.linear_accel_mps2]
    assert len(with_heading) >= 40 and all(s.angular_velocity_rps is None for s in samples)
    assert link["problem"] == ("phone has no gyroscope: using accelerometer and rotation vector "
                               "(no yaw rate from the phone)")
    assert link["orientation_source"] == "rotation_vector"


def test_an_app_before_5_gives_the_gps_on_location(rover: SimRover) -> None:
    link, phone, _ = _link_against(rover, SimPhoneParams(serves_gps=False, timing=AT_50_HZ), 2.5, FAST_RETRY)
    assert phone.refused == {4002: 1} and link["gps_fixes"] >= 1
    assert link["problem"] == "the phone app serves no /gps (SensorServer before 5): using /location for the GPS"


def test_at_the_apps_default_5_hz_the_link_pairs_each_sensor_by_its_own_time(rover: SimRover) -> None:
    # gyroscope 150 ms and rotation vector 140 ms after the accelerometer: nothing within ms of anything else
    timing = PhoneTiming(rate_hz=5.0, offsets_s=(("accelerometer", 0.0), ("gyroscope", 0.150),
                                                 ("rotation_vector", 0.140), ("magnetic_field", 0.075)))
    _, _, samples = _link_against(rover, SimPhoneParams(timing=timing), 3.0, FAST_RETRY, speed=4.0)
    with_q = [s for s in samples if s.orientation_xyzw is not None]
    complete = [s for s in with_q if s.angular_velocity_rps is not None and s.linear_accel_mps2 is not None]
    assert len(with_q) >= 40  # 12 s simulated at 5 Hz, less the connection's start
    assert len(complete) >= 0.95 * len(with_q) - 1, (len(complete), len(with_q))


def _yaw(q: tuple[float, float, float, float]) -> float:
    return float(Rotation.from_quat(q).as_euler("xyz")[2])


# Each fallback against the simulated phone configured without the sensors above it. A phone without a
# gyroscope has no rotation vector or game rotation vector either (AOSP fuses both from the gyroscope); the app
# refuses the first missing type it meets with 4001, and the link falls back step by step.
NO_GYRO = {"gyroscope", "rotation_vector", "game_rotation_vector"}
FALLBACKS = [
    ({"rotation_vector"}, "game_rotation_vector+magnetometer",
     "phone has no rotation vector: using accelerometer, gyroscope, game rotation vector and magnetic field "
     "(heading from the game rotation vector, turned to north by the magnetometer)"),
    (NO_GYRO, "geomagnetic_rotation_vector",
     "phone has no gyroscope, rotation vector and game rotation vector: using accelerometer and geomagnetic "
     "rotation vector (no yaw rate from the phone; heading from the geomagnetic rotation vector)"),
    (NO_GYRO | {"geomagnetic_rotation_vector"}, "accelerometer+magnetometer",
     "phone has no gyroscope, rotation vector, game rotation vector and geomagnetic rotation vector: using "
     "accelerometer and magnetic field (no yaw rate from the phone; heading from the accelerometer and "
     "magnetometer)"),
]


@pytest.mark.parametrize(("missing", "source", "problem"), FALLBACKS)
def test_a_phone_without_the_rotation_vector_still_gives_fusion_a_heading(
        rover: SimRover, missing: set[str], source: str, problem: str) -> None:
    decl_deg = math.degrees(rover.world.datum.declination_rad)
    config = PhoneConfig(magnetic_declination_deg=decl_deg, reconnect_min_s=0.05, reconnect_max_s=0.2)
    params = SimPhoneParams(missing_sensors=frozenset(missing), timing=AT_50_HZ)
    link, phone, samples = _link_against(rover, params, 2.0, config)
    assert phone.refused == {4001: len(missing)}  # one missing type at a time, as the app names them
    headed = [s for s in samples if s.orientation_xyzw is not None]
    assert len(headed) >= 40
    # a yaw rate only from a gyroscope the phone has (the first few samples, before the link knows each
    # sensor's period, may miss a part)
    with_rate = [s for s in headed if s.angular_velocity_rps is not None]
    if "gyroscope" in missing:
        assert not with_rate
    else:
        assert len(with_rate) >= 0.95 * len(headed) - 3, (len(with_rate), len(headed))
    # facing west in truth, through the world's declination: the true heading, within the compass noise
    # (0.5 uT on a 25 uT horizontal field: 1.1 deg sigma), whatever the game rotation vector's own reference
    assert all(abs(math.remainder(_yaw(s.orientation_xyzw) - math.pi, math.tau)) < math.radians(5.0)
               for s in headed if s.orientation_xyzw is not None)
    assert (link["orientation_source"], link["problem"]) == (source, problem)


def test_a_phone_without_a_magnetometer_gives_no_heading_and_says_so(rover: SimRover) -> None:
    # no magnetometer: no rotation vector, no geomagnetic one, nothing to turn the game rotation vector north
    missing = {"magnetic_field", "rotation_vector", "geomagnetic_rotation_vector"}
    params = SimPhoneParams(missing_sensors=frozenset(missing), timing=AT_50_HZ)
    link, phone, samples = _link_against(rover, params, 2.0, FAST_RETRY)
    assert phone.refused == {4001: 3}
    assert len(samples) >= 40 and all(s.orientation_xyzw is None for s in samples)
    full = [s for s in samples if s.angular_velocity_rps is not None and s.linear_accel_mps2 is not None]
    assert len(full) >= 0.95 * len(samples) - 3, (len(full), len(samples))
    assert link["orientation_source"] is None
    assert link["problem"] == ("phone has no rotation vector, magnetic field and geomagnetic rotation vector: "
                               "using accelerometer and gyroscope (no heading from the phone)")


def test_the_app_stopping_is_one_problem_line(rover: SimRover) -> None:
    clock = VirtualClock()

    async def run() -> dict[str, Any]:
        runner = RealTimeRunner(rover, speed=1.0, clock=clock)
        phone = SimPhone(runner, SimPhoneParams(timing=AT_50_HZ))
        await phone.start()
        link = PhoneLink(Bus(), FAST_RETRY, [phone.url], clock=clock)
        tasks = [asyncio.create_task(runner.run(), name="sim_runner"), asyncio.create_task(link.run(), name="link")]
        try:
            for _ in range(100):
                await asyncio.sleep(0.05)
                if link.out.get("connected"):
                    break
            await phone.close()  # Stop in the app: every socket closed with 4004
            for _ in range(100):
                await asyncio.sleep(0.05)
                if link.out.get("problem") is not None:
                    break
            await asyncio.sleep(0.5)  # the retries find nothing listening: the app's last word stays
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        return link.out

    out = _on_virtual_time(clock, run())
    assert out["problem"] == ("the phone app's server was stopped (Stop pressed or the app closed): "
                              "reconnecting when it runs")


def test_at_5_hz_each_orientation_reaches_fusion_at_its_own_time_within_one_period(rover: SimRover) -> None:
    # The app's default 5 Hz, gyroscope 150 ms and rotation vector 140 ms after the accelerometer. What fusion
    # reads on phone/imu: each orientation reading, stamped with its own time (not the accelerometer's, 140 ms
    # earlier), complete with the other parts, published within one period of the reading's arrival (measured
    # against a second client of the app). On virtual time, the simulator, the app's server, the link and both
    # clients on one clock: what holds a reading back is the link's pairing, never a loaded machine.
    timing = PhoneTiming(rate_hz=5.0, offsets_s=(("accelerometer", 0.0), ("gyroscope", 0.150),
                                                 ("rotation_vector", 0.140)))
    clock = VirtualClock()
    arrived: list[tuple[float, ImuSample]] = []
    rv_arrivals: dict[float, float] = {}  # the app's rotation vector stamps (device s) -> arrival (clock s)

    async def run() -> None:
        runner = RealTimeRunner(rover, speed=1.0, clock=clock)
        phone = SimPhone(runner, SimPhoneParams(timing=timing))
        await phone.start()
        bus = Bus()
        imu = bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=10_000)
        link = PhoneLink(bus, FAST_RETRY, [phone.url], clock=clock)

        async def fusion_side() -> None:
            async for s in imu:
                arrived.append((clock.now(), s))

        async def app_side(session: aiohttp.ClientSession) -> None:  # what the app sends, seen by a second client
            async with session.ws_connect(phone.url + "/sensor/connect?type=android.sensor.rotation_vector") as ws:
                async for msg in ws:
                    rv_arrivals[json.loads(msg.data)["timestamp"] * 1e-9] = clock.now()

        async with aiohttp.ClientSession() as session:
            tasks = [asyncio.create_task(c, name=n) for c, n in (
                (runner.run(), "sim_runner"), (link.run(), "link"), (fusion_side(), "fusion"),
                (app_side(session), "app"))]
            try:
                await asyncio.sleep(8.0)
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                await phone.close()

    _on_virtual_time(clock, run())
    with_q = [(at, s) for at, s in arrived if s.orientation_xyzw is not None]
    assert with_q
    first = with_q[0][1].device_t_s
    sent = [d for d in rv_arrivals if first <= d <= with_q[-1][1].device_t_s]
    assert len(sent) >= 35  # 8 s at 5 Hz, less the connection's start

    def own(s: ImuSample) -> float | None:
        return next((d for d in rv_arrivals if abs(s.device_t_s - d) < 1e-6), None)

    # stamped at the orientation's own time: every orientation sample's device time is a rotation vector's
    assert all(own(s) is not None for _, s in with_q)
    in_time = [s for at, s in with_q if s.angular_velocity_rps is not None and s.linear_accel_mps2 is not None
               and at - rv_arrivals[own(s) or 0.0] <= 0.2]
    assert len(in_time) >= 0.95 * len(sent), (len(in_time), len(sent))


def test_the_game_rotation_vector_leaves_the_other_sensors_events_as_they_were() -> None:
    # its jitter comes from a stream of its own: a seeded run's accelerometer, gyroscope and rotation vector
    # are the same with it in the timing or not
    full = PhoneTiming()
    assert "game_rotation_vector" in dict(full.offsets_s)
    without = PhoneTiming(offsets_s=tuple(o for o in full.offsets_s if o[0] != "game_rotation_vector"))

    def events(timing: PhoneTiming) -> list[tuple[str, float]]:
        timeline = SensorTimeline(timing, np.random.default_rng([3, 0x54494D45]))
        out = []
        for k in range(1000):  # 10 s
            r = ImuReading(t_s=k * 0.01, boot_ns=k * 10_000_000, accel_mps2=(0.0, 0.0, 9.8),
                           gyro_rps=(0.0, 0.0, 0.1), rotation_xyzw=(0.0, 0.0, 0.0, 1.0), heading_accuracy_rad=0.1)
            out += [(kind, ev.t_s) for kind, ev in timeline.events(r) if kind != "game_rotation_vector"]
        return out

    with_game = events(full)
    assert len(with_game) == 250 and with_game == events(without)  # 5 sensors at 5 Hz


def test_a_phone_without_an_accelerometer_streams_the_rest_and_says_so(rover: SimRover) -> None:
    params = SimPhoneParams(missing_sensors=frozenset({"accelerometer"}), timing=AT_50_HZ)
    link, phone, samples = _link_against(rover, params, 1.5, FAST_RETRY)
    assert phone.refused == {4001: 1}
    assert len(samples) >= 40 and all(s.linear_accel_mps2 is None for s in samples)
    assert sum(s.orientation_xyzw is not None and s.angular_velocity_rps is not None for s in samples) >= 40
    assert (link["orientation_source"], link["problem"]) == (
        "rotation_vector", "phone has no accelerometer: using gyroscope and rotation vector "
                           "(no acceleration from the phone)")


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), block=st.integers(1, 300), jitter_s=st.floats(1e-6, 0.05))
def test_blocked_jitter_draws_are_the_generators_draws_one_by_one(seed: int, block: int, jitter_s: float) -> None:
    # SensorTimeline fetches its jitter in blocks; each value and its order must be what rng.normal(0, s)
    # gives call by call, so seeded runs keep their events (the recorded field loop compares them all)
    blocked = OrderedNormals(np.random.default_rng(seed), block=block)
    one_by_one = np.random.default_rng(seed)
    for _ in range(700):
        assert 0.0 + jitter_s * blocked.next() == float(one_by_one.normal(0.0, jitter_s))


def _interpolate_reference(a: ImuReading, b: ImuReading, t_s: float) -> ImuReading:
    """The interpolation as generic vector code (sums and lerps by component): what _interpolate's written-out
    arithmetic must equal to the bit."""
    if abs(b.t_s - t_s) < 1e-6 or b.t_s <= a.t_s:
        return b
    if abs(a.t_s - t_s) < 1e-6:
        return a
    f = (t_s - a.t_s) / (b.t_s - a.t_s)

    def lerp(u: tuple[float, ...], v: tuple[float, ...]) -> tuple[float, ...]:
        return tuple(x + f * (y - x) for x, y in zip(u, v, strict=True))

    qa, qb = a.rotation_xyzw, b.rotation_xyzw
    sign = -1.0 if sum(x * y for x, y in zip(qa, qb, strict=True)) < 0 else 1.0
    q = [x + f * (sign * y - x) for x, y in zip(qa, qb, strict=True)]
    n = math.sqrt(sum(c * c for c in q))
    return ImuReading(t_s, round(a.boot_ns + f * (b.boot_ns - a.boot_ns)), lerp(a.accel_mps2, b.accel_mps2),  # type: ignore[arg-type]
                      lerp(a.gyro_rps, b.gyro_rps), (q[0] / n, q[1] / n, q[2] / n, q[3] / n),  # type: ignore[arg-type]
                      a.heading_accuracy_rad + f * (b.heading_accuracy_rad - a.heading_accuracy_rad))


_component = st.floats(-50.0, 50.0)
_readings = st.builds(
    ImuReading, t_s=st.floats(0.0, 100.0), boot_ns=st.integers(0, 10**12),
    accel_mps2=st.tuples(_component, _component, _component), gyro_rps=st.tuples(_component, _component, _component),
    rotation_xyzw=st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(c * c for c in q) > 1e-6),
    heading_accuracy_rad=st.floats(0.0, 3.0))


@settings(max_examples=300, deadline=None)
@given(a=_readings, dt=st.floats(0.0, 0.1), f=st.floats(0.0, 1.0), b=_readings)
def test_interpolation_equals_the_generic_form_to_the_bit(a: ImuReading, dt: float, f: float, b: ImuReading) -> None:
    b = dataclasses.replace(b, t_s=a.t_s + dt)
    t = a.t_s + f * dt
    assert repr(_interpolate(a, b, t)) == repr(_interpolate_reference(a, b, t))  # repr: -0.0 is not 0.0
