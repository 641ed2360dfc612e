"""The scalar odometry update against the matrix formulas it replaced: covariance, pose, velocity, messages."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st

from roverd.core.kinematics import DriveGeometry, integrate_pose, wheel_distances_to_delta, wrap_angle
from roverd.core.odometry import Mat3, OdometryParams, OdometryResult, WheelOdometry, propagate_pose_cov
from roverd.messages import WheelOdom
from roverd.nodes import odometry as node

GEOM = DriveGeometry(track_m=0.25, skid_multiplier=1.6)
PARAMS = OdometryParams(geometry=GEOM)
DT = 0.02
# Rounding differs from the matrix products by a few ulps per step; 1e-12 of the entry's natural scale
# sqrt(P_ii P_jj) (an off-diagonal can cancel to near zero, so plain elementwise relative error is meaningless).
REL = 1e-12


def reference_cov(
    cov: npt.NDArray[np.float64], left_m: float, right_m: float, yaw_rad: float, track_m: float, k: float
) -> npt.NDArray[np.float64]:
    """P' = F P F^T + G A Q A^T G^T with numpy, the formula odometry.py used before it was written out."""
    ds, dyaw = 0.5 * (left_m + right_m), (right_m - left_m) / track_m
    heading = yaw_rad + 0.5 * dyaw
    c, s = math.cos(heading), math.sin(heading)
    f = np.array([[1.0, 0.0, -ds * s], [0.0, 1.0, ds * c], [0.0, 0.0, 1.0]])
    g = np.array([[c, -0.5 * ds * s], [s, 0.5 * ds * c], [0.0, 1.0]])
    a = np.array([[0.5, 0.5], [-1.0 / track_m, 1.0 / track_m]])
    q = a @ np.diag([k * abs(left_m), k * abs(right_m)]) @ a.T
    out: npt.NDArray[np.float64] = f @ cov @ f.T + g @ q @ g.T
    return out


def assert_cov_close(got: Mat3, want: npt.NDArray[np.float64], rel: float = REL) -> None:
    g = np.array(got).reshape(3, 3)
    assert np.array_equal(g, g.T), "pose_cov must be exactly symmetric"
    scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))
    err = np.abs(g - want) / scale
    assert err.max() <= rel, f"max scaled error {err.max():.3g}"


@st.composite
def spd3(draw: st.DrawFn) -> npt.NDArray[np.float64]:
    """A random symmetric positive-definite 3x3 covariance spanning several decades."""
    vals = draw(st.lists(st.floats(-3.0, 3.0), min_size=9, max_size=9))
    scale = 10.0 ** draw(st.floats(-7.0, 2.0))
    m = np.array(vals).reshape(3, 3)
    p: npt.NDArray[np.float64] = scale * (m @ m.T + 1e-3 * np.eye(3))
    return 0.5 * (p + p.T)


@given(
    spd3(),
    st.floats(-0.05, 0.05),
    st.floats(-0.05, 0.05),
    st.floats(-math.pi, math.pi),
    st.floats(0.1, 1.0),
    st.floats(1e-6, 1e-1),
)
def test_propagate_pose_cov_equals_matrix_formula(
    cov: npt.NDArray[np.float64], left_m: float, right_m: float, yaw_rad: float, track_m: float, k: float
) -> None:
    ds, dyaw = 0.5 * (left_m + right_m), (right_m - left_m) / track_m
    heading = yaw_rad + 0.5 * dyaw
    got = propagate_pose_cov(tuple(float(x) for x in cov.reshape(9)),  # type: ignore[arg-type]
                             left_m, right_m, ds, math.cos(heading), math.sin(heading), 1.0 / track_m, k)
    assert_cov_close(got, reference_cov(cov, left_m, right_m, yaw_rad, track_m, k))


def wheel_counts(duration_s: float, tpm: float = 527.4) -> list[tuple[float, int, int]]:
    """(t, left, right) counts of a drive: straight, arcs both ways, a spin, reversing and stops, at 50 Hz."""
    out, dl, dr = [], 0.0, 0.0
    for k in range(round(duration_s / DT) + 1):
        t = k * DT
        phase = int(t // 5.0) % 6
        lv, rv = [(0.5, 0.5), (0.4, 0.6), (0.0, 0.0), (0.3, -0.3), (-0.4, -0.2), (0.7, 0.35)][phase]
        dl += lv * DT
        dr += rv * DT
        out.append((t, math.floor(dl * tpm), math.floor(dr * tpm)))
    return out


class Reference:
    """The pre-optimisation update written with kinematics' functions and numpy, for the pose and velocity."""

    def __init__(self, p: OdometryParams) -> None:
        self.p = p
        self.x = self.y = self.yaw = 0.0
        self.cov = np.eye(3) * p.initial_pose_var
        self.last: tuple[int, int] | None = None
        self.lt = self.rt = 0
        self.hist: deque[tuple[float, float, float]] = deque()

    def update(self, t: float, cl: int, cr: int) -> tuple[float, float, float, float, float]:
        p = self.p
        dl, dr = (0, 0) if self.last is None else (cl - self.last[0], cr - self.last[1])
        self.last = (cl, cr)
        self.lt += dl
        self.rt += dr
        lm, rm = dl / p.left_ticks_per_m, dr / p.right_ticks_per_m
        ds, dyaw = wheel_distances_to_delta(lm, rm, p.geometry)
        self.cov = reference_cov(self.cov, lm, rm, self.yaw, p.geometry.effective_track_m, p.var_wheel_per_m)
        self.x, self.y, self.yaw = integrate_pose(self.x, self.y, self.yaw, ds, dyaw)
        lpos, rpos = self.lt / p.left_ticks_per_m, self.rt / p.right_ticks_per_m
        self.hist.append((t, lpos, rpos))
        while len(self.hist) >= 2 and self.hist[1][0] <= t - p.velocity_window_s + 1e-9:
            self.hist.popleft()
        t0, l0, r0 = self.hist[0]
        lv, rv = ((lpos - l0) / (t - t0), (rpos - r0) / (t - t0)) if t > t0 else (0.0, 0.0)
        return self.x, self.y, self.yaw, lv, rv


def test_long_drive_matches_reference() -> None:
    # The replay's 333 s drive length: pose and wheel speeds identical to the bit, covariance within REL
    # (the per-step differences do not grow into anything a user would see).
    odom, ref = WheelOdometry(PARAMS), Reference(PARAMS)
    for t, cl, cr in wheel_counts(333.0):
        r = odom.update(t, cl, cr)
        x, y, yaw, lv, rv = ref.update(t, cl, cr)
        assert (r.x_m, r.y_m, r.yaw_rad, r.left_mps, r.right_mps) == (x, y, yaw, lv, rv)
        assert r.vx_mps == 0.5 * (lv + rv)
        assert r.vyaw_rps == (rv - lv) / GEOM.effective_track_m
    assert_cov_close(r.pose_cov, ref.cov)
    # it drove tens of metres, with turns both ways
    assert r.left_ticks_total > 20_000 and abs(r.left_ticks_total - r.right_ticks_total) > 5_000
    assert ref.cov[0, 0] > 100 * PARAMS.initial_pose_var


def test_standing_still_keeps_covariance_and_wraps_yaw_like_kinematics() -> None:
    odom = WheelOdometry(PARAMS)
    odom.update(0.0, 0, 0)
    moved = odom.update(DT, 40, 90)
    odom.reset_pose(1.0, 2.0, math.pi - 1e-12)
    still = [odom.update(DT * (k + 2), 40, 90) for k in range(10)]
    assert all(r.pose_cov == still[0].pose_cov == (PARAMS.initial_pose_var, 0.0, 0.0, 0.0, PARAMS.initial_pose_var,
                                                  0.0, 0.0, 0.0, PARAMS.initial_pose_var) for r in still)
    assert moved.pose_cov[0] > PARAMS.initial_pose_var
    assert still[-1].yaw_rad == wrap_angle(wrap_angle(math.pi - 1e-12))
    assert (still[-1].x_m, still[-1].y_m) == (1.0, 2.0)
    assert still[-1].vx_mps == 0.0


def test_result_is_an_immutable_record_equal_to_one_built_by_keyword() -> None:
    odom = WheelOdometry(PARAMS)
    odom.update(0.0, 100, 100)
    r = odom.update(DT, 110, 112)
    built = OdometryResult(**r._asdict())
    assert r == built and hash(r) == hash(built) and repr(r) == repr(built)
    assert r.rebased is False and r.left_ticks_total == 10 and r.right_ticks_total == 12
    assert isinstance(r.pose_cov, tuple) and len(r.pose_cov) == 9
    assert all(type(v) is float for v in r.pose_cov)
    with pytest.raises(AttributeError):
        r.x_m = 1.0  # type: ignore[misc]


def test_integer_initial_variance_still_gives_float_covariance() -> None:
    r = WheelOdometry(dataclasses.replace(PARAMS, initial_pose_var=1)).update(0.0, 0, 0)
    assert r.pose_cov == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    assert all(type(v) is float for v in r.pose_cov)


def test_assigning_params_takes_effect() -> None:
    # The parameters are unpacked once; assigning new ones must still change the next update.
    odom = WheelOdometry(PARAMS)
    odom.update(0.0, 0, 0)
    odom.params = dataclasses.replace(PARAMS, left_ticks_per_m=100.0, right_ticks_per_m=100.0)
    r = odom.update(DT, 50, 50)
    assert r.x_m == pytest.approx(0.5, abs=1e-12)
    assert odom.params.left_ticks_per_m == 100.0


def test_to_message_fills_every_field_in_place() -> None:
    # to_message builds WheelOdom positionally: a field added or reordered there must not shift values, so
    # every field here has a value of its own.
    cov = tuple(float(k) for k in range(20, 29))
    r = OdometryResult(1.0, 2.0, 3.0, 0.4, 5.0, 0.6, 7.0, 8.0, 9.0, 10.0, cov, 11, 12)  # type: ignore[arg-type]
    m = node.to_message(r)
    want = WheelOdom(t=r.t, x_m=r.x_m, y_m=r.y_m, yaw_rad=r.yaw_rad, vx_mps=r.vx_mps, vyaw_rps=r.vyaw_rps,
                     var_vx=r.var_vx, var_vyaw=r.var_vyaw, left_mps=r.left_mps, right_mps=r.right_mps,
                     pose_cov=r.pose_cov)
    assert type(m) is WheelOdom
    assert m == want and hash(m) == hash(want) and repr(m) == repr(want)
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.t = 0.0  # type: ignore[misc]
