"""core/geodesy.py's UTM and local tangent plane equal pyproj's (<= 1 mm; a few nanometres in fact)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import Transformer
from pyproj.enums import TransformDirection

from roverd.core.geodesy import LocalTangentPlane, Utm, ecef_to_geodetic, geodetic_to_ecef

MM = 1e-3
DEG_PER_MM = 1e-3 / 111_000.0  # a millimetre of latitude, deg (and at most one of longitude at these latitudes)


def _pyproj_utm(zone: int, north: bool) -> Transformer:
    return Transformer.from_crs("EPSG:4326", f"EPSG:{(32600 if north else 32700) + zone}", always_xy=True)


@settings(max_examples=300, deadline=None)
@given(zone=st.integers(1, 60), north=st.booleans(), lat_frac=st.floats(0.0, 1.0),
       dlon=st.floats(-3.0, 3.0), alt=st.floats(-400.0, 9000.0))
def test_utm_equals_pyproj_in_every_zone(zone: int, north: bool, lat_frac: float, dlon: float, alt: float) -> None:
    # UTM's range: 0..84 N and 80 S..0, within 3 deg of the zone's central meridian
    lat = 84.0 * lat_frac if north else -80.0 * lat_frac
    lon = 6.0 * zone - 183.0 + dlon
    ref = _pyproj_utm(zone, north)
    e_ref, n_ref = ref.transform(lon, lat)
    utm = Utm(zone, north)
    e, n, u = utm.to_local(lat, lon, alt)
    assert math.hypot(e - e_ref, n - n_ref) <= MM and u == alt
    lat_back, lon_back, alt_back = utm.to_geodetic(e_ref, n_ref, alt)
    lon_ref, lat_ref = ref.transform(e_ref, n_ref, direction=TransformDirection.INVERSE)
    assert abs(lat_back - lat_ref) <= DEG_PER_MM and abs(math.remainder(lon_back - lon_ref, 360.0)) <= DEG_PER_MM
    assert alt_back == alt


@settings(max_examples=100, deadline=None)
@given(zone=st.sampled_from([32, 31, 33, 35, 37]), lat=st.floats(56.0, 84.0), dlon=st.floats(-6.0, 6.0))
def test_utm_equals_pyproj_in_the_widened_norway_and_svalbard_zones(zone: int, lat: float, dlon: float) -> None:
    # zone 32V reaches 6 deg east of its meridian, Svalbard's 31X-37X up to 6 deg either side
    lon = 6.0 * zone - 183.0 + dlon
    e_ref, n_ref = _pyproj_utm(zone, True).transform(lon, lat)
    e, n, _ = Utm(zone, True).to_local(lat, lon, 0.0)
    assert math.hypot(e - e_ref, n - n_ref) <= MM


def test_utm_known_point_and_bad_zone() -> None:
    # the central meridian at the equator: easting 500 km, northing 0 (north) or 10,000 km (south)
    assert Utm(31, True).to_local(0.0, 3.0, 0.0) == pytest.approx((500_000.0, 0.0, 0.0), abs=1e-9)
    assert Utm(31, False).to_local(0.0, 3.0, 0.0)[1] == pytest.approx(10_000_000.0, abs=1e-9)
    with pytest.raises(ValueError, match="1..60"):
        Utm(61, True)


@settings(max_examples=200, deadline=None)
@given(lat0=st.floats(-89.0, 89.0), lon0=st.floats(-180.0, 180.0), h0=st.floats(-400.0, 5000.0),
       dlat=st.floats(-0.2, 0.2), dlon=st.floats(-0.2, 0.2), dh=st.floats(-500.0, 500.0))
def test_local_tangent_plane_equals_pyproj_topocentric(lat0: float, lon0: float, h0: float, dlat: float,
                                                       dlon: float, dh: float) -> None:
    ref = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} +h_0={h0!r}")
    plane = LocalTangentPlane(lat0, lon0, h0)
    lat, lon, h = max(-90.0, min(90.0, lat0 + dlat)), lon0 + dlon, h0 + dh
    enu_ref = ref.transform(lon, lat, h)
    assert plane.to_local(lat, lon, h) == pytest.approx(enu_ref, abs=MM)
    lon_ref, lat_ref, h_ref = ref.transform(*enu_ref, direction=TransformDirection.INVERSE)
    lat_back, lon_back, h_back = plane.to_geodetic(*enu_ref)
    assert abs(lat_back - lat_ref) <= DEG_PER_MM and abs(h_back - h_ref) <= MM
    if abs(lat_ref) < 89.9:  # longitude is ill-defined at the pole
        assert abs(math.remainder(lon_back - lon_ref, 360.0)) <= DEG_PER_MM


@settings(max_examples=200, deadline=None)
@given(lat=st.floats(-90.0, 90.0), lon=st.floats(-180.0, 180.0), h=st.floats(-1000.0, 30000.0))
def test_ecef_round_trip(lat: float, lon: float, h: float) -> None:
    lat2, lon2, h2 = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, h))
    assert abs(lat2 - lat) <= 1e-10 and abs(h2 - h) <= 1e-6
    if abs(lat) < 89.999:
        assert abs(math.remainder(lon2 - lon, 360.0)) <= 1e-10
