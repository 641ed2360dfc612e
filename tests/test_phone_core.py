"""Phone conversion: mounting, declination, IMU grouping and GPS covariances, with numbers."""

from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from roverd.core.clocksync import ClockSync
from roverd.core.phone import (
    R68_PER_SIGMA_1D,
    R68_PER_SIGMA_2D,
    FixGate,
    FixGateConfig,
    FixValues,
    GpsConfig,
    ImuConfig,
    ImuConverter,
    ImuParts,
    PhoneMount,
    accel_mag_quat,
    accuracy_from_cov,
    cov_from_accuracy,
    cov_from_gst,
    cov_from_hdop,
    gps_fix_from_location,
    great_circle_m,
    mount_rotation,
    rotation_vector_to_quat,
)
from roverd.core.rotations import matrix_from_quat
from roverd.messages import GpsFix, ImuSample
from roverd.protocol.sensorserver import LocationReading, SensorReading, decode

FIXTURES = Path(__file__).parent / "fixtures" / "phone"


def yaw_of(q: tuple[float, float, float, float]) -> float:
    return float(Rotation.from_quat(q).as_euler("ZYX")[0])


def android_rv(heading_true_deg: float, declination_deg: float) -> list[float]:
    """Rotation vector of a flat phone whose top edge points at true azimuth heading (clockwise from N)."""
    mag_azimuth = heading_true_deg - declination_deg
    # Android's world frame is (east, magnetic north, up); a flat phone with its y axis at magnetic
    # azimuth A is turned by -A about z.
    return [float(v) for v in Rotation.from_euler("z", -mag_azimuth, degrees=True).as_quat()]


# --- mounting --------------------------------------------------------------------------------------------


def test_default_mount_maps_phone_axes_to_base_link() -> None:
    conv = ImuConverter(ImuConfig())
    assert conv.vector_to_base([0.0, 1.0, 0.0]) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)  # top -> front
    assert conv.vector_to_base([1.0, 0.0, 0.0]) == pytest.approx((0.0, -1.0, 0.0), abs=1e-12)  # right -> -y
    assert conv.vector_to_base([0.0, 0.0, 1.0]) == pytest.approx((0.0, 0.0, 1.0), abs=1e-12)  # screen -> up


def test_upright_holder_facing_backward_mount() -> None:
    # Portrait in a holder, screen toward the rear, top edge up: phone y = up, phone z = -x, phone x = -y.
    mount = PhoneMount(rpy_rad=(math.pi / 2, 0.0, -math.pi / 2))
    expected = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # columns: phone x, y, z
    assert np.allclose(matrix_from_quat(mount_rotation(mount)), expected, atol=1e-12)
    conv = ImuConverter(ImuConfig(mount=mount))
    # At rest the accelerometer reads +g along the phone's y (top edge up): base_link z.
    assert conv.vector_to_base([0.0, 9.81, 0.0]) == pytest.approx((0.0, 0.0, 9.81), abs=1e-9)


def test_accel_and_gyro_in_base_link() -> None:
    conv = ImuConverter(ImuConfig())
    # Flat at rest with the rover accelerating forward at 1 m/s^2: phone y reads +1, z reads +g.
    (s,) = conv.on_accelerometer(10.0, 1.0, [0.0, 1.0, 9.81]) + conv.flush()
    assert s.linear_accel_mps2 == pytest.approx((1.0, 0.0, 9.81), abs=1e-9)
    # Turning left (counter-clockwise from above) at 0.5 rad/s: positive about phone z and base z.
    (g,) = conv.on_gyroscope(10.0, 1.0, [0.0, 0.0, 0.5]) + conv.flush()
    assert g.angular_velocity_rps == pytest.approx((0.0, 0.0, 0.5), abs=1e-12)
    # Pitching nose-down: rotation about base +y; phone x = -base y, so the phone sees -x.
    (p,) = conv.on_gyroscope(10.1, 1.1, [-0.2, 0.0, 0.0]) + conv.flush()
    assert p.angular_velocity_rps == pytest.approx((0.0, 0.2, 0.0), abs=1e-12)


# --- orientation and declination ---------------------------------------------------------------------------


def test_flat_facing_east_with_declination_10_gives_yaw_0() -> None:
    conv = ImuConverter(ImuConfig(declination_rad=math.radians(10.0)))
    q = conv.orientation_enu(android_rv(90.0, 10.0))  # compass would read 80 deg
    assert yaw_of(q) == pytest.approx(0.0, abs=1e-6)
    assert q[3] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    ("heading_true_deg", "declination_deg", "yaw_enu_deg"),
    [
        (0.0, 0.0, 90.0),  # facing north: ENU yaw +90
        (90.0, 0.0, 0.0),
        (180.0, 3.5, -90.0),
        (270.0, -12.0, 180.0),
        (45.0, 10.0, 45.0),
    ],
)
def test_heading_table(heading_true_deg: float, declination_deg: float, yaw_enu_deg: float) -> None:
    conv = ImuConverter(ImuConfig(declination_rad=math.radians(declination_deg)))
    yaw = math.degrees(yaw_of(conv.orientation_enu(android_rv(heading_true_deg, declination_deg))))
    assert math.remainder(yaw - yaw_enu_deg, 360.0) == pytest.approx(0.0, abs=1e-6)


def test_ignoring_declination_errs_by_the_declination() -> None:
    conv = ImuConverter(ImuConfig(declination_rad=0.0))
    yaw = math.degrees(yaw_of(conv.orientation_enu(android_rv(90.0, 10.0))))
    assert yaw == pytest.approx(10.0, abs=1e-6)  # facing east but reported 10 deg north of east


angles = st.floats(min_value=-math.pi, max_value=math.pi, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(roll=angles, pitch=st.floats(-1.4, 1.4), yaw=angles, decl=st.floats(-0.5, 0.5), mount_yaw=angles)
def test_orientation_recovers_any_pose(roll: float, pitch: float, yaw: float, decl: float, mount_yaw: float) -> None:
    # Build what the phone would report for a known base_link pose, then convert it back.
    r_enu_base = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    mount = PhoneMount(rpy_rad=(0.1, -0.2, mount_yaw))
    r_base_phone = Rotation.from_euler("xyz", mount.rpy_rad)
    r_mag_enu = Rotation.from_euler("z", decl)  # magnetic frame is the ENU frame turned by +D
    r_mag_phone = r_mag_enu * r_enu_base * r_base_phone
    conv = ImuConverter(ImuConfig(mount=mount, declination_rad=decl))
    q = conv.orientation_enu(list(r_mag_phone.as_quat()))
    assert (Rotation.from_quat(q) * r_enu_base.inv()).magnitude() < 1e-6


def test_rotation_vector_with_three_values_gets_w() -> None:
    q = Rotation.from_euler("z", 30.0, degrees=True).as_quat()
    x, y, z, w = rotation_vector_to_quat(list(q[:3]))
    assert (x, y, z, w) == pytest.approx(tuple(q), abs=1e-9)
    with pytest.raises(ValueError, match="direction"):
        rotation_vector_to_quat([0.0, 0.0, 0.0, 0.0])


def test_heading_accuracy_widens_yaw_variance() -> None:
    conv = ImuConverter(ImuConfig(orientation_var_rad2=(1e-4, 1e-4, 0.03)))
    cov = conv.orientation_cov(math.radians(15.0))
    assert cov[8] == pytest.approx((math.radians(15.0) / R68_PER_SIGMA_1D) ** 2, rel=1e-9)  # 0.0693
    assert conv.orientation_cov(math.radians(2.0))[8] == 0.03  # better than configured: configured holds
    assert conv.orientation_cov(None)[8] == 0.03


# --- grouping -------------------------------------------------------------------------------------------


def test_readings_of_one_moment_make_one_sample() -> None:
    conv = ImuConverter(ImuConfig())
    out = conv.on_accelerometer(5.0, 1.0, [0.0, 0.0, 9.8])
    out += conv.on_gyroscope(5.0002, 1.0002, [0.0, 0.0, 0.1])
    assert out == []
    out += conv.on_rotation_vector(5.0004, 1.0004, android_rv(90.0, 0.0))
    assert len(out) == 1
    s = out[0]
    assert s.t == 5.0004 and s.device_t_s == 1.0004  # the orientation's own time
    assert s.orientation_xyzw is not None and s.angular_velocity_rps is not None
    assert s.linear_accel_mps2 == pytest.approx((0.0, 0.0, 9.8))
    assert s.angular_velocity_cov == pytest.approx((1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4), abs=1e-15)


def test_separate_moments_and_repeats_split_samples() -> None:
    conv = ImuConverter(ImuConfig())
    out = conv.on_accelerometer(5.000, 1.000, [0.0, 0.0, 9.8])
    out += conv.on_accelerometer(5.0005, 1.0005, [0.0, 0.0, 9.7])  # same part again: new sample
    out += conv.on_gyroscope(5.010, 1.010, [0.0, 0.0, 0.1])  # 10 ms later: new sample
    out += conv.flush()
    assert [s.t for s in out] == [5.000, 5.0005, 5.010]
    assert out[0].angular_velocity_rps is None and out[2].linear_accel_mps2 is None
    assert conv.flush() == []


def test_expected_parts_without_orientation_emits_on_accel_and_gyro() -> None:
    conv = ImuConverter(ImuConfig(expected_parts=frozenset({"linear_accel", "angular_velocity"})))
    assert conv.on_gyroscope(1.0, 0.0, [0.0, 0.0, 0.0]) == []
    assert len(conv.on_accelerometer(1.0001, 0.0001, [0.0, 0.0, 9.8])) == 1


def test_degenerate_rotation_vector_gives_no_sample() -> None:
    conv = ImuConverter(ImuConfig())
    assert conv.on_rotation_vector(1.0, 1.0, [0.0, 0.0, 0.0, 0.0]) == []
    assert conv.flush() == []


def test_fixture_flat_east_through_clock_and_converter() -> None:
    doc = json.loads((FIXTURES / "sensorserver_multi_flat_east.json").read_text())
    decl = math.radians(doc["site"]["declination_deg"])
    conv = ImuConverter(ImuConfig(declination_rad=decl))
    clock = ClockSync()
    samples = []
    mags = 0
    for m in doc["messages"]:
        r = decode(m["text"])
        assert isinstance(r, SensorReading)
        t = clock.update(r.device_t_s, m["t"])
        if r.kind == "accelerometer":
            samples += conv.on_accelerometer(t, r.device_t_s, r.xyz)
        elif r.kind == "gyroscope":
            samples += conv.on_gyroscope(t, r.device_t_s, r.xyz)
        elif r.kind == "rotation_vector":
            samples += conv.on_rotation_vector(t, r.device_t_s, r.values, r.heading_accuracy_rad)
        else:
            mags += 1
    samples += conv.flush()
    full = [s for s in samples if s.orientation_xyzw and s.angular_velocity_rps and s.linear_accel_mps2]
    assert mags == 25
    assert len(full) == 50  # one complete sample per 20 ms
    yaws = [math.degrees(yaw_of(s.orientation_xyzw)) for s in full if s.orientation_xyzw]
    assert max(abs(y) for y in yaws) < 0.5  # facing true east, tilt noise only
    ax = np.mean([s.linear_accel_mps2 for s in full if s.linear_accel_mps2], axis=0)
    # phone (0.043, -0.021, 9.806) m/s^2 -> base_link (y_p, -x_p, z_p)
    assert ax == pytest.approx([-0.021, -0.043, 9.806], abs=0.015)
    # 15 deg heading accuracy from the phone -> yaw sigma 15.08 deg
    assert full[0].orientation_cov is not None
    assert math.degrees(math.sqrt(full[0].orientation_cov[8])) == pytest.approx(15.08, abs=0.01)
    # stamps are when the readings were taken: 20 ms apart, not bunched like the arrivals
    dts = np.diff([s.t for s in full])
    assert np.median(dts) == pytest.approx(0.020, abs=0.0007)


def test_fixture_v2_rotation_vector_four_values() -> None:
    doc = json.loads((FIXTURES / "sensorserver_v2_rotation_vector.json").read_text())
    conv = ImuConverter(ImuConfig())
    for m in doc["messages"]:
        r = decode(m["text"], "android.sensor.rotation_vector")
        assert isinstance(r, SensorReading) and len(r.values) == 4 and r.heading_accuracy_rad is None
        # phone top at magnetic azimuth 330 (Rz(+30 deg)); declination 0; ENU yaw = 90 + 30 = 120 deg
        assert math.degrees(yaw_of(conv.orientation_enu(r.values))) == pytest.approx(120.0, abs=0.3)


# --- GPS ------------------------------------------------------------------------------------------------


def test_accuracy_is_a_68_percent_radius() -> None:
    cov = cov_from_accuracy(3.79, None, GpsConfig())
    sigma = math.sqrt(cov[0])
    assert sigma == pytest.approx(3.79 / 1.5096, rel=1e-4)  # 2.5106 m per axis
    assert 1.0 - math.exp(-(3.79**2) / (2.0 * sigma**2)) == pytest.approx(0.68, abs=1e-9)
    assert cov[4] == cov[0] and cov[1] == 0.0
    assert math.sqrt(cov[8]) == pytest.approx(2.0 * sigma, rel=1e-9)  # vertical factor 2 by default
    assert accuracy_from_cov(cov) == pytest.approx(3.79, rel=1e-9)
    cov_v = cov_from_accuracy(3.79, 5.2, GpsConfig())
    assert math.sqrt(cov_v[8]) == pytest.approx(5.2 / R68_PER_SIGMA_1D, rel=1e-9)  # 5.229 m


def test_hdop_uere_and_gst_covariances() -> None:
    cfg = GpsConfig(uere_m=4.0, vertical_sigma_factor=2.0)
    cov = cov_from_hdop(0.91, cfg)
    assert cov[0] == pytest.approx((0.91 * 4.0) ** 2 / 2.0)  # 6.6248 m^2: DRMS 3.64 m over two axes
    assert cov[8] == pytest.approx(4.0 * cov[0])
    # Error ellipse: semi-major 0.6 m toward north (0 deg), minor 0.2 m: east variance 0.04, north 0.36.
    g = cov_from_gst(0.6, 0.2, 0.8, 0.6, 0.2, 0.0, cfg)
    assert g[0] == pytest.approx(0.04) and g[4] == pytest.approx(0.36) and g[8] == pytest.approx(0.64)
    g45 = cov_from_gst(0.6, 0.2, None, 0.6, 0.2, 45.0, cfg)
    assert g45[0] == pytest.approx(0.2) and g45[4] == pytest.approx(0.2) and g45[1] == pytest.approx(0.16)
    # No ellipse: the latitude sigma is north, the longitude sigma east.
    d = cov_from_gst(0.5, 0.3, 1.0, None, None, None, cfg)
    assert (d[0], d[4], d[8]) == pytest.approx((0.09, 0.25, 1.0))


def test_gps_fix_from_fixture_location() -> None:
    doc = json.loads((FIXTURES / "sensorserver_gps.json").read_text())
    r = decode(doc["messages"][0]["text"], "android.gps")
    assert isinstance(r, LocationReading)
    fix = gps_fix_from_location(
        100.0,
        r.latitude_deg,
        r.longitude_deg,
        r.altitude_m,
        r.accuracy_m,
        GpsConfig(),
        vertical_accuracy_m=r.vertical_accuracy_m,
        speed_mps=r.speed_mps,
        bearing_deg=r.bearing_deg,
        utc_ms=r.time_ms,
    )
    assert fix is not None
    assert (fix.lat_deg, fix.lon_deg) == (48.1372619, 11.5754849)
    assert fix.alt_m == pytest.approx(563.4000244)
    assert fix.accuracy_m == pytest.approx(3.79, rel=1e-6)
    assert fix.utc_s == 1765715000.0 and fix.speed_mps == pytest.approx(0.97, rel=1e-6)


@pytest.mark.parametrize(("lat", "lon"), [(0.0, 0.0), (math.nan, 10.0), (91.0, 0.0), (10.0, math.inf), (0.0, 181.0)])
def test_unusable_positions_give_no_fix(lat: float, lon: float) -> None:
    assert gps_fix_from_location(1.0, lat, lon, 0.0, 5.0, GpsConfig()) is None


def test_accuracy_gate() -> None:
    cfg = GpsConfig(max_accuracy_m=20.0)
    assert gps_fix_from_location(1.0, 48.0, 11.0, 500.0, 35.0, cfg) is None
    fix = gps_fix_from_location(1.0, 48.0, 11.0, 500.0, 0.0, cfg)  # 0 = "no accuracy" on Android
    assert fix is not None and fix.accuracy_m == pytest.approx(10.0 * R68_PER_SIGMA_2D)


def test_late_part_on_another_socket_still_joins_its_moment() -> None:
    conv = ImuConverter(ImuConfig())
    out = conv.on_accelerometer(5.000, 1.000, [0.0, 0.0, 9.8])
    out += conv.on_gyroscope(5.000, 1.000, [0.0, 0.0, 0.1])
    out += conv.on_accelerometer(5.020, 1.020, [0.0, 0.0, 9.8])  # next moment overtakes ...
    out += conv.on_rotation_vector(5.001, 1.0003, android_rv(90.0, 0.0))  # ... the late rotation vector
    assert len(out) == 1 and out[0].device_t_s == 1.0003 and out[0].orientation_xyzw is not None
    # An incomplete moment is released once readings hold_s (40 ms, more than the sensors' periods) newer arrive.
    out = conv.on_accelerometer(5.065, 1.065, [0.0, 0.0, 9.8])
    assert [s.device_t_s for s in out] == [1.020]
    assert out[0].angular_velocity_rps is None and out[0].orientation_xyzw is None


def _stream(rate_hz: float, offsets_s: dict[str, float], seconds: float, jitter_s: float = 0.002,
            seed: int = 0) -> list[tuple[float, str]]:
    """Device times of each sensor as Android delivers them: its own period, its own phase, some jitter."""
    rng = np.random.default_rng(seed)
    period = 1.0 / rate_hz
    out = [(100.0 + off + k * period + float(rng.uniform(-jitter_s, jitter_s)), part)
           for part, off in offsets_s.items() for k in range(int(seconds * rate_hz))]
    return sorted(out)


def _feed(conv: ImuConverter, events: list[tuple[float, str]]) -> list[tuple[float, ImuSample]]:
    """Feed the events in time order; each sample with the device time of the reading that released it."""
    out: list[tuple[float, ImuSample]] = []
    for d, part in events:
        t = d + 7.0  # laptop time: any fixed offset
        if part == "linear_accel":
            got = conv.on_accelerometer(t, d, [0.0, 0.0, 9.8])
        elif part == "angular_velocity":
            got = conv.on_gyroscope(t, d, [0.0, 0.0, 0.1])
        else:
            got = conv.on_rotation_vector(t, d, android_rv(90.0, 0.0))
        out += [(d, s) for s in got]
    return out


@pytest.mark.parametrize("offsets_ms", [(37, 113), (150, 75), (113, 0), (0, 150), (149, 148)])
def test_at_5_hz_with_per_sensor_offsets_every_orientation_gets_a_complete_sample_within_a_period(
        offsets_ms: tuple[int, int]) -> None:
    gyro_ms, rv_ms = offsets_ms
    events = _stream(5.0, {"linear_accel": 0.0, "angular_velocity": gyro_ms / 1e3, "orientation": rv_ms / 1e3}, 60.0)
    out = _feed(ImuConverter(ImuConfig()), events)
    rvs = [d for d, p in events if p == "orientation"]
    complete = [(d, s) for d, s in out if s.orientation_xyzw and s.angular_velocity_rps and s.linear_accel_mps2]
    in_time = [1 for d, s in complete if d - s.device_t_s <= 0.2]
    assert len(in_time) >= 0.95 * len(rvs), (len(in_time), len(rvs))
    # stamped at the orientation's own time, and no reading is used twice
    assert {s.device_t_s for _, s in complete} <= set(rvs)
    assert len(out) <= len(rvs) + 2


def test_a_slow_rotation_vector_pairs_with_the_nearest_fast_reading() -> None:
    fast = _stream(50.0, {"linear_accel": 0.0, "angular_velocity": 0.003}, 10.0, jitter_s=0.0005)
    slow = _stream(5.0, {"orientation": 0.113}, 10.0, jitter_s=0.0005)
    out = _feed(ImuConverter(ImuConfig()), sorted(fast + slow))
    with_q = [s for _, s in out if s.orientation_xyzw is not None]
    assert len(with_q) >= 48
    assert all(s.angular_velocity_rps is not None and s.linear_accel_mps2 is not None for s in with_q[2:])
    fast_only = [s for _, s in out if s.orientation_xyzw is None]
    assert len(fast_only) >= 440  # the other fast readings still reach fusion, each once


def test_unreliable_rotation_vector_status_widens_yaw() -> None:
    conv = ImuConverter(ImuConfig(unreliable_yaw_var_rad2=1.0))
    (s,) = conv.on_rotation_vector(1.0, 1.0, android_rv(90.0, 0.0), None, status=0) + conv.flush()
    assert s.orientation_cov is not None and s.orientation_cov[8] == 1.0
    assert s.orientation_cov[0] == 3.0e-4  # roll and pitch come from gravity, still good
    (h,) = conv.on_rotation_vector(2.0, 2.0, android_rv(90.0, 0.0), None, status=3) + conv.flush()
    assert h.orientation_cov is not None and h.orientation_cov[8] == 0.03


# --- fix plausibility ------------------------------------------------------------------------------------


def gfix(t: float, lat: float, lon: float, acc: float = 5.0) -> GpsFix:
    return GpsFix(t=t, lat_deg=lat, lon_deg=lon, alt_m=math.nan, accuracy_m=acc,
                  cov_enu_m2=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), source="test")


def test_great_circle() -> None:
    # one degree of latitude is 111.2 km on the mean sphere; Munich -> Sydney about 16,300 km
    assert great_circle_m(0.0, 0.0, 1.0, 0.0) == pytest.approx(111_195, rel=1e-4)
    assert great_circle_m(48.1, 11.5, -33.9, 151.2) == pytest.approx(16.3e6, rel=0.01)


def test_fix_gate_first_anywhere_then_speed_bounded() -> None:
    gate = FixGate(FixGateConfig(max_speed_mps=50.0))
    assert gate.accept(gfix(0.0, -33.9, 151.2))  # the first fix is accepted anywhere on Earth
    assert gate.accept(gfix(1.0, -33.9001, 151.2))  # 11 m in a second
    assert not gate.accept(gfix(2.0, 48.1, 11.5))  # 16,000 km in a second
    assert not gate.accept(gfix(3.0, -33.9, 153.2))  # 185 km in two seconds
    assert gate.accept(gfix(3600.0, -33.0, 151.2))  # 100 km in an hour is within 50 m/s
    assert gate.rejected == 2
    # a claimed accuracy of 1,000 km does not open the gate by thousands of km
    assert not gate.accept(gfix(3601.0, 0.0, 100.0, acc=1e6))


def test_fix_gate_reanchors_on_agreeing_fixes() -> None:
    # the phone's cached position from its last session came first; the real fixes agree with each other
    gate = FixGate(FixGateConfig(reanchor_fixes=5))
    assert gate.accept(gfix(0.0, 52.5, 13.4))
    verdicts = [gate.accept(gfix(1.0 + i, 48.1 + i * 1e-5, 11.5)) for i in range(6)]
    assert verdicts == [False, False, False, False, True, True]
    # scattered outliers never agree with each other: no re-anchoring
    scattered = [gate.accept(gfix(10.0 + i, (-1) ** i * 40.0, i * 15.0)) for i in range(10)]
    assert not any(scattered)


@given(heading=st.floats(0.0, 359.0), roll=st.floats(-40.0, 40.0), pitch=st.floats(-40.0, 40.0))
def test_accelerometer_and_magnetometer_give_the_rotation_vectors_orientation(
        heading: float, roll: float, pitch: float) -> None:
    # A phone at any tilt and heading: what it measures of gravity ("up" at rest) and of Earth's field
    # (north and down), in its own frame, rebuilt into the orientation its rotation vector would report.
    r_world_phone = Rotation.from_euler("zyx", [-heading, pitch, roll], degrees=True)
    accel = r_world_phone.inv().apply([0.0, 0.0, 9.80665])
    mag = r_world_phone.inv().apply([0.0, 25.0, -38.0])
    q = accel_mag_quat(accel, mag)
    assert q is not None
    assert (Rotation.from_quat(q) * r_world_phone.inv()).magnitude() < 1e-6


def test_no_compass_in_free_fall_or_at_the_magnetic_pole() -> None:
    assert accel_mag_quat([0.0, 0.0, 0.05], [0.0, 25.0, -38.0]) is None
    assert accel_mag_quat([0.0, 0.0, 9.8], [0.0, 0.0, -50.0]) is None


def test_accel_and_magnetometer_stand_in_for_a_missing_rotation_vector() -> None:
    conv = ImuConverter(ImuConfig())
    conv.expected_parts = frozenset({"linear_accel", "magnetic"})
    # flat, top edge toward magnetic east: its right edge faces south, so north is along -x; the field dips
    out = conv.on_accelerometer(1.0, 1.0, [0.0, 0.0, 9.8]) + conv.on_magnetometer(1.0, 1.0001, [-25.0, 0.0, -38.0])
    (s,) = out
    assert s.orientation_xyzw is not None and s.orientation_cov is not None
    expected = ImuConverter(ImuConfig()).orientation_enu(android_rv(90.0, 0.0))
    assert math.degrees(abs(math.remainder(yaw_of(s.orientation_xyzw) - yaw_of(expected), math.tau))) < 1e-6
    assert s.orientation_cov[0] == pytest.approx(math.radians(5.0) ** 2)  # tilt from a moving rover
    assert s.orientation_cov[8] == pytest.approx(max(math.radians(5.0) ** 2, 3e-2))


# --- game rotation vector + magnetometer ---------------------------------------------------------------------


def _game_phone(heading_mag_deg: float, roll_deg: float, pitch_deg: float, game_offset_deg: float) -> tuple[
        list[float], list[float], Rotation]:
    """A tilted phone's game rotation vector (its world frame turned game_offset from the magnetic one) and the
    field (uT) its magnetometer sees, with R_mag_phone."""
    r_mag_phone = Rotation.from_euler("zyx", [-heading_mag_deg, pitch_deg, roll_deg], degrees=True)
    r_game_phone = Rotation.from_euler("z", -game_offset_deg, degrees=True) * r_mag_phone
    mag = r_mag_phone.inv().apply([0.0, 25.0, -38.0])
    return [float(v) for v in r_game_phone.as_quat()], [float(v) for v in mag], r_mag_phone


@given(heading=st.floats(0.0, 359.0), roll=st.floats(-30.0, 30.0), pitch=st.floats(-30.0, 30.0),
       offset=st.floats(-180.0, 180.0), decl=st.floats(-20.0, 20.0))
def test_game_rotation_vector_aligned_by_the_magnetometer_gives_the_rotation_vectors_orientation(
        heading: float, roll: float, pitch: float, offset: float, decl: float) -> None:
    q_game, mag, r_mag_phone = _game_phone(heading, roll, pitch, offset)
    conv = ImuConverter(ImuConfig(declination_rad=math.radians(decl)))
    conv.expected_parts = frozenset({"orientation"})
    (s,) = conv.on_game_rotation_vector(0.95, 0.95, q_game)
    assert s.orientation_xyzw is None  # not aligned yet
    assert conv.on_game_magnetometer(1.0, 1.0, mag) == []  # the magnetometer is not a sample part itself
    (s,) = conv.on_game_rotation_vector(1.05, 1.05, q_game)
    assert s.orientation_xyzw is not None
    expected = conv.orientation_enu([float(v) for v in r_mag_phone.as_quat()])
    assert (Rotation.from_quat(s.orientation_xyzw) * Rotation.from_quat(expected).inv()).magnitude() < 1e-6


def test_game_rotation_vector_gives_no_orientation_before_the_magnetometer_aligns_it() -> None:
    q_game, mag, _ = _game_phone(30.0, 0.0, 0.0, 75.0)
    conv = ImuConverter(ImuConfig())
    conv.expected_parts = frozenset({"orientation", "linear_accel"})
    conv.on_game_magnetometer(0.95, 0.95, mag)  # before the game vector's first reading: not used
    out = conv.on_accelerometer(1.0, 1.0, [0.0, 0.0, 9.8]) + conv.on_game_rotation_vector(1.1, 1.1, q_game)
    assert len(out) == 1 and out[0].orientation_xyzw is None and out[0].linear_accel_mps2 is not None
    conv.on_game_magnetometer(1.17, 1.17, mag)  # waits for the game reading after it
    out = conv.on_accelerometer(1.2, 1.2, [0.0, 0.0, 9.8]) + conv.on_game_rotation_vector(1.3, 1.3, q_game)
    assert len(out) == 1 and out[0].orientation_xyzw is not None
    assert math.degrees(abs(math.remainder(yaw_of(out[0].orientation_xyzw) - math.radians(90.0 - 30.0),
                                           math.tau))) < 1e-6


def test_game_alignment_averages_the_magnetometer_noise_and_ignores_the_rovers_acceleration() -> None:
    # A flat phone on a rover accelerating forward at 2 m/s^2: the accelerometer's "up" leans back by 11.5 deg,
    # and with Earth's field dipping at 57 deg the accelerometer + magnetometer compass is off by degrees. The
    # game rotation vector's tilt is gyro-referenced and its alignment averages 0.5 uT of magnetometer noise.
    rng = np.random.default_rng(5)
    heading = 40.0
    q_game, mag, r_mag_phone = _game_phone(heading, 0.0, 0.0, -120.0)
    accel_moving = Rotation.from_quat(r_mag_phone.as_quat()).inv().apply([0.0, 0.0, 9.80665]) + \
        r_mag_phone.inv().apply([2.0 * math.sin(math.radians(heading)), 2.0 * math.cos(math.radians(heading)), 0.0])
    game = ImuConverter(ImuConfig())
    game.expected_parts = frozenset({"orientation"})
    compass = ImuConverter(ImuConfig())
    compass.expected_parts = frozenset({"linear_accel", "magnetic"})
    game_err, compass_err = [], []
    truth = math.radians(90.0 - heading)
    for k in range(100):  # 20 s at 5 Hz, each sensor at its own phase
        d = 10.0 + 0.2 * k
        noisy = [m + 0.5 * float(rng.standard_normal()) for m in mag]
        game.on_game_magnetometer(d + 0.071, d + 0.071, noisy)
        game_err += [math.remainder(yaw_of(s.orientation_xyzw) - truth, math.tau)
                     for s in game.on_game_rotation_vector(d + 0.101, d + 0.101, q_game)
                     if s.orientation_xyzw is not None]
        out = compass.on_accelerometer(d, d, accel_moving) + compass.on_magnetometer(d + 0.071, d + 0.071, noisy)
        compass_err += [math.remainder(yaw_of(s.orientation_xyzw) - truth, math.tau)
                        for s in out if s.orientation_xyzw is not None]
    settled = np.degrees(np.abs(game_err[20:]))  # after 4 s, two time constants
    assert len(game_err) == 99 and settled.max() < 0.8, settled.max()  # all but the first, before alignment
    assert np.degrees(np.median(np.abs(compass_err))) > 5.0  # what the fallback below it would give here


def test_core_values_carry_exactly_the_bus_messages_fields() -> None:
    # the link and the codecs build ImuSample / GpsFix from these by field name
    assert ImuParts._fields == tuple(f.name for f in fields(ImuSample))
    assert FixValues._fields == tuple(f.name for f in fields(GpsFix))


def test_a_new_game_reference_is_aligned_afresh_after_a_reset() -> None:
    # the app restarted: the game rotation vector comes back with another reference; without the reset the old
    # alignment would point the heading 100 deg off until the low-pass caught up
    conv = ImuConverter(ImuConfig())
    conv.expected_parts = frozenset({"orientation"})
    for offset, t0 in ((20.0, 1.0), (120.0, 5.0)):
        q_game, mag, _ = _game_phone(60.0, 0.0, 0.0, offset)
        if t0 > 1.0:
            conv.reset_game_alignment()
        out = conv.on_game_rotation_vector(t0, t0, q_game)
        conv.on_game_magnetometer(t0 + 0.07, t0 + 0.07, mag)
        out += conv.on_game_rotation_vector(t0 + 0.2, t0 + 0.2, q_game)
        headed = [s for s in out if s.orientation_xyzw is not None]
        assert len(headed) == 1 and headed[0].orientation_xyzw is not None
        assert math.degrees(abs(math.remainder(yaw_of(headed[0].orientation_xyzw) - math.radians(30.0),
                                               math.tau))) < 1e-6


@settings(max_examples=200, deadline=None)
@given(rpy=st.tuples(*[st.floats(-math.pi, math.pi)] * 3), xyz=st.tuples(*[st.floats(-100.0, 100.0)] * 3))
def test_vector_to_base_is_the_mount_matrix_product_to_the_bit(
    rpy: tuple[float, float, float], xyz: tuple[float, float, float]
) -> None:
    # vector_to_base multiplies Python floats; the reference is the same sum over the numpy matrix's entries
    conv = ImuConverter(ImuConfig(mount=PhoneMount(rpy)))
    m = matrix_from_quat(mount_rotation(PhoneMount(rpy)))
    x, y, z = xyz
    expected = tuple(float(m[i, 0] * x + m[i, 1] * y + m[i, 2] * z) for i in range(3))
    assert repr(conv.vector_to_base(xyz)) == repr(expected)
