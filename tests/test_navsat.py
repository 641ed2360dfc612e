"""GPS <-> map frame: round trips, datum, magnetic declination, yaw offset, antenna offset, zero altitude."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import Geod, Transformer
from pyproj.enums import TransformDirection

from roverd.core.measurement import Mounting
from roverd.core.navsat import NavSat, NavSatParams, utm_zone

GEOD = Geod(ellps="WGS84")
LAT0, LON0 = 52.0116, 4.3571  # Delft


def _offset(lat: float, lon: float, east_m: float, north_m: float) -> tuple[float, float]:
    """The point east_m, north_m from (lat, lon) along the ellipsoid (true north, not grid north)."""
    dist = math.hypot(east_m, north_m)
    az = math.degrees(math.atan2(east_m, north_m))
    lon2, lat2, _ = GEOD.fwd(lon, lat, az, dist)
    return lat2, lon2


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-80.0, 84.0), st.floats(-179.9, 179.9), st.floats(-math.pi, math.pi),
    st.floats(-2000.0, 2000.0), st.floats(-2000.0, 2000.0), st.floats(-100.0, 3000.0), st.booleans(),
)
def test_lat_lon_to_map_and_back_within_1_mm(
    lat: float, lon: float, yaw: float, east: float, north: float, alt: float, local: bool
) -> None:
    nav = NavSat(NavSatParams(use_local_cartesian=local))
    nav.set_datum_from_fix(lat, lon, 10.0, (3.0, -2.0, 0.5), 0.2, yaw)
    lat2, lon2 = _offset(lat, lon, east, north)
    p = nav.geodetic_to_map(lat2, lon2, alt)
    back = nav.map_to_geodetic(p)
    _, _, err_m = GEOD.inv(lon2, lat2, back[1], back[0])
    assert err_m < 1e-3
    assert back[2] == pytest.approx(alt, abs=1e-3)


@pytest.mark.parametrize("local", [False, True])
def test_first_fix_datum_puts_the_fix_at_the_robots_map_pose(local: bool) -> None:
    nav = NavSat(NavSatParams(use_local_cartesian=local))
    assert not nav.ready
    # robot at (5, 7) in the map facing map-yaw 0.3 when the first fix arrives; its IMU says east (0)
    nav.set_datum_from_fix(LAT0, LON0, 12.0, (5.0, 7.0, 0.0), 0.3, 0.0)
    np.testing.assert_allclose(nav.geodetic_to_map(LAT0, LON0, 12.0), [5.0, 7.0, 0.0], atol=1e-6)
    # 10 m east is 10 m along the robot's heading, i.e. along map-yaw 0.3
    lat, lon = _offset(LAT0, LON0, 10.0, 0.0)
    p = nav.geodetic_to_map(lat, lon, 12.0)
    tol = 1e-3 if local else 0.25  # the UTM grid is turned from true north by the meridian convergence
    np.testing.assert_allclose(p[:2], [5.0 + 10 * math.cos(0.3), 7.0 + 10 * math.sin(0.3)], atol=tol)


@pytest.mark.parametrize(("declination", "yaw_offset"), [(0.2, 0.0), (0.0, math.pi / 2), (-0.1, 0.4)])
def test_declination_and_yaw_offset_are_added_to_the_imu_heading(declination: float, yaw_offset: float) -> None:
    # The IMU reads 0 while the robot really faces ENU yaw = declination + yaw_offset (navsat_transform).
    true_heading = declination + yaw_offset
    nav = NavSat(NavSatParams(magnetic_declination_rad=declination, yaw_offset_rad=yaw_offset,
                              use_local_cartesian=True))
    nav.set_datum_from_fix(LAT0, LON0, 0.0, (0.0, 0.0, 0.0), 0.0, 0.0)
    # the robot drives 20 m straight ahead: odometry says map (20, 0); GPS sees 20 m along the true heading
    lat, lon = _offset(LAT0, LON0, 20 * math.cos(true_heading), 20 * math.sin(true_heading))
    np.testing.assert_allclose(nav.geodetic_to_map(lat, lon, 0.0)[:2], [20.0, 0.0], atol=1e-3)
    assert nav.map_rotation_rad == pytest.approx(true_heading)


def test_configured_datum_is_the_map_origin_with_its_yaw() -> None:
    # wait_for_datum + datum [lat, lon, yaw]: the robot is at the map origin facing yaw (plus the offsets)
    nav = NavSat(NavSatParams(datum=(LAT0, LON0, math.pi / 2), use_local_cartesian=True))
    assert nav.ready
    np.testing.assert_allclose(nav.geodetic_to_map(LAT0, LON0, 0.0), [0.0, 0.0, 0.0], atol=1e-6)
    lat, lon = _offset(LAT0, LON0, 0.0, 15.0)  # 15 m north is straight ahead of a robot facing north
    np.testing.assert_allclose(nav.geodetic_to_map(lat, lon, 0.0)[:2], [15.0, 0.0], atol=1e-3)


def test_antenna_offset_is_removed_at_the_robots_attitude_and_zero_altitude() -> None:
    # antenna 0.3 m behind, 0.1 m left of and 0.8 m above base_link; the robot faces north (IMU yaw pi/2)
    nav = NavSat(NavSatParams(antenna=Mounting(x_m=-0.3, y_m=0.1, z_m=0.8), use_local_cartesian=True,
                              zero_altitude=True))
    # facing north, the antenna is 0.1 m west and 0.3 m south of the robot origin
    lat, lon = _offset(LAT0, LON0, -0.1, -0.3)
    nav.set_datum_from_fix(lat, lon, 30.8, (0.0, 0.0, 0.0), 0.0, math.pi / 2)
    # so the map origin is the robot origin, not the antenna; map x points north
    np.testing.assert_allclose(nav.map_to_geodetic((0.0, 0.0, 0.0))[:2], (LAT0, LON0), atol=1e-9)
    # 10 m north without turning: the antenna is 0.1 m west, 9.7 m north of the start
    lat, lon = _offset(LAT0, LON0, -0.1, 9.7)
    np.testing.assert_allclose(nav.geodetic_to_map(lat, lon, 30.8, (0.0, 0.0, 0.0)), [10.0, 0.0, 0.0], atol=1e-3)
    # there, turned left to face west (map yaw pi/2): the antenna is now 0.3 m east, 9.9 m north of the start
    lat, lon = _offset(LAT0, LON0, 0.3, 9.9)
    p = nav.geodetic_to_map(lat, lon, 30.8, (0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(p, [10.0, 0.0, 0.0], atol=1e-3)
    assert p[2] == 0.0  # zero_altitude


def test_covariance_is_rotated_into_the_map() -> None:
    nav = NavSat(NavSatParams(use_local_cartesian=True))
    nav.set_datum_from_fix(LAT0, LON0, 0.0, (0.0, 0.0, 0.0), 0.0, math.pi / 2)  # map x = north
    cov = nav.covariance_to_map(np.diag([4.0, 1.0, 9.0]))  # east variance 4, north 1
    np.testing.assert_allclose(cov, np.diag([1.0, 4.0, 9.0]), atol=1e-12)


def test_utm_zone_exceptions() -> None:
    assert utm_zone(52.0, 4.3) == 31
    assert utm_zone(60.0, 5.0) == 32  # south-west Norway
    assert utm_zone(78.0, 15.0) == 33  # Svalbard
    assert utm_zone(-33.9, 151.2) == 56
    with pytest.raises(RuntimeError, match="datum"):
        NavSat(NavSatParams()).geodetic_to_map(LAT0, LON0, 0.0)


def test_gps_through_navsat_corrects_drifting_wheel_odometry() -> None:
    """The two-stage chain's maths: datum from the first fix, fixes -> map, fused with biased wheel twist."""
    from roverd.core.ekf import STATE_SIZE, Ekf, EkfParams, StateMember
    from roverd.core.measurement import position_measurement, twist_measurement

    S = StateMember
    rng = np.random.default_rng(11)
    v, w, declination = 1.0, 0.05, 0.1
    heading0 = 0.7  # true ENU heading at the start; the IMU reads it minus the declination
    nav = NavSat(NavSatParams(magnetic_declination_rad=declination, use_local_cartesian=True))
    nav.set_datum_from_fix(LAT0, LON0, 0.0, (0.0, 0.0, 0.0), 0.0, heading0 - declination)

    def truth(t: float) -> np.ndarray:
        return (v / w) * np.array([math.sin(w * t), 1.0 - math.cos(w * t)])

    twist_cfg = [False] * STATE_SIZE
    twist_cfg[S.VX] = twist_cfg[S.VY] = twist_cfg[S.VYAW] = True
    gps_cfg = [False] * STATE_SIZE
    gps_cfg[S.X] = gps_cfg[S.Y] = True
    fused, dead = Ekf(EkfParams(two_d_mode=True)), Ekf(EkfParams(two_d_mode=True))
    c, s = math.cos(heading0), math.sin(heading0)
    for k in range(1, 120 * 20 + 1):
        t = k * 0.05
        # wheels: 2% scale error and a 0.002 rad/s yaw-rate bias
        odo = twist_measurement(t, (1.02 * v, 0.0, 0.0), (0.0, 0.0, w + 0.002), np.eye(6) * 1e-3, twist_cfg)
        fused.process(odo)
        dead.process(odo)
        if k % 20 == 0:
            x_m, y_m = truth(t)
            east, north = c * x_m - s * y_m + rng.normal(0, 0.5), s * x_m + c * y_m + rng.normal(0, 0.5)
            lat, lon = _offset(LAT0, LON0, east, north)
            p = nav.geodetic_to_map(lat, lon, 0.0)
            cov = nav.covariance_to_map(np.diag([0.25, 0.25, 1.0]))
            fused.process(position_measurement(t, p, cov, gps_cfg, threshold=0.999))
    end = truth(120.0)
    err_fused = float(np.hypot(*(fused.state[[S.X, S.Y]] - end)))
    err_dead = float(np.hypot(*(dead.state[[S.X, S.Y]] - end)))
    print(f"wheel-only error {err_dead:.2f} m, wheel+gps error {err_fused:.2f} m")
    assert err_dead > 3.0  # the wheels alone drift
    assert err_fused < 1.0
    lat, lon, _ = nav.map_to_geodetic((*fused.state[[S.X, S.Y]], 0.0))
    true_lat, true_lon = _offset(LAT0, LON0, c * end[0] - s * end[1], s * end[0] + c * end[1])
    _, _, dist = GEOD.inv(lon, lat, true_lon, true_lat)
    assert dist == pytest.approx(err_fused, abs=0.01)  # lat/lon of the estimate is as good as the estimate


@settings(max_examples=200, deadline=None)
@given(st.tuples(*(st.floats(-2000.0, 2000.0) for _ in range(3))), st.booleans(), st.floats(-3.2, 3.2))
def test_map_to_geodetic_is_the_projection_of_map_to_enu(p: tuple[float, float, float], local: bool,
                                                          yaw: float) -> None:
    # map_to_geodetic inlines map_to_enu on floats (it runs per published estimate): the same point, as pyproj
    # projects it back (UTM zone 19N there, or the tangent plane at the datum); 1e-11 deg is ~1 um
    nav = NavSat(NavSatParams(use_local_cartesian=local))
    nav.set_datum(42.2936, -71.2630, yaw, alt_m=50.0)
    nav.shift_map((0.4, -1.3, 0.2))
    e, n, u = nav.map_to_enu(p)
    lat, lon, alt = nav.map_to_geodetic(p)
    if local:
        plane = Transformer.from_pipeline(
            "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
            "+step +proj=topocentric +ellps=WGS84 +lat_0=42.2936 +lon_0=-71.263 +h_0=50.0")
        lon2, lat2, alt2 = plane.transform(e, n, u, direction=TransformDirection.INVERSE)
    else:
        utm = Transformer.from_crs("EPSG:4326", "EPSG:32619", always_xy=True)
        (lon2, lat2), alt2 = utm.transform(e, n, direction=TransformDirection.INVERSE), u
    assert lat == pytest.approx(lat2, abs=1e-11) and lon == pytest.approx(lon2, abs=1e-11)
    assert alt == pytest.approx(alt2, abs=1e-6)


@pytest.mark.parametrize("local", [False, True])
def test_a_datum_fix_without_altitude_takes_the_first_measured_one(local: bool) -> None:
    # A phone that had no altitude at the datum fix (it sends 0.0, decoded as NaN): the datum's altitude is
    # unknown, not 0 m, until a fix with one comes; that fix lands at the robot's height then.
    nav = NavSat(NavSatParams(use_local_cartesian=local))
    nav.set_datum_from_fix(LAT0, LON0, math.nan, (1.0, 2.0, 0.0), 0.0, 0.3)
    assert not nav.altitude_known
    lat, lon = _offset(LAT0, LON0, 30.0, -40.0)
    p = nav.geodetic_to_map(lat, lon, math.nan)
    known = NavSat(NavSatParams(use_local_cartesian=local))
    known.set_datum_from_fix(LAT0, LON0, 0.0, (1.0, 2.0, 0.0), 0.0, 0.3)
    assert math.isnan(p[2]) and np.allclose(p[:2], known.geodetic_to_map(lat, lon, 0.0)[:2], atol=1e-3)
    # the first measured altitude: 563.4 m, with the robot at z = 0.2 m in the map
    nav.set_datum_altitude(lat, lon, 563.4, 0.2)
    assert nav.altitude_known
    assert nav.geodetic_to_map(lat, lon, 563.4)[2] == pytest.approx(0.2, abs=1e-3)
    assert nav.geodetic_to_map(lat, lon, 565.4)[2] == pytest.approx(2.2, abs=1e-3)  # 2 m higher
    assert math.isnan(nav.geodetic_to_map(lat, lon, math.nan)[2])  # a fix without altitude: no z
    lat2, lon2, alt2 = nav.map_to_geodetic(tuple(nav.geodetic_to_map(lat, lon, 563.4)))
    assert (lat2, lon2, alt2) == pytest.approx((lat, lon, 563.4), abs=1e-8)


def test_without_any_altitude_the_map_still_gives_lat_lon_and_no_altitude() -> None:
    nav = NavSat(NavSatParams(use_local_cartesian=True))
    nav.set_datum_from_fix(LAT0, LON0, math.nan, (0.0, 0.0, 0.0), 0.0, 0.0)
    lat, lon, alt = nav.map_to_geodetic((10.0, 5.0, 0.0))
    assert math.isnan(alt)
    assert (lat, lon) == pytest.approx(_offset(LAT0, LON0, 10.0, 5.0), abs=1e-7)
