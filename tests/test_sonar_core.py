"""PING))) maths: echo to range at 0 and 35 deg C, REP-117 infinities, bearings, frames, scans, stop distance."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from roverd.core.sonar import (
    ScanAssembler,
    SonarParams,
    base_to_odom,
    echo_to_range_m,
    forward_cone_blocked,
    point_in_base,
    servo_to_bearing_rad,
    speed_of_sound_mps,
    stop_distance_m,
)

P20 = SonarParams()


@pytest.mark.parametrize(("temp_c", "c_mps"), [(0.0, 331.5), (35.0, 352.5)])
@pytest.mark.parametrize("echo_us", [500, 5000, 17000])
def test_range_at_0_and_35_c_within_1_mm(temp_c: float, c_mps: float, echo_us: int) -> None:
    # d = C t / 2 with C = 331.5 + 0.6 T: the echo is a round trip
    params = SonarParams(temperature_c=temp_c)
    assert speed_of_sound_mps(temp_c) == pytest.approx(c_mps)
    expected = c_mps * echo_us * 1e-6 / 2.0
    assert echo_to_range_m(echo_us, params) == pytest.approx(expected, abs=1e-3)


def test_worked_numbers() -> None:
    # 5 ms round trip at 0 C: 331.5 x 0.005 / 2 = 0.82875 m; at 35 C: 0.88125 m (6 % further)
    assert echo_to_range_m(5000, SonarParams(temperature_c=0.0)) == pytest.approx(0.82875, abs=1e-6)
    assert echo_to_range_m(5000, SonarParams(temperature_c=35.0)) == pytest.approx(0.88125, abs=1e-6)


def test_no_echo_is_inf_never_zero() -> None:
    assert echo_to_range_m(0, P20) == math.inf


def test_limits() -> None:
    # 3.0 m at 20 C (343.5 m/s) is a 17467 us round trip; 2 cm is 116 us
    assert echo_to_range_m(17460, P20) == pytest.approx(2.9988, abs=1e-3)
    assert echo_to_range_m(17480, P20) == math.inf  # beyond max: nothing in range
    assert echo_to_range_m(18500, P20) == math.inf  # the PING)))'s longest pulse
    assert echo_to_range_m(117, P20) == pytest.approx(0.0201, abs=1e-4)
    assert echo_to_range_m(100, P20) == -math.inf  # closer than measurable: REP-117 -inf, not 0


@given(st.integers(0, 40000), st.floats(-20.0, 50.0))
def test_range_never_zero_and_within_limits(echo_us: int, temp_c: float) -> None:
    r = echo_to_range_m(echo_us, SonarParams(temperature_c=temp_c))
    assert r != 0.0
    assert math.isinf(r) or 0.02 <= r <= 3.0


def test_servo_to_bearing() -> None:
    assert servo_to_bearing_rad(90, P20) == 0.0
    assert servo_to_bearing_rad(0, P20) == pytest.approx(-math.pi / 2)  # right
    assert servo_to_bearing_rad(180, P20) == pytest.approx(math.pi / 2)  # left
    flipped = SonarParams(servo_direction=-1, servo_offset_deg=3.0)
    assert servo_to_bearing_rad(0, flipped) == pytest.approx(math.radians(87.0))
    assert servo_to_bearing_rad(87, flipped) == pytest.approx(0.0)


def test_point_in_base_and_odom() -> None:
    params = SonarParams(mount_x_m=0.12, mount_y_m=-0.01, sensor_radius_m=0.02)
    x, y = point_in_base(0.0, 1.0, params) or (math.nan, math.nan)
    assert (x, y) == pytest.approx((1.14, -0.01))
    x, y = point_in_base(math.pi / 2, 0.5, params) or (math.nan, math.nan)
    assert (x, y) == pytest.approx((0.12, 0.51))
    assert point_in_base(0.0, math.inf, params) is None
    assert point_in_base(0.0, -math.inf, params) is None
    # rover at (2, 3) facing +y (yaw 90 deg): a point 1 m ahead in base_link is at (2, 4) in odom
    assert base_to_odom((1.0, 0.0), 2.0, 3.0, math.pi / 2) == pytest.approx((2.0, 4.0))
    assert base_to_odom((0.0, 1.0), 2.0, 3.0, math.pi / 2) == pytest.approx((1.0, 3.0))


def test_stop_distance() -> None:
    # d0 + v t + v^2 / (2 a): 0.15 + 0.5 x 0.2 + 0.25 / 2 = 0.375 m
    assert stop_distance_m(0.5, 0.15, 0.2, 1.0) == pytest.approx(0.375)
    assert stop_distance_m(-0.5, 0.15, 0.2, 1.0) == pytest.approx(0.15)  # reversing: only the margin
    with pytest.raises(ValueError, match="max_decel"):
        stop_distance_m(0.5, 0.1, 0.2, 0.0)


def test_forward_cone_blocked() -> None:
    half = math.radians(20)
    points = [(math.radians(-60), 0.1, 0.0), (math.radians(15), 0.8, 0.0), (0.0, math.inf, 0.0)]
    assert not forward_cone_blocked(points, half, 0.5)  # the close one is outside the cone
    assert forward_cone_blocked(points, half, 0.9)  # the 0.8 m one inside the cone is too close
    assert forward_cone_blocked([(0.0, -math.inf, 0.0)], half, 0.3)  # too close to measure blocks
    assert not forward_cone_blocked([(0.0, math.inf)], half, 0.3)
    assert not forward_cone_blocked([(0.0, math.nan)], half, 0.3)
    assert not forward_cone_blocked([], half, 0.3)


def test_scan_assembler_back_and_forth() -> None:
    sa = ScanAssembler(P20)
    t = 0.0
    done = []
    angles = [*range(0, 181, 10), *range(170, -1, -10), *range(10, 51, 10)]
    for a in angles:
        out = sa.add(t, a, 1.0 + a / 1000)
        if out is not None:
            done.append(out)
        t += 0.1
    assert len(done) == 2
    first, second = done
    assert len(first) == 19 and len(second) == 18
    assert first[0][0] == pytest.approx(-math.pi / 2)
    assert first[0][1:] == (1.0, 0.0)
    assert first[-1][0] == pytest.approx(math.pi / 2)
    assert second[0][0] == pytest.approx(servo_to_bearing_rad(170, P20))
    assert second[-1][0] == pytest.approx(-math.pi / 2)
    assert sa.last_scan == second
    assert [round(math.degrees(b)) + 90 for b, _, _ in sa.current] == [10, 20, 30, 40, 50]


def test_scan_assembler_wrap() -> None:
    # A sweep that always runs right to left and jumps back completes one scan per pass.
    sa = ScanAssembler(P20)
    t, done = 0.0, []
    for _ in range(3):
        for a in range(0, 181, 30):
            out = sa.add(t, a, 2.0)
            if out is not None:
                done.append(out)
            t += 0.1
    assert [len(s) for s in done] == [7, 7]
    assert all(s[0][0] == pytest.approx(-math.pi / 2) for s in done)


def test_scan_assembler_drops_a_sweep_after_a_gap() -> None:
    sa = ScanAssembler(P20, max_gap_s=1.0)
    for i, a in enumerate(range(0, 100, 10)):
        sa.add(0.1 * i, a, 1.0)
    assert sa.add(10.0, 80, 1.0) is None  # turned round, but after a 9 s silence: no partial scan
    assert len(sa.current) == 1
    assert sa.last_scan == ()
