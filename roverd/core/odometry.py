"""Wheel odometry from the firmware's int32 encoder counts: unwrap, rebase, windowed velocity, covariances.

Fixes what differential_drive's diff_tf got wrong: wrap handled in both directions, velocity that decays to zero
when the ticks stop (it used to keep the last non-zero value), and covariances that are never zero.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from roverd.core.kinematics import DriveGeometry, integrate_pose, wheel_distances_to_delta

Mat3 = tuple[float, float, float, float, float, float, float, float, float]

_WRAP = 1 << 32
_HALF = 1 << 31


def unwrap_delta(prev_count: int, count: int) -> int:
    """Signed tick difference count - prev_count of two int32 readings, across the +-2^31 wrap either way."""
    return (count - prev_count + _HALF) % _WRAP - _HALF


@dataclass(frozen=True, slots=True)
class OdometryParams:
    """Calibration and noise model of the wheel odometry."""

    geometry: DriveGeometry = field(default_factory=DriveGeometry)
    # 200 counts per revolution / 0.379 m circumference; `roverd calibrate ticks` measures each wheel.
    left_ticks_per_m: float = 527.4
    right_ticks_per_m: float = 527.4
    velocity_window_s: float = 0.1  # 5 samples at the default 50 Hz; 1 tick in the window = 0.019 m/s
    # var = floor + k |v|: the floor keeps EKFs from trusting a stopped rover infinitely, k covers slip.
    var_vx_floor: float = 1e-4  # (m/s)^2
    var_vx_per_mps: float = 4e-3  # (m/s)^2 per m/s
    var_vyaw_floor: float = 1e-3  # (rad/s)^2
    var_vyaw_per_rps: float = 2e-2  # (rad/s)^2 per rad/s
    # Dead-reckoned pose covariance for display: each wheel's distance variance grows by k |distance|.
    var_wheel_per_m: float = 1e-3  # m^2 per m rolled
    initial_pose_var: float = 1e-6  # m^2 and rad^2 on the diagonal at the start
    # A count step this far beyond what the motors can do is a missed firmware reset: rebase instead.
    max_ticks_per_s: float = 3000.0  # 200 RPM gives ~670 counts/s
    jump_slack_ticks: int = 100
    rebase_max_ticks: int = 2000  # after a reset, counts up to this are taken as ticks since the reset

    def __post_init__(self) -> None:
        if not (self.left_ticks_per_m > 0 and self.right_ticks_per_m > 0 and self.velocity_window_s > 0):
            raise ValueError("ticks per metre and velocity_window_s must be > 0")
        if min(self.var_vx_floor, self.var_vyaw_floor) <= 0:
            raise ValueError("covariance floors must be > 0")


@dataclass(frozen=True, slots=True)
class OdometryResult:
    """One odometry update; fields match messages.WheelOdom, plus the unwrapped tick totals for calibration."""

    t: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vyaw_rps: float
    var_vx: float  # (m/s)^2
    var_vyaw: float  # (rad/s)^2
    left_mps: float
    right_mps: float
    pose_cov: Mat3  # x, y, yaw, row-major
    left_ticks_total: int  # unwrapped, continuous across wraps and resets
    right_ticks_total: int
    rebased: bool = False  # this sample started a new count baseline


class WheelOdometry:
    """Integrates (t, left, right) int32 encoder counts into a pose and a twist with covariance."""

    def __init__(self, params: OdometryParams | None = None) -> None:
        self.params = params if params is not None else OdometryParams()
        self._last: tuple[float, int, int] | None = None  # t, raw left, raw right
        self._rebase_pending = False
        self._left_total = 0
        self._right_total = 0
        self._x = 0.0
        self._y = 0.0
        self._yaw = 0.0
        self._cov: npt.NDArray[np.float64] = np.eye(3) * self.params.initial_pose_var
        # (t, left m, right m) over the velocity window plus the one sample just before it.
        self._history: deque[tuple[float, float, float]] = deque()

    def reset_pose(self, x_m: float = 0.0, y_m: float = 0.0, yaw_rad: float = 0.0) -> None:
        """Set the dead-reckoned pose (m, m, rad) and restart its covariance; counts and velocity are kept."""
        self._x, self._y, self._yaw = x_m, y_m, yaw_rad
        self._cov = np.eye(3) * self.params.initial_pose_var

    def rebase(self) -> None:
        """Declare a firmware reset: the next counts start a new baseline near zero, with no pose jump."""
        self._rebase_pending = True

    def update(self, t: float, left_ticks: int, right_ticks: int) -> OdometryResult:
        """Feed cumulative int32 counts at time t (s); returns the pose and the twist at t."""
        p = self.params
        rebased = False
        if self._last is None:
            dl = dr = 0
        else:
            t0, l0, r0 = self._last
            if t < t0:
                raise ValueError(f"time went backwards: {t} < {t0}")
            if self._rebase_pending:
                dl, dr = self._rebase_delta(left_ticks, right_ticks)
                rebased = True
            else:
                dl, dr = unwrap_delta(l0, left_ticks), unwrap_delta(r0, right_ticks)
                limit = p.max_ticks_per_s * (t - t0) + p.jump_slack_ticks
                if abs(dl) > limit or abs(dr) > limit:
                    # Faster than the motors can turn: the firmware reset and we missed the event.
                    dl, dr = self._rebase_delta(left_ticks, right_ticks)
                    rebased = True
        self._rebase_pending = False
        self._last = (t, left_ticks, right_ticks)
        self._left_total += dl
        self._right_total += dr

        left_m = dl / p.left_ticks_per_m
        right_m = dr / p.right_ticks_per_m
        ds, dyaw = wheel_distances_to_delta(left_m, right_m, p.geometry)
        self._propagate_cov(left_m, right_m, ds, dyaw)
        self._x, self._y, self._yaw = integrate_pose(self._x, self._y, self._yaw, ds, dyaw)

        left_mps, right_mps = self._window_velocity(t)
        b = p.geometry.effective_track_m
        vx = 0.5 * (left_mps + right_mps)
        vyaw = (right_mps - left_mps) / b
        return OdometryResult(
            t=t,
            x_m=self._x,
            y_m=self._y,
            yaw_rad=self._yaw,
            vx_mps=vx,
            vyaw_rps=vyaw,
            var_vx=p.var_vx_floor + p.var_vx_per_mps * abs(vx),
            var_vyaw=p.var_vyaw_floor + p.var_vyaw_per_rps * abs(vyaw),
            left_mps=left_mps,
            right_mps=right_mps,
            pose_cov=_as_mat3(self._cov),
            left_ticks_total=self._left_total,
            right_ticks_total=self._right_total,
            rebased=rebased,
        )

    def _rebase_delta(self, left_ticks: int, right_ticks: int) -> tuple[int, int]:
        # A reset firmware counts up from zero, so small counts are ticks since the reset and are kept;
        # anything else (a spurious rebase) becomes the new baseline and moves nothing.
        m = self.params.rebase_max_ticks
        if abs(left_ticks) <= m and abs(right_ticks) <= m:
            return left_ticks, right_ticks
        return 0, 0

    def _window_velocity(self, t: float) -> tuple[float, float]:
        p = self.params
        hist = self._history
        left_m = self._left_total / p.left_ticks_per_m
        right_m = self._right_total / p.right_ticks_per_m
        hist.append((t, left_m, right_m))
        # Keep exactly one sample at or before t - window: it is the reference the distance is taken from.
        # (1e-9 s of slack so that float sums of the sample period do not lengthen the window by a sample;
        # pid.ReferenceModel models the same window the same way.)
        while len(hist) >= 2 and hist[1][0] <= t - p.velocity_window_s + 1e-9:
            hist.popleft()
        t_ref, l_ref, r_ref = hist[0]
        span = t - t_ref
        if span <= 0.0:
            return 0.0, 0.0
        # Distance over the time since the reference: when the ticks stop, the reference catches up within
        # one window and the speed falls to exactly zero, whichever way the wheel was turning.
        return (left_m - l_ref) / span, (right_m - r_ref) / span

    def _propagate_cov(self, left_m: float, right_m: float, ds: float, dyaw: float) -> None:
        p = self.params
        b = p.geometry.effective_track_m
        heading = self._yaw + 0.5 * dyaw
        c, s = math.cos(heading), math.sin(heading)
        # P' = F P F^T + G Q G^T with F = d pose'/d pose and G = d pose'/d (ds, dyaw) (midpoint arc model)
        f = np.array([[1.0, 0.0, -ds * s], [0.0, 1.0, ds * c], [0.0, 0.0, 1.0]])
        g = np.array([[c, -0.5 * ds * s], [s, 0.5 * ds * c], [0.0, 1.0]])
        # (ds, dyaw) = A (dl, dr) with wheel variances k |d|
        a = np.array([[0.5, 0.5], [-1.0 / b, 1.0 / b]])
        q_wheels = np.diag([p.var_wheel_per_m * abs(left_m), p.var_wheel_per_m * abs(right_m)])
        q = a @ q_wheels @ a.T
        self._cov = f @ self._cov @ f.T + g @ q @ g.T


def _as_mat3(m: npt.NDArray[np.float64]) -> Mat3:
    v = [float(x) for x in m.reshape(9)]
    return (v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8])
