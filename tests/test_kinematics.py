"""Skid-steer kinematics: twist <-> wheels, exact arcs, and the tiny-turn series."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from roverd.core.kinematics import (
    DriveGeometry,
    integrate_pose,
    scale_to_wheel_limit,
    sinc_half,
    twist_to_wheels,
    wheel_distances_to_delta,
    wheels_to_twist,
    wrap_angle,
)

GEOM = DriveGeometry(track_m=0.25, skid_multiplier=1.6, wheel_diameter_m=0.1207)
speeds = st.floats(-2.0, 2.0, allow_nan=False)
rates = st.floats(-8.0, 8.0, allow_nan=False)
angles = st.floats(-math.pi, math.pi, allow_nan=False)
geoms = st.builds(
    DriveGeometry,
    track_m=st.floats(0.1, 1.0),
    skid_multiplier=st.floats(1.0, 2.0),
    wheel_diameter_m=st.floats(0.05, 0.3),
)


def test_geometry_numbers() -> None:
    g = DriveGeometry()
    assert g.wheel_circumference_m == pytest.approx(0.3792, abs=1e-4)
    # 200 RPM x 0.379 m = 1.264 m/s: the command-1.0 speed the PID's feed-forward assumes
    assert g.max_wheel_mps == pytest.approx(1.264, abs=1e-3)
    assert GEOM.effective_track_m == pytest.approx(0.40)
    with pytest.raises(ValueError, match="must be > 0"):
        DriveGeometry(track_m=0.0)


def test_twist_to_wheels_numbers() -> None:
    # v = 0.5, w = 1 rad/s, b = 0.4: L = 0.5 - 0.2, R = 0.5 + 0.2
    left, right = twist_to_wheels(0.5, 1.0, GEOM)
    assert (left, right) == pytest.approx((0.3, 0.7))
    # spinning in place: wheels opposite, equal
    assert twist_to_wheels(0.0, -2.0, GEOM) == pytest.approx((0.4, -0.4))


@given(speeds, rates, geoms)
def test_wheels_inverse_of_twist(v: float, w: float, g: DriveGeometry) -> None:
    left, right = twist_to_wheels(v, w, g)
    v2, w2 = wheels_to_twist(left, right, g)
    assert v2 == pytest.approx(v, abs=1e-9)
    assert w2 == pytest.approx(w, abs=1e-9)


@given(speeds, speeds, geoms)
def test_twist_inverse_of_wheels(left: float, right: float, g: DriveGeometry) -> None:
    v, w = wheels_to_twist(left, right, g)
    assert twist_to_wheels(v, w, g) == pytest.approx((left, right), abs=1e-9)


def test_skid_multiplier_reduces_reported_rotation() -> None:
    rigid = DriveGeometry(track_m=0.25, skid_multiplier=1.0)
    _, dyaw_rigid = wheel_distances_to_delta(-0.1, 0.1, rigid)
    _, dyaw_skid = wheel_distances_to_delta(-0.1, 0.1, GEOM)
    assert dyaw_rigid == pytest.approx(0.8)
    assert dyaw_skid == pytest.approx(0.8 / 1.6)


@given(angles, st.floats(-5.0, 5.0), st.integers(1, 200))
def test_straight_line_exact(yaw: float, distance: float, steps: int) -> None:
    x, y, th = 1.0, -2.0, yaw
    for _ in range(steps):
        x, y, th = integrate_pose(x, y, th, distance / steps, 0.0)
    assert x == pytest.approx(1.0 + distance * math.cos(yaw), abs=1e-9)
    assert y == pytest.approx(-2.0 + distance * math.sin(yaw), abs=1e-9)
    assert th == pytest.approx(wrap_angle(yaw), abs=1e-12)


@given(st.floats(0.2, 3.0), st.sampled_from([1, 3, 7, 50]), st.sampled_from([1.0, -1.0]))
def test_circle_exact_in_any_number_of_steps(radius: float, steps: int, turn: float) -> None:
    # A full circle in any number of arcs returns exactly to the start; a half circle ends 2R to the side.
    x = y = yaw = 0.0
    for _ in range(steps):
        x, y, yaw = integrate_pose(x, y, yaw, math.pi * radius / steps, turn * math.pi / steps)
    assert x == pytest.approx(0.0, abs=1e-9)
    assert y == pytest.approx(turn * 2.0 * radius, abs=1e-9)
    for _ in range(steps):
        x, y, yaw = integrate_pose(x, y, yaw, math.pi * radius / steps, turn * math.pi / steps)
    assert (x, y) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert math.sin(yaw) == pytest.approx(0.0, abs=1e-9)
    assert math.cos(yaw) > 0.0


def test_arc_matches_closed_form() -> None:
    # x = R (sin(yaw + dyaw) - sin(yaw)), y = -R (cos(yaw + dyaw) - cos(yaw)), R = ds / dyaw
    yaw, ds, dyaw = 0.3, 0.7, 1.1
    r = ds / dyaw
    x, y, th = integrate_pose(0.0, 0.0, yaw, ds, dyaw)
    assert x == pytest.approx(r * (math.sin(yaw + dyaw) - math.sin(yaw)), abs=1e-12)
    assert y == pytest.approx(-r * (math.cos(yaw + dyaw) - math.cos(yaw)), abs=1e-12)
    assert th == pytest.approx(1.4)


@given(angles, st.floats(-1.0, 1.0), st.floats(-3e-4, 3e-4))
def test_continuous_through_zero_turn(yaw: float, ds: float, dyaw: float) -> None:
    # Across the series/quotient switch at |dyaw| = 2e-4 the result follows the closed form with no jump.
    x, y, _ = integrate_pose(0.0, 0.0, yaw, ds, dyaw)
    exact_chord = ds * (1.0 - dyaw * dyaw / 24.0)
    assert x == pytest.approx(exact_chord * math.cos(yaw + dyaw / 2), abs=1e-15)
    assert y == pytest.approx(exact_chord * math.sin(yaw + dyaw / 2), abs=1e-15)


def test_sinc_half_has_no_step_at_the_switch() -> None:
    below, above = sinc_half(2e-4 * (1 - 1e-12)), sinc_half(2e-4 * (1 + 1e-12))
    assert abs(below - above) < 1e-15
    assert sinc_half(0.0) == 1.0
    assert sinc_half(math.pi) == pytest.approx(2.0 / math.pi)


@given(speeds, speeds, st.floats(0.1, 2.0))
def test_scale_to_wheel_limit_keeps_curvature(left: float, right: float, max_mps: float) -> None:
    sl, sr = scale_to_wheel_limit(left, right, max_mps)
    assert max(abs(sl), abs(sr)) <= max_mps + 1e-12
    assert sl * right == pytest.approx(sr * left, abs=1e-9)  # same ratio, same turning radius


def test_wrap_angle() -> None:
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap_angle(0.25) == 0.25
