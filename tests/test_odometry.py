"""Wheel odometry: 32-bit wrap both ways, firmware resets, per-wheel calibration, decaying velocity, covariance."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from roverd.core.kinematics import DriveGeometry
from roverd.core.odometry import OdometryParams, OdometryResult, WheelOdometry, unwrap_delta

TPM = 527.4
GEOM = DriveGeometry(track_m=0.25, skid_multiplier=1.6)
PARAMS = OdometryParams(geometry=GEOM, left_ticks_per_m=TPM, right_ticks_per_m=TPM)
DT = 0.02  # the firmware's default 50 Hz
ONE_TICK_M = 1.0 / TPM


def int32(n: int) -> int:
    """What the firmware sends for a running count n."""
    return (n + (1 << 31)) % (1 << 32) - (1 << 31)


def drive(
    odom: WheelOdometry,
    left_mps: Callable[[float], float],
    right_mps: Callable[[float], float],
    duration_s: float,
    start_counts: tuple[int, int] = (0, 0),
    t0: float = 0.0,
    tpm: tuple[float, float] = (TPM, TPM),
) -> list[OdometryResult]:
    """Feed the encoder counts a rover with these wheel speeds would send, every DT."""
    out = []
    dl = dr = 0.0
    n = round(duration_s / DT)
    for k in range(n + 1):
        t = t0 + k * DT
        if k:
            dl += left_mps(t) * DT
            dr += right_mps(t) * DT
        cl = start_counts[0] + math.floor(dl * tpm[0])
        cr = start_counts[1] + math.floor(dr * tpm[1])
        out.append(odom.update(t, int32(cl), int32(cr)))
    return out


def const(v: float) -> Callable[[float], float]:
    return lambda _t: v


@given(st.integers(-(1 << 31), (1 << 31) - 1), st.integers(-(1 << 30), 1 << 30))
def test_unwrap_delta_any_int32(start: int, delta: int) -> None:
    assert unwrap_delta(start, int32(start + delta)) == delta


def test_straight_metre() -> None:
    res = drive(WheelOdometry(PARAMS), const(0.5), const(0.5), 2.0)[-1]
    assert res.x_m == pytest.approx(1.0, abs=ONE_TICK_M)
    assert res.y_m == pytest.approx(0.0, abs=1e-12)
    assert res.vx_mps == pytest.approx(0.5, abs=1.0 / (TPM * PARAMS.velocity_window_s))


def test_spin_uses_effective_track() -> None:
    # Wheels +-0.2 m/s for 2 s with b = 0.4 m: yaw rate 1 rad/s, 2 rad turned, no translation
    res = drive(WheelOdometry(PARAMS), const(-0.2), const(0.2), 2.0)[-1]
    assert res.yaw_rad == pytest.approx(2.0, abs=2 * ONE_TICK_M / 0.4)
    assert math.hypot(res.x_m, res.y_m) < 2 * ONE_TICK_M
    assert res.vyaw_rps == pytest.approx(1.0, abs=0.1)


@pytest.mark.parametrize(
    ("start", "speed"),
    [((1 << 31) - 300, 0.5), (-(1 << 31) + 300, -0.5), ((1 << 31) - 10, -0.5), (-(1 << 31) + 10, 0.5)],
)
def test_wrap_crossing_leaves_pose_identical(start: int, speed: float) -> None:
    # Forward across +2^31 and backward across -2^31 (and the short way back): identical to starting at 0.
    wrapped = drive(WheelOdometry(PARAMS), const(speed), const(speed * 0.9), 3.0, (start, start))
    plain = drive(WheelOdometry(PARAMS), const(speed), const(speed * 0.9), 3.0, (0, 0))
    assert not any(r.rebased for r in wrapped)
    for a, b in zip(wrapped, plain, strict=True):
        assert (a.x_m, a.y_m, a.yaw_rad) == (b.x_m, b.y_m, b.yaw_rad)
        assert a.vx_mps == b.vx_mps


def samples(
    left_mps: Callable[[float], float], right_mps: Callable[[float], float], duration_s: float
) -> list[tuple[float, int, int]]:
    """(t, left, right) running counts of a drive starting at zero counts."""
    out = []
    dl = dr = 0.0
    for k in range(round(duration_s / DT) + 1):
        t = k * DT
        if k:
            dl += left_mps(t) * DT
            dr += right_mps(t) * DT
        out.append((t, math.floor(dl * TPM), math.floor(dr * TPM)))
    return out


@pytest.mark.parametrize("announced", [True, False])
def test_firmware_reset_mid_drive_is_continuous(announced: bool) -> None:
    # A 4 s curve; 2 s in, the Arduino resets and its counts restart from zero. With the reset announced by
    # rebase() or only seen as an impossible jump, the pose follows a drive without the reset.
    drive_counts = samples(const(0.5), const(0.4), 4.0)
    start = (123_456, -654_321)
    k_reset = 100
    _, l_at, r_at = drive_counts[k_reset - 1]
    ref, odom = WheelOdometry(PARAMS), WheelOdometry(PARAMS)
    ref_out, out = [], []
    for k, (t, cl, cr) in enumerate(drive_counts):
        ref_out.append(ref.update(t, int32(start[0] + cl), int32(start[1] + cr)))
        if k < k_reset:
            out.append(odom.update(t, int32(start[0] + cl), int32(start[1] + cr)))
        else:
            if k == k_reset and announced:
                odom.rebase()
            # the reset happened just after the previous sample: these are ticks since the reset
            out.append(odom.update(t, cl - l_at, cr - r_at))
    assert out[k_reset].rebased and not any(r.rebased for r in ref_out)
    for a, b in zip(out, ref_out, strict=True):
        assert math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < ONE_TICK_M
        assert a.yaw_rad == pytest.approx(b.yaw_rad, abs=ONE_TICK_M / GEOM.effective_track_m)
        assert a.vx_mps == pytest.approx(b.vx_mps, abs=1e-9)
    assert out[-1].left_ticks_total == ref_out[-1].left_ticks_total


def test_reset_between_samples_counts_ticks_since_reset() -> None:
    # The first counts after a reset are ticks since the reset: kept, so the pose keeps moving forward.
    odom = WheelOdometry(PARAMS)
    before = drive(odom, const(0.5), const(0.5), 1.0, (500_000, 500_000))[-1]
    odom.rebase()
    res = odom.update(1.0 + DT, 7, 7)
    assert res.x_m - before.x_m == pytest.approx(7 * ONE_TICK_M, abs=1e-12)


def test_spurious_rebase_does_not_jump() -> None:
    # rebase() with counts that were not reset (large): they become the new baseline, the pose stays put.
    odom = WheelOdometry(PARAMS)
    before = drive(odom, const(0.3), const(0.3), 1.0, (900_000, 900_000))[-1]
    odom.rebase()
    res = odom.update(1.0 + DT, 900_000 + 158, 900_000 + 158)
    assert (res.x_m, res.y_m) == (before.x_m, before.y_m)
    assert res.rebased


def test_left_and_right_calibrated_apart() -> None:
    # The left encoder gives 500 ticks/m and the right 560: calibrated, equal wheel speeds drive straight.
    params = OdometryParams(geometry=GEOM, left_ticks_per_m=500.0, right_ticks_per_m=560.0)
    res = drive(WheelOdometry(params), const(0.5), const(0.5), 4.0, tpm=(500.0, 560.0))[-1]
    assert res.x_m == pytest.approx(2.0, abs=2.0 / 500)
    assert abs(res.yaw_rad) < 2.0 / 500 / GEOM.effective_track_m
    assert res.left_mps == pytest.approx(0.5, abs=0.03)
    assert res.right_mps == pytest.approx(0.5, abs=0.03)


@pytest.mark.parametrize("speed", [0.5, -0.5])
def test_velocity_decays_to_zero_when_ticks_stop(speed: float) -> None:
    # Drive 1 s then stop dead: one window after the last tick the speed is exactly zero, both directions.
    odom = WheelOdometry(PARAMS)
    results = drive(odom, lambda t: speed if t <= 1.0 else 0.0, lambda t: speed if t <= 1.0 else 0.0, 1.5)
    assert [r.vx_mps for r in results if r.t == pytest.approx(1.0)][0] == pytest.approx(speed, abs=0.02)
    after = [r for r in results if r.t >= 1.0 + PARAMS.velocity_window_s + DT]
    assert after
    assert all(r.vx_mps == 0.0 and r.left_mps == 0.0 and r.right_mps == 0.0 for r in after)
    # and on the way down it passes through in-between values rather than holding the last one
    mid = [r.vx_mps for r in results if 1.0 < r.t < 1.0 + PARAMS.velocity_window_s]
    assert any(0.0 < abs(v) < abs(speed) * 0.9 for v in mid)


def test_reversing_follows_within_one_window() -> None:
    odom = WheelOdometry(PARAMS)
    results = drive(odom, lambda t: 0.5 if t < 1.0 else -0.5, lambda t: 0.5 if t < 1.0 else -0.5, 2.0)
    late = [r.vx_mps for r in results if r.t >= 1.0 + PARAMS.velocity_window_s + DT]
    assert all(v == pytest.approx(-0.5, abs=0.02) for v in late)


def test_covariances_never_zero_and_grow_with_speed() -> None:
    odom = WheelOdometry(PARAMS)
    rest = drive(odom, const(0.0), const(0.0), 0.5)[-1]
    assert rest.var_vx >= PARAMS.var_vx_floor > 0.0
    assert rest.var_vyaw >= PARAMS.var_vyaw_floor > 0.0
    fast = drive(WheelOdometry(PARAMS), const(1.0), const(0.6), 1.0)[-1]
    assert fast.var_vx == pytest.approx(PARAMS.var_vx_floor + PARAMS.var_vx_per_mps * abs(fast.vx_mps))
    assert fast.var_vx > rest.var_vx
    assert fast.var_vyaw > rest.var_vyaw


def test_pose_covariance_grows_and_stays_symmetric_positive() -> None:
    odom = WheelOdometry(PARAMS)
    results = drive(odom, const(0.5), const(0.3), 10.0)
    covs = [np.array(r.pose_cov).reshape(3, 3) for r in results]
    for c in (covs[0], covs[-1]):
        assert np.allclose(c, c.T)
        assert np.all(np.linalg.eigvalsh(c) > 0.0)
    assert np.trace(covs[-1]) > 100 * np.trace(covs[0])
    # yaw uncertainty after the wheels rolled 5 m and 3 m: sqrt(1e-3 m^2/m x (5 + 3) m) / 0.4 m = 0.224 rad
    assert math.sqrt(covs[-1][2, 2]) == pytest.approx(0.224, rel=0.02)


def test_time_backwards_rejected() -> None:
    odom = WheelOdometry(PARAMS)
    odom.update(1.0, 0, 0)
    with pytest.raises(ValueError, match="backwards"):
        odom.update(0.5, 0, 0)


def test_reset_pose_keeps_counting() -> None:
    odom = WheelOdometry(PARAMS)
    odom.update(0.0, 1000, 1000)
    odom.update(1.0, 2000, 2000)
    odom.reset_pose(10.0, 0.0, math.pi / 2)
    res = odom.update(1.1, 2053, 2053)
    assert res.x_m == pytest.approx(10.0, abs=1e-12)
    assert res.y_m == pytest.approx(53 * ONE_TICK_M, abs=1e-12)
    assert res.left_ticks_total == 1053
