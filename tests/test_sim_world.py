"""Simulator world: loading, geodesy, ray casting and the sonar's cone query against geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.sim.world import Circle, Datum, Polygon, Pose2D, Rect, World, load_world, world_from_dict


def world_of(rects: tuple[Rect, ...] = (), circles: tuple[Circle, ...] = (),
             polygons: tuple[Polygon, ...] = ()) -> World:
    return World(name="t", datum=Datum(27.3858, -82.5572), bounds_m=(-50, -50, 50, 50),
                 start=Pose2D(0, 0, 0), rects=rects, circles=circles, polygons=polygons)


def test_default_parking_lot_loads_with_cars_poles_and_a_kerb() -> None:
    w = load_world()
    assert w.name == "parking_lot"
    assert len(w.rects) >= 30 and len(w.circles) >= 3 and len(w.polygons) == 1
    assert w.inside_bounds(w.start.x_m, w.start.y_m)
    assert w.clearance_m(w.start.x_m, w.start.y_m) > 2.0
    assert w.start.yaw_rad == pytest.approx(math.pi)  # facing west, as in the thesis
    assert w.datum.declination_rad == pytest.approx(math.radians(-5.6))
    assert any(abs(math.remainder(r.yaw_rad, math.pi / 2)) > 0.1 for r in w.rects)  # angled bays


def test_geodesy_round_trip_and_scale() -> None:
    w = load_world()
    assert w.to_geodetic(0.0, 0.0) == pytest.approx((w.datum.lat_deg, w.datum.lon_deg), abs=1e-12)
    lat, lon = w.to_geodetic(100.0, 0.0)
    assert (lon - w.datum.lon_deg) * 111_320 * math.cos(math.radians(w.datum.lat_deg)) == pytest.approx(100, rel=3e-3)
    lat, lon = w.to_geodetic(0.0, 100.0)
    assert (lat - w.datum.lat_deg) * 110_800 == pytest.approx(100, rel=3e-3)
    assert w.from_geodetic(*w.to_geodetic(37.5, -12.25)) == pytest.approx((37.5, -12.25), abs=1e-6)


def test_rays_hit_a_rotated_rectangle_where_geometry_says() -> None:
    w = world_of(rects=(Rect(5.0, 0.0, 2.0, 2.0, math.radians(45)),))
    # A square rotated 45 deg: its corner points at the origin, at x = 5 - sqrt(2).
    r = w.cast_rays(0.0, 0.0, np.array([0.0, math.pi / 2, math.pi]), 10.0)
    assert r[0] == pytest.approx(5 - math.sqrt(2), abs=1e-9)
    assert np.isinf(r[1]) and np.isinf(r[2])
    assert np.isinf(w.cast_rays(0.0, 0.0, np.array([0.0]), 3.0)[0])  # beyond max range


def test_rays_hit_circles_and_polygons() -> None:
    w = world_of(circles=(Circle(0.0, 4.0, 0.5),), polygons=(Polygon(((-3, -1), (-2, -1), (-2, 1), (-3, 1))),))
    r = w.cast_rays(0.0, 0.0, np.array([math.pi / 2, math.pi]), 10.0)
    assert r == pytest.approx([3.5, 2.0], abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(d=st.floats(0.3, 2.8), bearing=st.floats(-1.2, 1.2), half=st.floats(0.05, 0.3))
def test_cone_nearest_against_a_wall_is_exact(d: float, bearing: float, half: float) -> None:
    w = world_of(rects=(Rect(d + 0.5, 0.0, 1.0, 40.0),))  # wall face at x = d
    got = w.nearest_in_cone(0.0, 0.0, bearing, half, 10.0)
    # Nearest wall point inside the cone: the perpendicular foot if the cone contains bearing 0, else the edge
    # of the cone closest to it.
    off = 0.0 if abs(bearing) <= half else abs(bearing) - half
    assert got == pytest.approx(d / math.cos(off), rel=1e-9)
    # Sampling the cone densely can only find points as far or farther.
    rays = w.cast_rays(0.0, 0.0, np.linspace(bearing - half, bearing + half, 201), 10.0)
    assert float(rays.min()) >= got - 1e-9
    assert float(rays.min()) == pytest.approx(got, rel=2e-3)


def test_cone_sees_a_pole_inside_the_beam_only() -> None:
    half = math.radians(10)
    for bearing_deg, seen in ((0, True), (8, True), (13, True), (15, False), (-15, False)):
        b = math.radians(bearing_deg)
        w = world_of(circles=(Circle(2.0 * math.cos(b), 2.0 * math.sin(b), 0.15),))
        got = w.nearest_in_cone(0.0, 0.0, 0.0, half, 3.0)
        assert math.isfinite(got) == seen, bearing_deg
        if abs(bearing_deg) <= 10:
            assert got == pytest.approx(1.85, abs=1e-9)


def test_clearance_and_containment() -> None:
    w = world_of(rects=(Rect(0.0, 0.0, 2.0, 1.0),), circles=(Circle(5.0, 0.0, 1.0),))
    assert w.clearance_m(0.0, 2.0) == pytest.approx(1.5)
    assert w.clearance_m(2.0, 0.0) == pytest.approx(1.0)
    assert w.clearance_m(0.2, 0.1) == 0.0 and w.inside_obstacle(0.2, 0.1)
    assert w.inside_obstacle(5.5, 0.0) and not w.inside_obstacle(3.0, 3.0)


def test_bad_world_files_are_refused() -> None:
    base = {"datum": {"lat_deg": 27.0, "lon_deg": -82.0},
            "bounds": {"min_x_m": 0, "min_y_m": 0, "max_x_m": 10, "max_y_m": 10}, "start": {"x_m": 1, "y_m": 1}}
    with pytest.raises(ValueError, match="lat_deg"):
        world_from_dict({**base, "datum": {"lon_deg": 1.0}})
    with pytest.raises(ValueError, match="start"):
        world_from_dict({**base, "circle": [{"x_m": 1, "y_m": 1, "radius_m": 0.5}]})
    with pytest.raises(ValueError, match="number"):
        world_from_dict({**base, "circle": [{"x_m": "1", "y_m": 1, "radius_m": 0.5}]})
