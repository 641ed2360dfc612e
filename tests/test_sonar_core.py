"""PING))) maths: echo to range at 0 and 35 deg C, REP-117 infinities, bearings, frames, scans, stop distance,
the obstacle memory in the odom frame and the latched hold."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from roverd.core.sonar import (
    ObstacleMemory,
    Pose,
    ScanAssembler,
    SonarParams,
    base_to_odom,
    echo_to_range_m,
    forward_cone_blocked,
    next_hold,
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


# --- obstacle memory and hold -------------------------------------------------------------------------------

MOUNTED = SonarParams(mount_x_m=0.12, mount_y_m=-0.02, sensor_radius_m=0.01)
LOOK = math.radians(2.1)  # half a 4 deg sweep step, plus slack
HALF_CONE = math.radians(20)
ORIGIN: Pose = (0.0, 0.0, 0.0)
poses = st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi))


def memory(timeout_s: float = 30.0) -> ObstacleMemory:
    return ObstacleMemory(MOUNTED, timeout_s)


@given(poses, st.floats(-1.5, 1.5), st.floats(0.05, 2.9), poses)
def test_kept_echoes_stay_put_in_the_odom_frame(seen_from: Pose, bearing: float, rng: float, now_at: Pose) -> None:
    # However the rover moves after the ping, the echo's bearing and range from the new pose lead back to the
    # same odom point (the memory moves relative to the rover exactly as the world does).
    mem = memory()
    mem.observe(1.0, bearing, rng, seen_from, LOOK)
    [kept] = mem.points
    expected = base_to_odom(point_in_base(bearing, rng, MOUNTED) or (math.nan, math.nan), *seen_from)
    assert (kept.x_m, kept.y_m) == pytest.approx(expected, abs=1e-9)
    [(b, r, _)] = mem.polar(now_at)
    again = base_to_odom(point_in_base(b, r, MOUNTED) or (math.nan, math.nan), *now_at)
    assert again == pytest.approx(expected, abs=1e-6)
    if seen_from == now_at:
        assert (b, r) == pytest.approx((bearing, rng), abs=1e-9)


def test_driving_forward_closes_the_remembered_range() -> None:
    mem = memory()
    mem.observe(0.0, 0.0, 1.5, ORIGIN, LOOK)
    assert mem.nearest_in_cone(ORIGIN, HALF_CONE) == pytest.approx(1.5)
    assert mem.nearest_in_cone((0.6, 0.0, 0.0), HALF_CONE) == pytest.approx(0.9, abs=1e-3)


def test_looking_elsewhere_keeps_an_echo_looking_again_clear_forgets_it() -> None:
    mem = memory()
    mem.observe(0.0, 0.0, 0.5, ORIGIN, LOOK)
    for i, deg in enumerate(range(-90, -10, 4)):  # the sweep looks away: nothing there
        mem.observe(0.1 * (i + 1), math.radians(deg), math.inf, ORIGIN, LOOK)
    mem.observe(9.0, math.radians(4), math.inf, ORIGIN, LOOK)  # one step off: not the same look
    assert mem.nearest_in_cone(ORIGIN, HALF_CONE) == pytest.approx(0.5)
    mem.observe(9.1, math.radians(2), math.inf, ORIGIN, LOOK)  # within half a step: looked again, clear
    assert mem.nearest_in_cone(ORIGIN, HALF_CONE) == math.inf


def test_looking_again_replaces_the_echo_with_the_new_range() -> None:
    mem = memory()
    mem.observe(0.0, 0.0, 0.5, ORIGIN, LOOK)
    mem.observe(1.0, 0.0, 2.0, ORIGIN, LOOK)  # what was at 0.5 m has gone; something at 2 m
    assert [round(r, 6) for _, r, _ in mem.polar(ORIGIN)] == [2.0]
    mem.observe(2.0, 0.0, 0.3, ORIGIN, LOOK)  # someone stepped in: the nearer echo is what the beam sees
    assert [round(r, 6) for _, r, _ in mem.polar(ORIGIN)] == [0.3]
    assert mem.points[0].t == 2.0


def test_a_pole_seen_by_several_looks_survives_a_dropout_and_a_look_past_it() -> None:
    # A pole straight ahead inside a 10 deg half beam is seen by the looks at -8 ... +8 deg. One dropped echo
    # (or a look at the beam's edge that misses it) clears only its own look; the others keep the hold.
    mem = memory()
    for i, deg in enumerate(range(-8, 9, 4)):
        mem.observe(0.1 * i, math.radians(deg), 0.6, ORIGIN, LOOK)
    mem.observe(1.0, 0.0, math.inf, ORIGIN, LOOK)
    mem.observe(1.1, math.radians(8), math.inf, ORIGIN, LOOK)
    assert mem.nearest_in_cone(ORIGIN, HALF_CONE) == pytest.approx(0.6, abs=0.01)


def test_too_close_to_measure_is_kept_at_the_minimum_range_and_nan_is_ignored() -> None:
    mem = memory()
    mem.observe(0.0, 0.0, -math.inf, ORIGIN, LOOK)
    assert mem.nearest_in_cone(ORIGIN, HALF_CONE) == pytest.approx(MOUNTED.min_range_m)
    mem.observe(0.1, 0.0, math.nan, ORIGIN, LOOK)
    assert len(mem.points) == 1


def test_turning_away_takes_the_echo_out_of_the_cone() -> None:
    mem = memory()
    mem.observe(0.0, 0.0, 0.4, ORIGIN, LOOK)
    turned: Pose = (0.0, 0.0, math.radians(-40))  # turned right: the echo is now 40 deg to the left
    assert mem.nearest_in_cone(turned, HALF_CONE) == math.inf
    mem.expire(1.0, turned)
    assert len(mem.points) == 1  # still in the servo's reach: turning back brings the hold back
    assert mem.nearest_in_cone(ORIGIN, HALF_CONE) == pytest.approx(0.4)


def test_expiry_timeout_reach_and_range() -> None:
    mem = memory(timeout_s=30.0)
    mem.observe(0.0, 0.0, 0.5, ORIGIN, LOOK)
    mem.expire(30.0, ORIGIN)
    assert len(mem.points) == 1
    mem.expire(30.1, ORIGIN)
    assert mem.points == ()  # never looked at again: aged out

    mem.observe(0.0, 0.0, 0.5, ORIGIN, LOOK)
    mem.expire(1.0, (0.0, 0.0, math.pi))  # turned round: the servo cannot point at it, nothing can clear it
    assert mem.points == ()

    mem.observe(0.0, 0.0, 2.5, ORIGIN, LOOK)
    mem.expire(1.0, (-0.6, 0.0, 0.0))  # reversed until it is beyond the sensor's range
    assert mem.points == ()


def test_memory_is_bounded() -> None:
    mem = ObstacleMemory(MOUNTED, 30.0, max_points=5)
    for i in range(20):
        mem.observe(float(i), 0.0, 1.0, (0.1 * i, 10.0 * i, 0.0), LOOK)
    assert len(mem.points) == 5
    assert mem.points[-1].t == 19.0


def test_memory_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        ObstacleMemory(MOUNTED, 0.0)


def test_hold_engages_latches_and_releases_beyond_the_largest_stop_distance() -> None:
    assert next_hold(0.7, 0.68, None, 0.05) is None
    held = next_hold(0.6, 0.68, None, 0.05)
    assert held == pytest.approx(0.68)
    # Stopped: the stop distance for speed 0 is only d0, but the hold keeps the distance it engaged for.
    held = next_hold(0.45, 0.4, held, 0.05)
    assert held == pytest.approx(0.68)
    assert next_hold(0.72, 0.4, held, 0.05) is not None  # inside the hysteresis
    assert next_hold(0.74, 0.4, held, 0.05) is None  # reversed clear of it
    assert next_hold(math.inf, 0.4, held, 0.05) is None  # turned away or found gone


@given(st.floats(0.0, 5.0), st.floats(0.0, 2.0), st.none() | st.floats(0.0, 2.0), st.floats(0.0, 0.2))
def test_hold_never_allows_forward_inside_the_stop_distance(nearest: float, stop: float, held: float | None,
                                                              hysteresis: float) -> None:
    after = next_hold(nearest, stop, held, hysteresis)
    if nearest < stop:
        assert after is not None and after >= stop
    if after is not None and held is not None:
        assert after >= held  # a held stop distance only grows until release
