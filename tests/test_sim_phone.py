"""The simulated phone: SensorServer paths and JSON over a real local WebSocket, accepted by roverd's phone link."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass

import aiohttp
import pytest
from scipy.spatial.transform import Rotation

from roverd.bus import Bus
from roverd.config import PhoneConfig
from roverd.links.phone import PhoneLink
from roverd.protocol import sensorserver
from roverd.protocol.sensorserver import LocationReading, SensorReading
from roverd.sim.phone import SimPhone
from roverd.sim.realtime import RealTimeRunner
from roverd.sim.rover import RoverParams, SimRover, heading_from_rotation
from roverd.topics import PHONE_GPS, PHONE_IMU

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
    # 50 Hz on the phone's boot clock, which has its own large offset.
    stamps = [r.timestamp_ns for r in acc]
    assert {b - a for a, b in zip(stamps, stamps[1:], strict=False)} == {20_000_000}
    offset_ns = rig.rover.params.sensors.clock.boot_offset_s * 1e9
    assert stamps[0] - offset_ns == pytest.approx(round(stamps[0] - offset_ns, -7), abs=1e6)
    assert stamps[0] > offset_ns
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


async def test_single_sensor_socket_has_no_type_field_and_bad_types_are_refused(rig: Rig) -> None:
    async with rig.session.ws_connect(rig.phone.url + "/sensor/connect?type=android.sensor.gyroscope") as ws:
        texts = await receive(ws, 5)
    assert all("type" not in json.loads(t) for t in texts)
    gyro = sensorserver.decode(texts[-1], "android.sensor.gyroscope")
    assert isinstance(gyro, SensorReading) and gyro.kind == "gyroscope"
    with pytest.raises(aiohttp.WSServerHandshakeError):
        await rig.session.ws_connect(rig.phone.url + "/sensor/connect?type=android.sensor.light")
    with pytest.raises(aiohttp.WSServerHandshakeError):
        await rig.session.ws_connect(rig.phone.url + "/sensors/connect?types=oops")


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
