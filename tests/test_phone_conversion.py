"""The phone's conversion without sockets: what the link and a headless scenario both publish from readings."""

from __future__ import annotations

import math

import pytest
from scipy.spatial.transform import Rotation

from roverd.bus import Bus
from roverd.config import Config, PhoneConfig
from roverd.links.phone import PhoneLink
from roverd.links.phone_conversion import PhoneConversion
from roverd.messages import CmdVel, GpsFix, ImuSample, MotorCmd
from roverd.protocol.sensorserver import LocationReading, SensorReading
from roverd.sim.headless import END_HOLD_S, Silence, run_headless
from roverd.sim.scenarios import Scenario, Segment
from roverd.topics import CMD_VEL, MOTOR_CMD, PHONE_GPS, PHONE_IMU

DEVICE_OFFSET_S = 5000.0  # the phone booted long before the laptop's clock started
RATE_HZ = 50.0


def readings(seconds: float, yaw_rate_rps: float = 0.2) -> list[tuple[SensorReading | LocationReading, float]]:
    """A phone lying flat, screen up, its top edge to magnetic north (the rotation vector is the identity),
    at 50 Hz per sensor with the gyroscope and rotation vector a few ms after the accelerometer, and a GPS fix
    each second taken 0.3 s before it arrives; (reading, laptop receipt time) with 4 ms of transport delay."""
    out: list[tuple[SensorReading | LocationReading, float]] = []
    for i in range(round(seconds * RATE_HZ)):
        t = i / RATE_HZ
        for kind, lag_s, values in (("accelerometer", 0.0, (0.0, 0.0, 9.81)),
                                    ("gyroscope", 0.004, (0.0, 0.0, yaw_rate_rps)),
                                    ("rotation_vector", 0.007, (0.0, 0.0, 0.0, 1.0, 0.05))):
            dev = t + lag_s + DEVICE_OFFSET_S
            out.append((SensorReading(kind, values, round(dev * 1e9), 3), t + lag_s + 0.004))  # type: ignore[arg-type]
        if i % round(RATE_HZ) == 0 and i:
            fix_dev = t - 0.3 + DEVICE_OFFSET_S
            out.append((LocationReading(48.1 + 1e-6 * i, 11.5, 500.0, 4.0, elapsed_realtime_ns=round(fix_dev * 1e9)),
                        t + 0.002))
    return out


def _yaw(s: ImuSample) -> float:
    assert s.orientation_xyzw is not None
    return float(Rotation.from_quat(s.orientation_xyzw).as_euler("xyz")[2])


def test_the_link_publishes_what_the_conversion_alone_publishes() -> None:
    # headless feeds a bare PhoneConversion; the daemon's link feeds its own from sockets: same messages
    config = PhoneConfig(magnetic_declination_deg=10.0)
    link_bus, conv_bus = Bus(), Bus()
    link_imu = link_bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=1000)
    link_gps = link_bus.get(PHONE_GPS).subscribe("t", policy="all", maxlen=100)
    conv_imu = conv_bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=1000)
    conv_gps = conv_bus.get(PHONE_GPS).subscribe("t", policy="all", maxlen=100)
    link = PhoneLink(link_bus, config, [])
    conversion = PhoneConversion(conv_bus, config)
    for r, now in readings(4.0):
        link.on_reading(r, now)
        conversion.on_reading(r, now)
    samples, fixes = conv_imu.drain(), conv_gps.drain()
    assert [repr(m) for m in link_imu.drain()] == [repr(m) for m in samples]
    assert [repr(m) for m in link_gps.drain()] == [repr(m) for m in fixes]
    assert (link.stats.imu_samples, link.stats.gps_fixes) == (conversion.stats.imu_samples, len(fixes)) == (
        len(samples), 3)
    # one sample per accelerometer period with all three parts, stamped on the laptop's clock (the phone's
    # 5000 s offset mapped away, within the 4 ms transport delay), heading the mount and declination give:
    # the phone's top edge (base_link x) to magnetic north, 10 deg east of true north, is an ENU yaw of 80 deg
    complete = [s for s in samples if s.orientation_xyzw is not None and s.angular_velocity_rps is not None
                and s.linear_accel_mps2 is not None]
    assert len(complete) >= 0.95 * len(samples) and len(samples) >= 190
    assert all(abs(s.t - (s.device_t_s - DEVICE_OFFSET_S)) < 0.02 for s in samples)
    assert all(abs(math.degrees(_yaw(s)) - 80.0) < 0.01 for s in complete)
    assert all(s.angular_velocity_rps is not None and s.angular_velocity_rps[2] == pytest.approx(0.2)
               for s in complete)
    # a fix is stamped when it was taken, 0.3 s before it arrived, once the phone's clock is known
    assert all(isinstance(f, GpsFix) for f in fixes)
    assert [round(f.t, 2) for f in fixes] == [0.7, 1.7, 2.7]


def test_each_missing_sensor_moves_the_heading_to_the_next_source() -> None:
    conversion = PhoneConversion(Bus(), PhoneConfig())
    assert conversion.imu_kinds == ("accelerometer", "gyroscope", "rotation_vector")
    assert conversion.orientation_source == "rotation_vector"
    assert not conversion.sensor_missing("magnetic_field")  # not asked for: nothing changes
    assert conversion.missing == () and conversion.orientation_source == "rotation_vector"
    steps = [
        ("rotation_vector", "game_rotation_vector+magnetometer",
         ("accelerometer", "gyroscope", "game_rotation_vector", "magnetic_field")),
        ("gyroscope", "game_rotation_vector+magnetometer", ("accelerometer", "game_rotation_vector", "magnetic_field")),
        ("game_rotation_vector", "geomagnetic_rotation_vector", ("accelerometer", "geomagnetic_rotation_vector")),
        ("geomagnetic_rotation_vector", "accelerometer+magnetometer", ("accelerometer", "magnetic_field")),
        ("magnetic_field", None, ("accelerometer",)),
        ("accelerometer", None, ()),
    ]
    for kind, source, kinds in steps:
        assert conversion.sensor_missing(kind)  # type: ignore[arg-type]
        assert (conversion.orientation_source, conversion.imu_kinds) == (source, kinds), kind
    assert conversion.converter.expected_parts == frozenset()
    conversion.ask_for_everything()
    assert conversion.missing == () and conversion.imu_kinds == ("accelerometer", "gyroscope", "rotation_vector")
    assert conversion.converter.expected_parts == frozenset({"linear_accel", "angular_velocity", "orientation"})


def test_the_accelerometer_and_magnetometer_compass_gives_the_heading_per_sample() -> None:
    bus = Bus()
    imu = bus.get(PHONE_IMU).subscribe("t", policy="all", maxlen=1000)
    conversion = PhoneConversion(bus, PhoneConfig())
    for kind in ("gyroscope", "rotation_vector", "game_rotation_vector", "geomagnetic_rotation_vector"):
        conversion.sensor_missing(kind)
    assert conversion.orientation_source == "accelerometer+magnetometer"
    for i in range(100):
        dev = i / RATE_HZ + DEVICE_OFFSET_S
        conversion.on_reading(SensorReading("accelerometer", (0.0, 0.0, 9.81), round(dev * 1e9), 3), i / RATE_HZ)
        # flat, top edge to magnetic north: the field points north (y) and down (-z) in the phone frame
        conversion.on_reading(SensorReading("magnetic_field", (0.0, 20.0, -40.0), round((dev + 0.005) * 1e9), 3),
                              i / RATE_HZ + 0.005)
    samples = imu.drain()
    headed = [s for s in samples if s.orientation_xyzw is not None]
    assert len(headed) >= 95 and all(s.angular_velocity_rps is None for s in samples)
    assert all(abs(math.degrees(_yaw(s)) - 90.0) < 0.5 for s in headed)


def test_a_lost_stream_releases_the_waiting_sample_and_forgets_the_phone_clock() -> None:
    bus = Bus()
    imu = bus.get(PHONE_IMU).subscribe("t", policy="all")
    conversion = PhoneConversion(bus, PhoneConfig())
    conversion.on_reading(SensorReading("accelerometer", (0.0, 0.0, 9.81), round(DEVICE_OFFSET_S * 1e9), 3), 1.0)
    assert imu.drain() == [] and conversion.clock.locked  # waiting for the gyroscope and rotation vector
    conversion.flush_if_idle(1.02, 0.05)
    assert imu.drain() == []  # readings may still come
    conversion.flush_if_idle(1.5, 0.05)
    (alone,) = imu.drain()
    assert alone.linear_accel_mps2 is not None and alone.orientation_xyzw is None
    conversion.on_reading(SensorReading("accelerometer", (0.0, 0.0, 9.81), round((DEVICE_OFFSET_S + 1) * 1e9), 3),
                          2.0)
    conversion.stream_lost(app_restarted=True)
    assert len(imu.drain()) == 1 and not conversion.clock.locked
    assert conversion.stats.imu_samples == 2


@pytest.mark.parametrize("silent_from_s", [3.0, 3.004])  # between two samples; after an accelerometer reading
def test_a_headless_phone_silence_sends_nothing_late(silent_from_s: float) -> None:
    # A phone silent for 3 s sends nothing of those seconds when it speaks again, and a sample whose other parts
    # stopped coming is released FLUSH_PERIOD_S after the readings stopped, as the live link's flush task does:
    # otherwise fusion would be handed seconds-old samples when the phone comes back.
    published: list[tuple[float, ImuSample]] = []  # (virtual time at publication, the sample)
    now = [0.0]

    def tick(m: CmdVel | MotorCmd) -> None:
        now[0] = max(now[0], m.t)

    def watch(bus: Bus) -> None:
        bus.get(CMD_VEL).listen("now", tick)  # both keep coming through a phone silence: the time, within 40 ms
        bus.get(MOTOR_CMD).listen("now", tick)
        bus.get(PHONE_IMU).listen("t", lambda s: published.append((now[0], s)))

    silent_to_s = silent_from_s + 3.0
    scenario = Scenario("straight", "0.3 m/s, then stop", (Segment(7.0, 0.3), Segment(1.0, 0.0)))
    run_headless(Config(), scenario, silence=Silence(silent_from_s, silent_to_s, arduino=False), watch=watch)
    assert max(at - s.t for at, s in published) < 0.15
    assert not [s for _, s in published if silent_from_s + 0.01 < s.t < silent_to_s - 0.01]
    last = max((s for _, s in published if s.t < silent_from_s), key=lambda s: s.t)
    assert silent_from_s - last.t < 0.03  # samples came until the silence
    assert len(published) >= 0.95 * RATE_HZ * (scenario.duration_s + END_HOLD_S - 3.0)


def test_imu_parts_are_published_field_for_field() -> None:
    # PhoneConversion builds ImuSample(*parts): the two must name the same fields in the same order.
    import dataclasses

    from roverd.core.phone import ImuParts
    from roverd.messages import ImuSample

    assert ImuParts._fields == tuple(f.name for f in dataclasses.fields(ImuSample))
