"""Wheel odometry from the firmware's int32 encoder counts: unwrap, rebase, windowed velocity, covariances.

Fixes what differential_drive's diff_tf got wrong: wrap handled in both directions, velocity that decays to zero
when the ticks stop (it used to keep the last non-zero value), and covariances that are never zero.

`update` runs once per encoder sample (50 Hz live, ~17k samples per replay of a 5-minute drive, three times over),
so it is written in scalar Python: the 3x3 pose covariance is kept as a symmetric 9-tuple and propagated with the
products of F P F^T + G Q G^T written out, and the parameters are unpacked once per WheelOdometry.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

from roverd.core.kinematics import DriveGeometry, sinc_half

Mat3 = tuple[float, float, float, float, float, float, float, float, float]

_WRAP = 1 << 32
_HALF = 1 << 31
_PI = math.pi
_TAU = 2.0 * math.pi  # the same double kinematics.wrap_angle uses, so yaw wraps bit-for-bit alike
_WINDOW_SLACK_S = 1e-9


# The Arduino link's events after which the firmware's counts may restart near zero (a new session, a firmware
# reset, a lost link): the next sample starts a new count baseline (WheelOdometry.rebase).
REBASE_EVENTS: frozenset[str] = frozenset({"hello", "reset", "disconnected"})


def starts_new_baseline(event: str) -> bool:
    """True if an `arduino/status` event means the next encoder counts start a new baseline."""
    return event in REBASE_EVENTS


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


class OdometryResult(NamedTuple):
    """One odometry update; fields match messages.WheelOdom, plus the unwrapped tick totals for calibration.

    A NamedTuple: built once per encoder sample, and a tuple is built in one step where a frozen dataclass
    sets each field through object.__setattr__.
    """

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


def _diag3(var: float) -> Mat3:
    return (var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var)


class WheelOdometry:
    """Integrates (t, left, right) int32 encoder counts into a pose and a twist with covariance."""

    def __init__(self, params: OdometryParams | None = None) -> None:
        self.params = params if params is not None else OdometryParams()
        self._last_t: float | None = None
        self._last_left = 0  # raw counts of the last sample
        self._last_right = 0
        self._rebase_pending = False
        self._left_total = 0
        self._right_total = 0
        self._x = 0.0
        self._y = 0.0
        self._yaw = 0.0
        self._cov: Mat3 = _diag3(self._initial_pose_var)  # symmetric, row-major
        # (t, left m, right m) over the velocity window plus the one sample just before it.
        self._history: deque[tuple[float, float, float]] = deque()

    @property
    def params(self) -> OdometryParams:
        """The calibration and noise model in use."""
        return self._params

    @params.setter
    def params(self, params: OdometryParams) -> None:
        # Unpacked once here rather than through attribute chains on every sample (the geometry's
        # effective_track_m is a property). The values are the same doubles the formulas used before.
        self._params = params
        self._tpm_left = params.left_ticks_per_m
        self._tpm_right = params.right_ticks_per_m
        self._track_m = params.geometry.effective_track_m
        self._inv_track = 1.0 / self._track_m
        self._window_s = params.velocity_window_s
        self._var_vx_floor = params.var_vx_floor
        self._var_vx_per_mps = params.var_vx_per_mps
        self._var_vyaw_floor = params.var_vyaw_floor
        self._var_vyaw_per_rps = params.var_vyaw_per_rps
        self._var_wheel_per_m = params.var_wheel_per_m
        self._initial_pose_var = float(params.initial_pose_var)
        self._max_ticks_per_s = params.max_ticks_per_s
        self._jump_slack_ticks = params.jump_slack_ticks

    def reset_pose(self, x_m: float = 0.0, y_m: float = 0.0, yaw_rad: float = 0.0) -> None:
        """Set the dead-reckoned pose (m, m, rad) and restart its covariance; counts and velocity are kept."""
        self._x, self._y, self._yaw = x_m, y_m, yaw_rad
        self._cov = _diag3(self._initial_pose_var)

    def rebase(self) -> None:
        """Declare a firmware reset: the next counts start a new baseline near zero, with no pose jump."""
        self._rebase_pending = True

    def update(self, t: float, left_ticks: int, right_ticks: int) -> OdometryResult:
        """Feed cumulative int32 counts at time t (s); returns the pose and the twist at t."""
        rebased = False
        t0 = self._last_t
        if t0 is None:
            dl = dr = 0
        else:
            if t < t0:
                raise ValueError(f"time went backwards: {t} < {t0}")
            if self._rebase_pending:
                dl, dr = self._rebase_delta(left_ticks, right_ticks, may_continue=True)
                rebased = True
            else:
                dl = (left_ticks - self._last_left + _HALF) % _WRAP - _HALF
                dr = (right_ticks - self._last_right + _HALF) % _WRAP - _HALF
                limit = self._max_ticks_per_s * (t - t0) + self._jump_slack_ticks
                if abs(dl) > limit or abs(dr) > limit:
                    # Faster than the motors can turn: the firmware reset and we missed the event.
                    dl, dr = self._rebase_delta(left_ticks, right_ticks, may_continue=False)
                    rebased = True
        self._rebase_pending = False
        self._last_t = t
        self._last_left = left_ticks
        self._last_right = right_ticks
        left_total = self._left_total + dl
        right_total = self._right_total + dr
        self._left_total = left_total
        self._right_total = right_total
        tpm_left = self._tpm_left
        tpm_right = self._tpm_right
        b = self._track_m

        yaw = self._yaw
        if dl or dr:
            left_m = dl / tpm_left
            right_m = dr / tpm_right
            # kinematics.wheel_distances_to_delta and integrate_pose, inlined; cos/sin of the mid-arc heading
            # are shared by the pose and the covariance.
            ds = 0.5 * (left_m + right_m)
            dyaw = (right_m - left_m) / b
            heading = yaw + 0.5 * dyaw
            c = math.cos(heading)
            s = math.sin(heading)
            self._cov = propagate_pose_cov(self._cov, left_m, right_m, ds, c, s, self._inv_track,
                                           self._var_wheel_per_m)
            chord = ds * sinc_half(dyaw)
            self._x += chord * c
            self._y += chord * s
            yaw += dyaw
        # (Standing still leaves x, y and the covariance exactly as they were: all increments are zero.)
        yaw = (yaw + _PI) % _TAU - _PI
        self._yaw = yaw

        # Velocity over the window: keep exactly one sample at or before t - window, the reference the
        # distance is taken from. (1e-9 s of slack so that float sums of the sample period do not lengthen
        # the window by a sample; pid.ReferenceModel models the same window the same way.)
        left_pos_m = left_total / tpm_left
        right_pos_m = right_total / tpm_right
        hist = self._history
        hist.append((t, left_pos_m, right_pos_m))
        cutoff = t - self._window_s + _WINDOW_SLACK_S
        while len(hist) >= 2 and hist[1][0] <= cutoff:
            hist.popleft()
        t_ref, l_ref, r_ref = hist[0]
        span = t - t_ref
        if span <= 0.0:
            left_mps = right_mps = 0.0
        else:
            # Distance over the time since the reference: when the ticks stop, the reference catches up
            # within one window and the speed falls to exactly zero, whichever way the wheel was turning.
            left_mps = (left_pos_m - l_ref) / span
            right_mps = (right_pos_m - r_ref) / span
        vx = 0.5 * (left_mps + right_mps)
        vyaw = (right_mps - left_mps) / b

        return OdometryResult(t, self._x, self._y, yaw, vx, vyaw,
                              self._var_vx_floor + self._var_vx_per_mps * abs(vx),
                              self._var_vyaw_floor + self._var_vyaw_per_rps * abs(vyaw),
                              left_mps, right_mps, self._cov, left_total, right_total, rebased)

    def _rebase_delta(self, left_ticks: int, right_ticks: int, may_continue: bool) -> tuple[int, int]:
        # A reset firmware counts up from zero (small counts are ticks since the reset); a board that kept
        # running through a reconnect continues from the last counts (may_continue: not when the counts just
        # jumped faster than the motors turn). Across a lost link the rover hardly moves (the firmware's
        # watchdog stops the motors), so the reading that means less motion is believed: taking continued
        # counts as ticks since a reset would add the whole count as one jump. Beyond rebase_max_ticks either
        # way, the counts become the new baseline and move nothing.
        m = self._params.rebase_max_ticks
        since = max(abs(left_ticks), abs(right_ticks))
        cont_l = (left_ticks - self._last_left + _HALF) % _WRAP - _HALF
        cont_r = (right_ticks - self._last_right + _HALF) % _WRAP - _HALF
        cont = max(abs(cont_l), abs(cont_r))
        if may_continue and cont < since and cont <= m:
            return cont_l, cont_r
        if since <= m:
            return left_ticks, right_ticks
        return 0, 0


def propagate_pose_cov(cov: Mat3, left_m: float, right_m: float, ds_m: float, c: float, s: float,
                       inv_track_per_m: float, var_wheel_per_m: float) -> Mat3:
    """Symmetric pose covariance (m^2, m rad, rad^2) after a step: wheels roll left_m, right_m, the arc ds_m."""
    # P' = F P F^T + G Q G^T with F = d pose'/d pose and G = d pose'/d (ds, dyaw) (midpoint arc model),
    # c, s = cos, sin of the mid-arc heading, b the effective track and k the wheel variance per metre:
    #   F = [[1, 0, -ds s], [0, 1, ds c], [0, 0, 1]]      G = [[c, -ds s / 2], [s, ds c / 2], [0, 1]]
    # and Q = A diag(k |dl|, k |dr|) A^T for (ds, dyaw) = A (dl, dr), A = [[1/2, 1/2], [-1/b, 1/b]].
    # The products are written out on the 6 distinct entries, in the order a matrix product sums them;
    # tests/test_odometry_fast.py checks them against the matrix formula.
    p00, p01, p02, _, p11, p12, _, _, p22 = cov
    q_left = var_wheel_per_m * abs(left_m)
    q_right = var_wheel_per_m * abs(right_m)
    q00 = 0.25 * (q_left + q_right)
    q01 = 0.5 * (q_right * inv_track_per_m - q_left * inv_track_per_m)
    q11 = (q_left * inv_track_per_m) * inv_track_per_m + (q_right * inv_track_per_m) * inv_track_per_m
    # F P F^T: F is the identity plus the yaw column (f02, f12)
    f02 = -ds_m * s
    f12 = ds_m * c
    fp02 = p02 + f02 * p22
    fp12 = p12 + f12 * p22
    # G Q G^T
    g01 = -0.5 * ds_m * s
    g11 = 0.5 * ds_m * c
    gq00 = c * q00 + g01 * q01
    gq01 = c * q01 + g01 * q11
    gq10 = s * q00 + g11 * q01
    gq11 = s * q01 + g11 * q11
    n00 = (p00 + f02 * p02) + fp02 * f02 + (gq00 * c + gq01 * g01)
    n01 = (p01 + f02 * p12) + fp02 * f12 + (gq00 * s + gq01 * g11)
    n02 = fp02 + gq01
    n11 = (p11 + f12 * p12) + fp12 * f12 + (gq10 * s + gq11 * g11)
    n12 = fp12 + gq11
    n22 = p22 + q11
    return (n00, n01, n02, n01, n11, n12, n02, n12, n22)
