"""Speed limits with diff_drive_controller SpeedLimiter semantics, checked with numbers."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from roverd.core.limits import (
    SpeedLimiter,
    SpeedLimits,
    limit,
    limit_acceleration,
    limit_jerk,
    limit_velocity,
)

LIN = SpeedLimits(max_velocity=1.0, min_velocity=-0.5, max_acceleration=0.8, max_jerk=5.0)


def test_velocity_clamped_with_separate_min() -> None:
    assert limit_velocity(1.7, LIN) == 1.0
    assert limit_velocity(-0.9, LIN) == -0.5
    assert limit_velocity(0.3, LIN) == 0.3
    # a missing min is the negated max, as in the ROS parameters
    assert limit_velocity(-3.0, SpeedLimits(max_velocity=2.0)) == -2.0


def test_acceleration_from_previous_command() -> None:
    # v0 = 0.2, dt = 0.1 s, a_max = 0.8 m/s^2: at most 0.08 m/s of change per step, both ways (min = -max)
    assert limit_acceleration(1.0, 0.2, 0.1, LIN) == pytest.approx(0.28)
    assert limit_acceleration(-1.0, 0.2, 0.1, LIN) == pytest.approx(0.12)
    assert limit_acceleration(0.25, 0.2, 0.1, LIN) == pytest.approx(0.25)
    asym = SpeedLimits(max_acceleration=0.5, min_acceleration=-2.0)
    assert limit_acceleration(0.0, 1.0, 0.1, asym) == pytest.approx(0.8)  # brake harder than it accelerates


def test_jerk_ros_formula() -> None:
    # ROS: da = clamp((v - v0) - (v0 - v1), j_min 2 dt^2, j_max 2 dt^2); v = v0 + (v0 - v1) + da
    # v1 = 0, v0 = 0.01, dt = 0.02: dt2 = 8e-4, jerk 5 -> da <= 0.004; v <= 0.01 + 0.01 + 0.004
    assert limit_jerk(1.0, 0.01, 0.0, 0.02, LIN) == pytest.approx(0.024)
    assert limit_jerk(0.0, 0.01, 0.0, 0.02, LIN) == pytest.approx(0.016)
    assert limit_jerk(0.021, 0.01, 0.0, 0.02, LIN) == pytest.approx(0.021)


def test_limit_order_jerk_acceleration_velocity() -> None:
    # With v0 = v1 = 0.99 a request of 5.0: jerk allows 0.99 + 0.004 ... then velocity clamps to 1.0
    assert limit(5.0, 0.99, 0.99, 0.02, LIN) == pytest.approx(0.994)
    assert limit(5.0, 0.999, 0.99, 0.02, LIN) == pytest.approx(1.0)


def test_unlimited_passes_through() -> None:
    none = SpeedLimits()
    assert limit(123.0, -4.0, 7.0, 0.02, none) == 123.0


def test_limiter_ramps_a_step_at_the_acceleration_limit() -> None:
    # 0 -> 0.5 m/s at 0.8 m/s^2 without jerk limit: 0.016 m/s per 20 ms step, 0.5 reached after 0.625 s
    lim = SpeedLimiter(SpeedLimits(max_velocity=1.0, max_acceleration=0.8))
    out = [lim.step(0.5, 0.02) for _ in range(40)]
    assert out[0] == pytest.approx(0.016)
    assert out[9] == pytest.approx(0.16)
    assert out[30] == pytest.approx(0.496)
    assert out[31] == pytest.approx(0.5)
    assert lim.last == 0.5


def test_limiter_with_jerk_rounds_the_start() -> None:
    lim = SpeedLimiter(LIN)
    out = [lim.step(0.5, 0.02) for _ in range(200)]
    steps = [b - a for a, b in zip([0.0, *out], out, strict=False)]
    assert max(steps) <= 0.8 * 0.02 + 1e-12  # acceleration never exceeded
    # accelerations grow by at most 2 x jerk x dt^2 per step (the ROS factor of two)
    assert all(b - a <= 2 * 5.0 * 0.02**2 + 1e-12 for a, b in zip(steps, steps[1:], strict=False))
    assert out[-1] == pytest.approx(0.5, abs=1e-6)
    # like ROS, jerk limiting (no look-ahead) carries the command briefly past the request
    assert 0.5 < max(out) < 0.52


def test_limiter_ramps_down_to_zero_for_deadman() -> None:
    lim = SpeedLimiter(SpeedLimits(max_acceleration=2.0), initial=0.5)
    out = [lim.step(0.0, 0.02) for _ in range(20)]
    assert out[11] == pytest.approx(0.02)
    assert out[12] == 0.0 and out[-1] == 0.0
    lim.reset()
    assert lim.last == 0.0


@given(
    st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=50),
    st.floats(0.005, 0.1),
)
def test_limiter_never_violates_its_limits(requests: list[float], dt: float) -> None:
    limits = SpeedLimits(max_velocity=1.0, max_acceleration=1.5)
    lim = SpeedLimiter(limits)
    prev = 0.0
    for v in requests:
        out = lim.step(v, dt)
        assert -1.0 <= out <= 1.0
        assert abs(out - prev) <= 1.5 * dt + 1e-9
        prev = out


def test_bad_limits_rejected() -> None:
    with pytest.raises(ValueError, match="above max"):
        SpeedLimits(max_velocity=1.0, min_velocity=2.0)
    with pytest.raises(ValueError, match="dt_s"):
        SpeedLimiter(LIN).step(0.1, -0.01)
