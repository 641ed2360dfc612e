"""Simulator sensors: encoders, sonar sweep and echo timing, phone IMU, GPS and clock statistics."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from roverd.sim.physics import PhysicsParams
from roverd.sim.rover import RoverParams, SimRover, heading_from_rotation
from roverd.sim.sensors import (
    GPS_PRESETS,
    EncoderParams,
    EncoderReading,
    GpsParams,
    GpsReading,
    ImuParams,
    ImuReading,
    PhoneGps,
    PhoneImu,
    SensorParams,
    SonarParams,
    SonarReading,
    SonarSweep,
    gps_preset,
    speed_of_sound_mps,
    wrap_int32,
)
from roverd.sim.world import Datum, Pose2D, Rect, World, load_world

QUIET = replace(RoverParams().noiseless(), physics=replace(PhysicsParams().noiseless(), battery_run_time_s=math.inf))


def world_of(*rects: Rect) -> World:
    return World(name="t", datum=Datum(27.3858, -82.5572, 0.0, math.radians(-5.6)),
                 bounds_m=(-50, -50, 50, 50), start=Pose2D(0, 0, 0), rects=rects)


def with_sensors(params: RoverParams, **kw: Any) -> RoverParams:
    return replace(params, sensors=replace(params.sensors, **kw))


# --- encoders --------------------------------------------------------------------------------------------


@given(st.integers(-(2**40), 2**40), st.integers(-(2**33), 2**33))
def test_wrap_int32_is_modular_and_in_range(a: int, b: int) -> None:
    w = wrap_int32(a)
    assert -(2**31) <= w < 2**31
    assert (w - a) % 2**32 == 0
    assert wrap_int32(w + b) == wrap_int32(a + b)


def test_encoders_count_200_per_revolution_quantised() -> None:
    rover = SimRover(world_of(), QUIET)
    rover.set_motors(0.5, 0.5)
    rover.run_for(4.0)
    ph = rover.physics
    left, right = rover.encoder_counts()
    assert left == right == math.floor(ph.wheel_l_rad / math.tau * 200)
    # 200 counts per 0.1207 m * pi circumference: ~527 counts per metre travelled (no slip when noiseless).
    assert left == pytest.approx(ph.x_m * 200 / (math.pi * 0.1207), abs=1.0)
    assert 527 == round(200 / (math.pi * 0.1207))


def test_encoder_counts_wrap_like_int32() -> None:
    start = 2**31 - 100
    p = with_sensors(QUIET, encoders=EncoderParams(start_left_counts=start, start_right_counts=-start))
    rover = SimRover(world_of(), p)
    rover.set_motors(0.5, -0.5)
    readings = [r for r in rover.run_for(2.0) if isinstance(r, EncoderReading)]
    left, right = readings[-1].left_ticks, readings[-1].right_ticks
    assert left < 0 < right  # both wrapped
    moved = math.floor(rover.physics.wheel_l_rad / math.tau * 200)
    assert moved > 100
    assert (left - start) % 2**32 == moved
    moved_right = math.floor(rover.physics.wheel_r_rad / math.tau * 200)
    assert moved_right < -100
    assert (right + start) % 2**32 == moved_right % 2**32
    assert len(readings) == 100  # 50 Hz


# --- sonar -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("wall_m", "temp_c"), [(0.5, 20.0), (1.37, 20.0), (2.9, 20.0), (2.0, -10.0), (2.0, 35.0)])
def test_sonar_echo_against_a_wall_equals_geometry(wall_m: float, temp_c: float) -> None:
    sonar = SonarParams(sweep_min_deg=90, sweep_max_deg=90, air_temp_c=temp_c)
    p = with_sensors(QUIET, sonar=replace(sonar, range_noise_std_m=0.0, dropout_prob=0.0))
    rover = SimRover(world_of(Rect(wall_m + 0.5, 0.0, 1.0, 20.0)), p)
    pings = [r for r in rover.run_for(1.0) if isinstance(r, SonarReading)]
    assert len(pings) >= 8 and all(r.angle_deg == 90 for r in pings)
    c = 331.5 + 0.6 * temp_c
    range_m = wall_m - sonar.mount_x_m
    for r in pings:
        assert r.echo_us == round(2 * range_m / c * 1e6)
        # Back to metres, the round trip halved: within the 1 us quantisation (0.17 mm).
        assert r.echo_us * 1e-6 * c / 2 == pytest.approx(range_m, abs=c * 0.5e-6)


def test_sonar_sees_nothing_beyond_3_m_and_beam_edges_are_exact() -> None:
    far = SimRover(world_of(Rect(3.63, 0.0, 1.0, 20.0)), with_sensors(QUIET, sonar=replace(
        QUIET.sensors.sonar, sweep_min_deg=90, sweep_max_deg=90)))
    # The wall face is 3.13 m from the chassis centre, 3.01 m from the sonar: out of range, no echo.
    assert {r.echo_us for r in far.run_for(1.0) if isinstance(r, SonarReading)} == {0}
    # Servo at 60 deg looks 30 deg right; the beam's edge at 20 deg is the nearest part of the wall.
    rover = SimRover(world_of(Rect(2.5, 0.0, 1.0, 20.0)), with_sensors(QUIET, sonar=replace(
        QUIET.sensors.sonar, sweep_min_deg=60, sweep_max_deg=60)))
    (r, *_) = [r for r in rover.run_for(0.2) if isinstance(r, SonarReading)]
    expected = (2.0 - 0.12) / math.cos(math.radians(20))
    assert r.echo_us * 1e-6 * speed_of_sound_mps(20.0) / 2 == pytest.approx(expected, abs=2e-4)


def test_sweep_runs_0_to_180_and_back_at_the_step_delay_plus_the_ping() -> None:
    rover = SimRover(world_of(), QUIET)
    pings = [r for r in rover.run_for(45.0) if isinstance(r, SonarReading)]
    angles = [r.angle_deg for r in pings]
    assert angles[:181] == list(range(181))
    assert angles[181:361] == list(range(179, -1, -1))
    assert angles[361:364] == [1, 2, 3]
    # As the firmware: trigger, 0.75 ms hold-off + the 18.5 ms no-echo pulse, publish, step, wait 100 ms;
    # the physics grid (5 ms) rounds the publish time up.
    assert np.diff([r.t_s for r in pings]) == pytest.approx(0.1 + 0.01925, abs=0.005)
    assert pings[0].t_s == pytest.approx(0.1 + 0.01925, abs=0.005)


def test_sweep_reconfiguration_and_clamped_ends() -> None:
    sweep = SonarSweep(SonarParams(), np.random.default_rng(0))
    sweep.configure(10, 40, 7, 0.03)
    seq = []
    for _ in range(12):
        seq.append(sweep.angle_deg)
        sweep.advance()
    # The firmware's sweep_next: an angle outside the new limits (0) is pinged once more, then min.
    assert seq == [0, 10, 17, 24, 31, 38, 40, 33, 26, 19, 12, 10]
    rover = SimRover(world_of(), QUIET)
    rover.configure_sweep(0, 180, 2, 0.03)
    pings = [r for r in rover.run_for(1.0) if isinstance(r, SonarReading)]
    assert [r.angle_deg for r in pings[:5]] == [0, 2, 4, 6, 8]
    assert np.diff([r.t_s for r in pings]) == pytest.approx(0.05, abs=1e-9)  # 30 ms + ping 19.25 -> 50 ms


def test_sonar_noise_and_dropouts_match_the_configuration() -> None:
    sonar = replace(SonarParams(), range_noise_std_m=0.01, dropout_prob=0.05)
    sweep = SonarSweep(replace(sonar, sweep_min_deg=90, sweep_max_deg=90), np.random.default_rng(5))
    sweep.configure(90, 90, 1, 0.1)
    w = world_of(Rect(2.5, 0.0, 1.0, 20.0))
    echoes = np.array([sweep.ping(w, 0.0, 0.0, 0.0)[0] for _ in range(4000)])
    assert np.mean(echoes == 0) == pytest.approx(0.05, abs=0.012)
    ranges = echoes[echoes > 0] * 1e-6 * speed_of_sound_mps(20.0) / 2
    assert float(np.mean(ranges)) == pytest.approx(1.88, abs=0.001)
    assert float(np.std(ranges)) == pytest.approx(0.01, rel=0.08)


# --- phone IMU -------------------------------------------------------------------------------------------


def test_imu_noise_and_bias_statistics_match_the_configuration() -> None:
    p = replace(ImuParams(), gyro_bias_walk_rps_per_sqrt_s=0.0)
    imu = PhoneImu(p, np.random.default_rng(11), 0.0)
    n = 5000
    samples = [imu.sample(0.02, 0.3, 0.0, 0.0, 0.0) for _ in range(n)]
    acc = np.array([s[0] for s in samples])
    gyro = np.array([s[1] for s in samples])
    expect_acc = np.array(imu.accel_bias) + [0.0, 0.0, 9.80665]
    assert acc.mean(axis=0) == pytest.approx(expect_acc, abs=4 * p.accel_noise_std_mps2 / math.sqrt(n))
    assert acc.std(axis=0) == pytest.approx([p.accel_noise_std_mps2] * 3, rel=0.05)
    assert gyro.mean(axis=0) == pytest.approx(imu.gyro_bias, abs=4 * p.gyro_noise_std_rps / math.sqrt(n))
    assert gyro.std(axis=0) == pytest.approx([p.gyro_noise_std_rps] * 3, rel=0.05)
    # Biases are drawn per run with the configured spread.
    biases = np.array([PhoneImu(p, np.random.default_rng(s), 0.0).accel_bias for s in range(400)])
    assert biases.std() == pytest.approx(p.accel_bias_std_mps2, rel=0.1)
    gb = np.array([PhoneImu(p, np.random.default_rng(s), 0.0).gyro_bias for s in range(400)])
    assert gb.std() == pytest.approx(p.gyro_bias_std_rps, rel=0.1)


def test_gyro_bias_is_a_random_walk() -> None:
    p = replace(ImuParams(), gyro_bias_walk_rps_per_sqrt_s=1e-3)
    drift = []
    for s in range(300):
        imu = PhoneImu(p, np.random.default_rng(s), 0.0)
        b0 = imu.gyro_bias[2]
        for _ in range(100):
            imu.sample(0.1, 0.0, 0.0, 0.0, 0.0)
        drift.append(imu.gyro_bias[2] - b0)
    assert float(np.std(drift)) == pytest.approx(1e-3 * math.sqrt(10.0), rel=0.12)


def test_heading_noise_matches_the_configuration() -> None:
    p = replace(ImuParams(), heading_bias_std_rad=0.0, tilt_noise_std_rad=0.0)
    imu = PhoneImu(p, np.random.default_rng(2), 0.0)
    err = [math.remainder(heading_from_rotation(imu.sample(0.02, 1.0, 0, 0, 0)[2], 0.0) - 1.0, math.tau)
           for _ in range(4000)]
    assert float(np.mean(err)) == pytest.approx(0.0, abs=4 * p.heading_noise_std_rad / math.sqrt(4000))
    assert float(np.std(err)) == pytest.approx(p.heading_noise_std_rad, rel=0.05)


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, 180.0, -135.0, 33.0])
def test_rotation_vector_is_referenced_to_magnetic_north(yaw_deg: float) -> None:
    decl = math.radians(-5.6)
    imu = PhoneImu(ImuParams(), np.random.default_rng(0), decl)
    imu = PhoneImu(SensorParams().noiseless().imu, np.random.default_rng(0), decl)
    _, _, q, _ = imu.sample(0.02, math.radians(yaw_deg), 0.0, 0.0, 0.0)
    assert q[3] >= 0.0
    # The phone's top (its +y) points along the rover's forward direction; in Android's world frame
    # (x east, y magnetic north) its azimuth is the magnetic heading = true heading - declination.
    top = Rotation.from_quat(q).apply([0.0, 1.0, 0.0])
    azimuth_deg = math.degrees(math.atan2(top[0], top[1]))
    true_heading_deg = 90.0 - yaw_deg
    assert math.remainder(azimuth_deg - (true_heading_deg - (-5.6)), 360.0) == pytest.approx(0.0, abs=1e-9)
    assert heading_from_rotation(q, decl) == pytest.approx(math.remainder(math.radians(yaw_deg), math.tau))


def test_accelerometer_reads_specific_force_in_the_phone_frame_while_turning() -> None:
    rover = SimRover(world_of(), QUIET)
    rover.set_motors(0.3, 0.6)
    imu = [r for r in rover.run_for(6.0) if isinstance(r, ImuReading)]
    last = imu[-1]
    v, w = rover.physics.v_mps, rover.physics.w_rps
    # Turning left: the centripetal acceleration points to the rover's left = phone -x; gravity is +z.
    assert last.accel_mps2 == pytest.approx((-v * w, 0.0, 9.80665), abs=1e-6)
    assert last.gyro_rps == pytest.approx((0.0, 0.0, w), abs=1e-9)
    assert len(imu) == 300  # 50 Hz


# --- phone GPS and clock ---------------------------------------------------------------------------------


def gps_errors(p: GpsParams, n: int, seed: int = 0, dt: float = 1.0) -> tuple[np.ndarray, list[tuple[Any, ...]]]:
    w = load_world()
    gps = PhoneGps(p, np.random.default_rng(seed))
    fixes = [gps.fix(dt, w, 10.0, 20.0, 0.0, 0.0) for _ in range(n)]
    xy = np.array([w.from_geodetic(f[0], f[1]) for f in fixes]) - [10.0, 20.0]
    return xy, fixes


def test_gps_white_noise_matches_the_configuration() -> None:
    p = replace(GpsParams(), bias_std_m=0.0, outlier_prob=0.0)
    xy, fixes = gps_errors(p, 4000)
    assert xy.mean(axis=0) == pytest.approx([0.0, 0.0], abs=4 * 2.0 / math.sqrt(4000))
    assert xy.std(axis=0) == pytest.approx([2.0, 2.0], rel=0.05)
    alt = np.array([f[2] for f in fixes])
    assert float(alt.std()) == pytest.approx(3.0, rel=0.06)  # vertical_factor 1.5
    acc = np.array([f[3] for f in fixes])
    assert float(acc.mean()) == pytest.approx(1.51 * 2.0, rel=0.02)


def test_gps_bias_is_gauss_markov_with_the_configured_spread_and_time_constant() -> None:
    p = replace(GpsParams(), noise_std_m=0.0, outlier_prob=0.0)
    first, later = [], []
    w = load_world()
    for s in range(500):
        gps = PhoneGps(p, np.random.default_rng(s))
        a = gps.fix(1.0, w, 0.0, 0.0, 0.0, 0.0)
        b = gps.fix(p.bias_tau_s, w, 0.0, 0.0, 0.0, 0.0)
        first.append(w.from_geodetic(a[0], a[1]))
        later.append(w.from_geodetic(b[0], b[1]))
    e0, e1 = np.array(first), np.array(later)
    assert e0.std(axis=0) == pytest.approx([1.5, 1.5], rel=0.1)
    corr = float(np.mean(e0 * e1) / np.mean(e0 * e0))
    assert corr == pytest.approx(math.exp(-1), abs=0.08)


def test_gps_outliers_occur_at_the_configured_rate_and_size() -> None:
    p = replace(GpsParams(), noise_std_m=0.0, bias_std_m=0.0, outlier_prob=0.05, outlier_size_m=20.0)
    xy, fixes = gps_errors(p, 4000, seed=3)
    out = np.array([f[6] for f in fixes])
    assert float(out.mean()) == pytest.approx(0.05, abs=0.012)
    dist = np.hypot(xy[:, 0], xy[:, 1])
    assert np.all(dist[~out] < 1e-6)
    assert np.all((dist[out] >= 10.0 - 1e-6) & (dist[out] <= 30.0 + 1e-6))


def test_gps_fixes_at_1_hz_with_phone_clock_and_truth_lat_lon() -> None:
    rover = SimRover(load_world(), RoverParams(), seed=1)
    rover.set_motors(0.5, 0.5)
    fixes = [r for r in rover.run_for(10.0) if isinstance(r, GpsReading)]
    assert [round(f.t_s, 9) for f in fixes] == [float(k) for k in range(1, 11)]
    clk = rover.params.sensors.clock
    assert fixes[0].boot_ns == round((clk.boot_offset_s + 1.0) * 1e9)
    assert fixes[0].utc_ms == round((clk.utc_start_s + 1.0) * 1e3)
    truth = rover.truth()
    assert (truth.lat_deg, truth.lon_deg) == pytest.approx(rover.world.to_geodetic(truth.x_m, truth.y_m))
    gx, gy = rover.world.from_geodetic(fixes[-1].lat_deg, fixes[-1].lon_deg)
    assert math.hypot(gx - truth.x_m, gy - truth.y_m) < 15.0
    assert 0 < fixes[-1].accuracy_m < 10
    assert fixes[-1].bearing_deg == pytest.approx(270.0, abs=20.0)  # driving west


# --- named GPS error families ----------------------------------------------------------------------------


def _preset_lags(p: GpsParams, runs: int, seed: int) -> np.ndarray:
    """Errors (runs x 3 fixes x 2 axes) at t = 0, tau / 2 and tau of independent receivers, outliers off."""
    p = replace(p, outlier_prob=0.0)
    w = load_world()
    out = np.empty((runs, 3, 2))
    for r in range(runs):
        gps = PhoneGps(p, np.random.default_rng([seed, r]))
        for k, dt in enumerate((1.0, p.bias_tau_s / 2, p.bias_tau_s / 2)):
            f = gps.fix(dt, w, 0.0, 0.0, 0.0, 0.0)
            out[r, k] = w.from_geodetic(f[0], f[1])
    return out


@pytest.mark.parametrize("name", sorted(GPS_PRESETS))
def test_each_gps_preset_draws_errors_with_its_white_and_gauss_markov_parameters(name: str) -> None:
    p = GPS_PRESETS[name]
    e = _preset_lags(p, 1500, seed=7)  # 3000 samples per lag with both axes
    e0, e_half, e_tau = (e[:, k].ravel() for k in range(3))
    total = p.noise_std_m**2 + p.bias_std_m**2
    assert float(np.mean(e0 * e0)) == pytest.approx(total, rel=0.08)
    # the white part is independent between fixes: the covariance at a lag is the bias's alone
    se = total / math.sqrt(e0.size)  # standard error of a lag covariance
    assert float(np.mean(e0 * e_half)) == pytest.approx(p.bias_std_m**2 * math.exp(-0.5), abs=4 * se + 0.03 * total)
    assert float(np.mean(e0 * e_tau)) == pytest.approx(p.bias_std_m**2 * math.exp(-1.0), abs=4 * se + 0.03 * total)


def test_gps_presets_span_white_dominant_to_correlated_dominant() -> None:
    white, bias, m8n = GPS_PRESETS["white"], GPS_PRESETS["bias"], GPS_PRESETS["neo-m8n"]
    assert white.noise_std_m > 5 * white.bias_std_m
    assert bias == GpsParams()  # the simulator's phone as before
    assert m8n.bias_std_m > 50 * m8n.noise_std_m
    assert gps_preset("white") is white
    with pytest.raises(ValueError, match="unknown GPS preset 'gold'"):
        gps_preset("gold")


UBLOX_LOG = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nmea" / "ublox-neo-m8n.log"


@pytest.mark.skipif(not UBLOX_LOG.exists(), reason="../shared/data/nmea absent")
def test_the_neo_m8n_preset_holds_the_stationary_logs_measured_errors() -> None:
    from roverd.core.gps_model import second_difference_sigma, structure_function
    from roverd.core.phone import GpsConfig
    from roverd.protocol.nmea import NmeaConfig, NmeaStream

    fixes = NmeaStream(NmeaConfig(gps=GpsConfig(uere_m=4.0))).feed(UBLOX_LOG.read_bytes(), 0.0)
    assert len(fixes) == 23  # 1 Hz, 22 s standing still
    lat0, lon0 = fixes[0].lat_deg, fixes[0].lon_deg
    xy = np.array([((f.lon_deg - lon0) * 111_132.0 * math.cos(math.radians(lat0)), (f.lat_deg - lat0) * 111_132.0)
                   for f in fixes])
    log_white = second_difference_sigma(xy)
    log_d11 = float(structure_function(xy, 11)[-1])
    p = GPS_PRESETS["neo-m8n"]
    assert 0.01 < log_white < 0.03  # centimetres: its position changes smoothly from fix to fix
    assert p.noise_std_m == pytest.approx(log_white, rel=0.25)
    # the preset's structure function at 11 s is the log's (0.83 m^2 per axis)
    model_d11 = p.noise_std_m**2 + p.bias_std_m**2 * (1.0 - math.exp(-11.0 / p.bias_tau_s))
    assert model_d11 == pytest.approx(log_d11, rel=0.1)
    # and a sampled preset receiver's 11-s change has that size too (600 receivers x 2 axes)
    w = load_world()
    d = []
    for r in range(600):
        gps = PhoneGps(replace(p, outlier_prob=0.0), np.random.default_rng([11, r]))
        a = gps.fix(1.0, w, 0.0, 0.0, 0.0, 0.0)
        b = gps.fix(11.0, w, 0.0, 0.0, 0.0, 0.0)
        d.append(np.subtract(w.from_geodetic(b[0], b[1]), w.from_geodetic(a[0], a[1])))
    assert 0.5 * float(np.mean(np.square(d))) == pytest.approx(log_d11, rel=0.15)
