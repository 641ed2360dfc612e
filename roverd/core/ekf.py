"""15-state EKF with robot_localization's omnidirectional 3D motion model; time is always an argument.

State: pose (x, y, z, roll, pitch, yaw) in the world frame (odom or map, ENU), velocities and linear
accelerations in the body frame (base_link, REP-103). Semantics follow robot_localization's ekf.cpp and
filter_base.cpp: analytic transfer-function Jacobian, process noise scaled by dt, optional dynamic process
noise, a 15-entry update vector per measurement, NaN/inf exclusion, variance floor, Joseph-form update,
innovation angle wrapping, Mahalanobis gating and `two_d_mode`. Differences are listed in docs/fusion.md.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

# Re-exported: the filter's callers name these from here; measurement.py takes them from the leaf directly.
from roverd.core.chi2 import chi2_ppf
from roverd.core.filter_common import STATE_SIZE as STATE_SIZE
from roverd.core.filter_common import FloatArray as FloatArray
from roverd.core.filter_common import Gate as Gate
from roverd.core.filter_common import StateMember as StateMember
from roverd.core.kernel_cache import ACCEPTED, GATED, REPAIR

if TYPE_CHECKING:
    from types import ModuleType

    from roverd.core.measurement import Measurement

ANGLE_INDICES = (StateMember.ROLL, StateMember.PITCH, StateMember.YAW)
# Variables robot_localization pins to zero in two_d_mode (its forceTwoD), and the variance it gives them.
TWO_D_FORCED = (
    StateMember.Z,
    StateMember.ROLL,
    StateMember.PITCH,
    StateMember.VZ,
    StateMember.VROLL,
    StateMember.VPITCH,
    StateMember.AZ,
)
TWO_D_FORCED_VARIANCE = 1e-6
_FORCED_MASK = np.zeros(STATE_SIZE, dtype=bool)
_FORCED_MASK[list(TWO_D_FORCED)] = True
_EYE = np.eye(STATE_SIZE)
_TWO_PI = 2.0 * math.pi
_IS_ANGLE = np.zeros(STATE_SIZE, dtype=bool)
_IS_ANGLE[3:6] = True

# robot_localization's default process_noise_covariance diagonal (filter_base.cpp reset()), per second.
RL_DEFAULT_PROCESS_NOISE: tuple[float, ...] = (
    0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015,
)
RL_DEFAULT_INITIAL_COVARIANCE: tuple[float, ...] = (1e-9,) * STATE_SIZE


@lru_cache(maxsize=1024)
def chi2_threshold(probability: float, dim: int) -> float:
    """Squared-Mahalanobis gate for a probability in (0, 1] and a measurement dimension (inf = no gate)."""
    if dim <= 0 or probability >= 1.0:
        return math.inf
    if not probability > 0.0:
        raise ValueError(f"gate probability must be in (0, 1], got {probability}")
    # equal to scipy.stats.chi2.ppf to ~1e-14 without importing scipy (~25 MB resident the daemon has no use for)
    return chi2_ppf(probability, dim)


def gate_threshold_sq(gate: Gate, threshold: float, dim: int) -> float:
    """Squared-Mahalanobis distance at or above which a measurement of `dim` values is rejected."""
    if gate is Gate.SIGMA:
        return threshold * threshold
    return chi2_threshold(threshold, dim)


_EYES = [np.eye(n) for n in range(STATE_SIZE + 1)]


MAX_VARIANCE = 1e12  # any state's variance (m^2, rad^2, ...): far above anything physical, far below overflow


def ensure_psd(p: FloatArray, floor: float, floor_eye: FloatArray | None = None) -> FloatArray:
    """P itself when positive semi-definite (to the variance floor); else P with negative eigenvalues cut to 0.

    floor_eye: the identity times floor, if the caller keeps one (one array operation less per call).

    The Joseph form keeps P PSD in exact arithmetic, but with a condition number near 1e15 (huge unobserved
    variances next to measured ones at the floor) rounding can leave an eigenvalue below zero. A Cholesky
    factorisation (a few microseconds at 15x15) detects it; the eigen-repair then runs only in that case.
    """
    # numpy's cholesky (~20 us here, ~8x scipy's raw LAPACK call) keeps scipy.linalg (~20 MB resident) out of
    # the live daemon; replay and headless runs take the compiled paths, which factor in numba.
    try:
        np.linalg.cholesky(p + (_EYES[p.shape[0]] * floor if floor_eye is None else floor_eye))
        return p
    except np.linalg.LinAlgError:
        pass
    w, v = np.linalg.eigh(p)
    repaired: FloatArray = (v * np.maximum(w, 0.0)) @ v.T
    return 0.5 * (repaired + repaired.T)


def cap_variances(p: FloatArray, cap: float = MAX_VARIANCE) -> FloatArray:
    """P with every variance at most cap: P <- S P S, S = diag(min(1, sqrt(cap / P_ii))).

    A congruence keeps P symmetric positive semi-definite and its correlations unchanged. Nothing a rover
    measures has a variance near 1e12, but an unobserved state pushed through a near-singular Jacobian grows
    geometrically until P overflows to inf and NaN; capped, the filter stays finite and recovers as soon as
    the state is measured again. One comparison per predict when nothing is capped.
    """
    d = p.diagonal()  # the same view as np.diagonal(p), without its array-function dispatch (every predict)
    if d.max() <= cap:
        return p
    s = np.sqrt(np.minimum(1.0, cap / np.maximum(d, cap * 1e-300)))
    capped: FloatArray = p * s[:, None] * s[None, :]
    return 0.5 * (capped + capped.T)  # (p_ij s_i) s_j and (p_ji s_j) s_i round differently


def inv_spd(s: FloatArray) -> FloatArray:
    """Inverse of a symmetric positive-definite innovation covariance.

    Most measurements have 1-3 values (a speed, a yaw rate, a position): those are inverted in closed form
    (the adjugate over the determinant of the symmetric matrix), since numpy's inv costs ~4x more in call
    overhead at these sizes; larger ones go through numpy's LU.
    """
    n = s.shape[0]
    if n == 1:
        return np.array([[1.0 / s[0, 0]]])
    # the entries as Python floats: the same IEEE double arithmetic as numpy's scalars, a tenth of the cost
    if n == 2:
        (a, b01), (b10, d) = s.tolist()
        b = 0.5 * (b01 + b10)
        det = a * d - b * b
        if det > 0.0:
            inv2: FloatArray = np.array([[d, -b], [-b, a]]) / det
            return inv2
    elif n == 3:
        (a, s01, s02), (s10, d, s12), (s20, s21, f) = s.tolist()
        b, c, e = 0.5 * (s01 + s10), 0.5 * (s02 + s20), 0.5 * (s12 + s21)
        c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
        det = a * c00 + b * c01 + c * c02
        if det > 0.0:
            inv3: FloatArray = np.array([[c00, c01, c02],
                                         [c01, a * f - c * c, b * c - a * e],
                                         [c02, b * c - a * e, a * d - b * b]]) / det
            return inv3
    return np.asarray(np.linalg.inv(s), dtype=np.float64)


def measured_covariance(r: FloatArray, idx: NDArray[np.intp], variance_floor: float) -> FloatArray:
    """R restricted to idx: non-finite entries 0, variances made positive (|v|) and raised to the floor."""
    r_s = r.take(idx, 0).take(idx, 1)
    if not np.isfinite(r_s).all():
        r_s = np.where(np.isfinite(r_s), r_s, 0.0)
    # negative variances: take the absolute value; tiny ones: the floor (ekf.cpp)
    r_s.flat[:: idx.size + 1] = np.maximum(np.abs(r_s.diagonal()), variance_floor)
    return r_s


def wrap_angle(angle_rad: float) -> float:
    """Angle wrapped to [-pi, pi) in radians."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _square(values: Sequence[float], name: str) -> FloatArray:
    """A 15-entry diagonal or 225-entry row-major sequence as a symmetric 15x15 matrix."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == STATE_SIZE:
        mat = np.diag(arr)
    elif arr.size == STATE_SIZE * STATE_SIZE:
        mat = arr.reshape(STATE_SIZE, STATE_SIZE).copy()
    else:
        raise ValueError(f"{name} needs 15 (diagonal) or 225 (15x15 row-major) values, got {arr.size}")
    if not np.all(np.isfinite(mat)):
        raise ValueError(f"{name} has non-finite values")
    if not np.allclose(mat, mat.T, rtol=0.0, atol=1e-12):
        raise ValueError(f"{name} is not symmetric")
    if np.min(np.linalg.eigvalsh(mat)) < -1e-12:
        raise ValueError(f"{name} is not positive semi-definite")
    return mat


@dataclass(frozen=True)
class EkfParams:
    """Filter parameters; covariances are a 15-value diagonal or 225 values row-major (SI units, rad)."""

    process_noise_covariance: tuple[float, ...] = RL_DEFAULT_PROCESS_NOISE  # per second of prediction
    initial_estimate_covariance: tuple[float, ...] = RL_DEFAULT_INITIAL_COVARIANCE
    initial_state: tuple[float, ...] | None = None
    dynamic_process_noise_covariance: bool = False
    two_d_mode: bool = False
    variance_floor: float = 1e-9  # measurement variances below this are raised to it (robot_localization: 1e-9)

    def __post_init__(self) -> None:
        _square(self.process_noise_covariance, "process_noise_covariance")
        _square(self.initial_estimate_covariance, "initial_estimate_covariance")
        if self.initial_state is not None and len(self.initial_state) != STATE_SIZE:
            raise ValueError(f"initial_state needs 15 values, got {len(self.initial_state)}")
        if not self.variance_floor > 0.0:
            raise ValueError("variance_floor must be > 0")

    def process_noise_matrix(self) -> FloatArray:
        """Process noise covariance Q as a 15x15 matrix (per second)."""
        return _square(self.process_noise_covariance, "process_noise_covariance")

    def initial_covariance_matrix(self) -> FloatArray:
        """Initial estimate error covariance P0 as a 15x15 matrix."""
        return _square(self.initial_estimate_covariance, "initial_estimate_covariance")

    def initial_state_vector(self) -> FloatArray:
        """Initial state as a 15-vector (zeros when not configured)."""
        if self.initial_state is None:
            return np.zeros(STATE_SIZE)
        return np.asarray(self.initial_state, dtype=np.float64).copy()


class EkfSnapshot(NamedTuple):
    """Everything needed to rewind a filter: state, covariance, last time (s), initialized flag.

    A named tuple, not a dataclass: FusionHistory takes one per fused measurement, and a tuple is built in a
    third of the time.
    """

    state: FloatArray
    covariance: FloatArray
    t: float | None
    initialized: bool


# Plain ints for the state members: the Jacobian below is written entry by entry, as robot_localization's
# ekf.cpp writes transferFunction_(StateMemberX, StateMemberVx), and IntEnum indexing costs 3x more.
X, Y, Z = int(StateMember.X), int(StateMember.Y), int(StateMember.Z)
ROLL, PITCH, YAW = int(StateMember.ROLL), int(StateMember.PITCH), int(StateMember.YAW)
VX, VY, VZ = int(StateMember.VX), int(StateMember.VY), int(StateMember.VZ)
VROLL, VPITCH, VYAW = int(StateMember.VROLL), int(StateMember.VPITCH), int(StateMember.VYAW)
AX, AY, AZ = int(StateMember.AX), int(StateMember.AY), int(StateMember.AZ)

MIN_COS_PITCH = 0.01  # |sec(pitch)| <= 100 in the motion model and its Jacobian


def motion_model(x: FloatArray, dt: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One omnidirectional-model step of dt seconds: (transfer function F, its Jacobian J, F @ x unwrapped).

    core/ekf_jit.py compiles the same entries (tests/test_ekf_jit.py holds the two equal).
    """
    roll, pitch, yaw = float(x[ROLL]), float(x[PITCH]), float(x[YAW])
    vx, vy, vz = float(x[VX]), float(x[VY]), float(x[VZ])
    vpitch, vyaw = float(x[VPITCH]), float(x[VYAW])
    ax, ay, az = float(x[AX]), float(x[AY]), float(x[AZ])
    sp, cp = math.sin(pitch), math.cos(pitch)
    # The Euler-rate terms carry 1 / cos(pitch), which is infinite at +-90 deg (gimbal lock): one step
    # there multiplied P by 1e10 and overflowed it (tests/test_ekf.py, seed 933). Bounding the secant only
    # changes anything within 0.6 deg of the singularity, where a ground vehicle never is.
    cpi = 1.0 / math.copysign(max(abs(cp), MIN_COS_PITCH), cp)
    tp = sp * cpi
    sr, cr = math.sin(roll), math.cos(roll)
    sy, cy = math.sin(yaw), math.cos(yaw)
    h = 0.5 * dt * dt

    # Body-frame velocity to world-frame position: R(roll, pitch, yaw) = Rz Ry Rx.
    r00, r01, r02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    r10, r11, r12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    r20, r21, r22 = -sp, cp * sr, cp * cr
    f = _EYE.copy()
    # position += R v dt + R a dt^2 / 2
    f[X, VX], f[X, VY], f[X, VZ] = r00 * dt, r01 * dt, r02 * dt
    f[Y, VX], f[Y, VY], f[Y, VZ] = r10 * dt, r11 * dt, r12 * dt
    f[Z, VX], f[Z, VY], f[Z, VZ] = r20 * dt, r21 * dt, r22 * dt
    f[X, AX], f[X, AY], f[X, AZ] = r00 * h, r01 * h, r02 * h
    f[Y, AX], f[Y, AY], f[Y, AZ] = r10 * h, r11 * h, r12 * h
    f[Z, AX], f[Z, AY], f[Z, AZ] = r20 * h, r21 * h, r22 * h
    # Euler angles += E(roll, pitch) w dt: body rates to Euler-angle rates
    f[ROLL, VROLL], f[ROLL, VPITCH], f[ROLL, VYAW] = dt, sr * tp * dt, cr * tp * dt
    f[PITCH, VPITCH], f[PITCH, VYAW] = cr * dt, -sr * dt
    f[YAW, VPITCH], f[YAW, VYAW] = sr * cpi * dt, cr * cpi * dt
    # v += a dt
    f[VX, AX], f[VY, AY], f[VZ, AZ] = dt, dt, dt

    # J = d(F(x) x)/dx: F plus the derivatives of the angle-dependent terms (analytic, as ekf.cpp).
    dx0, dx1, dx2 = -cy * sp, cy * cp * sr, cy * cp * cr  # d(row X of R)/dpitch
    dy0, dy1, dy2 = -sy * sp, sy * cp * sr, sy * cp * cr  # d(row Y of R)/dpitch
    dz0, dz1, dz2 = -cp, -sp * sr, -sp * cr  # d(row Z of R)/dpitch
    j = f.copy()
    # d/droll of the position rows: d(column VY of R)/droll = column VZ, d(column VZ)/droll = -column VY
    j[X, ROLL] = (r02 * vy - r01 * vz) * dt + (r02 * ay - r01 * az) * h
    j[Y, ROLL] = (r12 * vy - r11 * vz) * dt + (r12 * ay - r11 * az) * h
    j[Z, ROLL] = (r22 * vy - r21 * vz) * dt + (r22 * ay - r21 * az) * h
    # d/dpitch of the position rows
    j[X, PITCH] = (dx0 * vx + dx1 * vy + dx2 * vz) * dt + (dx0 * ax + dx1 * ay + dx2 * az) * h
    j[Y, PITCH] = (dy0 * vx + dy1 * vy + dy2 * vz) * dt + (dy0 * ax + dy1 * ay + dy2 * az) * h
    j[Z, PITCH] = (dz0 * vx + dz1 * vy + dz2 * vz) * dt + (dz0 * ax + dz1 * ay + dz2 * az) * h
    # d/dyaw of x and y: d(row X of R)/dyaw = -row Y, d(row Y)/dyaw = row X (z does not depend on yaw)
    j[X, YAW] = -(r10 * vx + r11 * vy + r12 * vz) * dt - (r10 * ax + r11 * ay + r12 * az) * h
    j[Y, YAW] = (r00 * vx + r01 * vy + r02 * vz) * dt + (r00 * ax + r01 * ay + r02 * az) * h
    # Euler-rate rows
    j[ROLL, ROLL] = 1.0 + (cr * tp * vpitch - sr * tp * vyaw) * dt
    j[ROLL, PITCH] = (cpi * cpi * sr * vpitch + cpi * cpi * cr * vyaw) * dt
    j[PITCH, ROLL] = (-sr * vpitch - cr * vyaw) * dt
    j[YAW, ROLL] = (cr * cpi * vpitch - sr * cpi * vyaw) * dt
    # some ekf.cpp versions have "- cr*tp*cpi*vyaw" here; the derivative of cr*vyaw/cos(pitch) is +.
    j[YAW, PITCH] = (sr * tp * cpi * vpitch + cr * tp * cpi * vyaw) * dt
    return f, j, f @ x


# flat indices of the covariance entries a fused-state message carries: xx, xy, yx, yy, yaw-yaw
_PUBLISHED_COV = np.array([0, 1, STATE_SIZE, STATE_SIZE + 1, StateMember.YAW * (STATE_SIZE + 1)])


class Rewindable(ABC):
    """Time, initialization and snapshot/restore of a filter's own (x, P), for FusionHistory; Ekf and Ekf2d."""

    _x: FloatArray
    _p: FloatArray
    _t: float | None
    _initialized: bool

    @property
    def last_time(self) -> float | None:
        """Time (s) the state refers to, or None before the first predict/process."""
        return self._t

    @property
    def initialized(self) -> bool:
        """True once process() has seen a measurement or set_state() was called."""
        return self._initialized

    def snapshot(self) -> EkfSnapshot:
        """State, covariance and time (in the filter's own layout), for rewinding."""
        return EkfSnapshot(self._x.copy(), self._p.copy(), self._t, self._initialized)

    def restore(self, snap: EkfSnapshot) -> None:
        """Return to a snapshot taken from this filter."""
        self._x = snap.state.copy()
        self._p = snap.covariance.copy()
        self._t = snap.t
        self._initialized = snap.initialized

    @property
    @abstractmethod
    def state(self) -> FloatArray:
        """The 15-vector state."""

    @property
    @abstractmethod
    def covariance(self) -> FloatArray:
        """The 15x15 covariance."""

    @abstractmethod
    def predict(self, t: float) -> None:
        """Propagate to absolute time t (s)."""

    def predicted(self, t: float) -> tuple[FloatArray, FloatArray]:
        """(15-state, 15x15 covariance) predicted to t (s), leaving the filter as it is."""
        snap = self.snapshot()
        self.predict(t)
        x, p = self.state, self.covariance
        self.restore(snap)
        return x, p

    def estimate(self, t: float | None) -> tuple[list[float], tuple[float, float, float, float, float]]:
        """What a fused-state message carries: the 15 state values and the covariance's xx, xy, yx, yy and
        yaw-yaw entries, predicted to t (s) without disturbing the filter (None: as it is)."""
        x, p = self.predicted(t) if t is not None else (self.state, self.covariance)
        p00, p01, p10, p11, pyaw = p.take(_PUBLISHED_COV).tolist()
        return x.tolist(), (p00, p01, p10, p11, pyaw)


_MASK_INDICES: dict[tuple[bool, ...], NDArray[np.int64]] = {}


def _mask_indices(mask: tuple[bool, ...]) -> NDArray[np.int64]:
    """The state indices a 15-entry update mask selects (measurements come with a handful of masks)."""
    idx = _MASK_INDICES.get(mask)
    if idx is None:
        idx = _MASK_INDICES[mask] = np.array([i for i, on in enumerate(mask) if on], dtype=np.int64)
    return idx


@lru_cache(maxsize=256)
def _gate_table(gate: Gate, threshold: float) -> FloatArray:
    """Squared-Mahalanobis gate for each measurement dimension 0..15 (the compiled correct picks by size)."""
    return np.array([gate_threshold_sq(gate, threshold, n) if n else math.inf for n in range(STATE_SIZE + 1)])


class Ekf(Rewindable):
    """The 15-state filter: predict(t) to an absolute time, correct(measurement) -> accepted."""

    def __init__(self, params: EkfParams, compiled: bool = False, kernels: ModuleType | None = None) -> None:
        """compiled=True runs compiled kernels where two_d_mode is off: the ahead-of-time module
        (core/kernels_aot.py) when it is built, else numba's (core/ekf_jit.py) where numba is installed; else
        the numpy path (the reference, and the live daemon's).

        kernels: the module of kernels to run (predict, correct and process as ekf_jit's), chosen by the
        caller: the tests hold each equal to the reference.
        """
        if kernels is not None and params.two_d_mode:
            raise ValueError("the compiled 15-state kernels do not cover two_d_mode (Ekf2d's do)")
        self._jit: ModuleType | None = kernels
        if compiled and kernels is None and not params.two_d_mode:
            from roverd.core import kernels_aot

            self._jit = kernels_aot.load("ekf")
            if self._jit is None:
                # ekf_jit is imported only when asked for and not built ahead of time: numba and its kernels hold
                # ~110 MB, which a replay earns back in speed and a live daemon (100 measurements a second) does not.
                from roverd.core import ekf_jit

                self._jit = ekf_jit if ekf_jit.AVAILABLE else None
        self.compiled = self._jit is not None
        self._params = params
        self._q = params.process_noise_matrix()
        self._x = params.initial_state_vector()
        self._p = params.initial_covariance_matrix()
        self._t: float | None = None
        self._initialized = False
        self._eye = np.eye(STATE_SIZE)

    @property
    def params(self) -> EkfParams:
        """The parameters the filter was built with."""
        return self._params

    @property
    def state(self) -> FloatArray:
        """Copy of the 15-vector state (m, rad, m/s, rad/s, m/s^2)."""
        return self._x.copy()

    @property
    def covariance(self) -> FloatArray:
        """Copy of the 15x15 estimate error covariance."""
        return self._p.copy()

    def estimate(self, t: float | None) -> tuple[list[float], tuple[float, float, float, float, float]]:
        """As Rewindable.estimate; compiled, the prediction runs on copies of x and P (no snapshot, no restore)."""
        x, p = self._x, self._p
        if t is not None and self._t is not None and t > self._t:
            if self._jit is not None:
                x, p = x.copy(), p.copy()
                self._jit.predict(x, p, self._q, t - self._t, self._params.dynamic_process_noise_covariance,
                                  MAX_VARIANCE)
            else:
                x, p = self.predicted(t)
        p00, p01, p10, p11, pyaw = p.take(_PUBLISHED_COV).tolist()
        return x.tolist(), (p00, p01, p10, p11, pyaw)

    def set_state(self, state: FloatArray, covariance: FloatArray, t: float) -> None:
        """Overwrite state (15), covariance (15x15) and time t (s); marks the filter initialized."""
        self._x = np.array(state, dtype=np.float64).reshape(STATE_SIZE)
        self._p = np.array(covariance, dtype=np.float64).reshape(STATE_SIZE, STATE_SIZE)
        self._t = float(t)
        self._initialized = True

    def predict(self, t: float) -> None:
        """Propagate state and covariance to absolute time t (s); no-op if t is not after the last time."""
        if self._t is None:
            self._t = t
            return
        dt = t - self._t
        if dt <= 0.0:
            return
        if self._jit is not None:
            self._jit.predict(self._x, self._p, self._q, dt, self._params.dynamic_process_noise_covariance,
                              MAX_VARIANCE)
        else:
            self._predict_dt(dt)
        self._t = t

    def _process_noise(self) -> FloatArray:
        if not self._params.dynamic_process_noise_covariance:
            return self._q
        # filter_base.cpp computeDynamicProcessNoiseCovariance: scale the pose block by |twist|^2.
        q = self._q.copy()
        speed_sq = float(self._x[6:12] @ self._x[6:12])
        q[0:6, 0:6] *= speed_sq
        return q

    def _predict_dt(self, dt: float) -> None:
        q = self._process_noise()
        _, j, x = motion_model(self._x, dt)
        # x = f(x)
        x[3:6] = (x[3:6] + math.pi) % _TWO_PI - math.pi
        self._x = x
        # P = J P J' + Q dt
        p = j @ self._p @ j.T
        p += dt * q
        self._p = cap_variances(0.5 * (p + p.T))  # keep exact symmetry against rounding

    def _effective(self, m: Measurement) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Measurement vector, covariance and mask after two_d_mode forcing (robot_localization forceTwoD)."""
        z = m.vector
        r = m.covariance
        mask = np.array(m.update_mask, dtype=bool)
        if self._params.two_d_mode:
            z = z.copy()
            r = r.copy()
            z[_FORCED_MASK] = 0.0
            # Cross-covariances with the pinned variables are dropped so R stays PSD (forceTwoD keeps them).
            r[_FORCED_MASK, :] = 0.0
            r[:, _FORCED_MASK] = 0.0
            r[_FORCED_MASK, _FORCED_MASK] = TWO_D_FORCED_VARIANCE
            mask |= _FORCED_MASK
        return z, r, mask

    def _valid_indices(self, z: FloatArray, r: FloatArray, mask: NDArray[np.bool_]) -> NDArray[np.intp]:
        # NaN/inf values (or variances) are left out of the update, as in ekf.cpp.
        valid = mask & np.isfinite(z) & np.isfinite(r.diagonal())
        return valid.nonzero()[0]

    def _initialize(self, m: Measurement) -> None:
        """filter_base.cpp processMeasurement's first call: copy the measured values and their covariance."""
        z, r, mask = self._effective(m)
        idx = self._valid_indices(z, r, mask)
        self._x[idx] = z[idx]
        self._p[np.ix_(idx, idx)] = np.nan_to_num(r[np.ix_(idx, idx)])
        for i in ANGLE_INDICES:
            self._x[i] = wrap_angle(self._x[i])
        self._t = m.t
        self._initialized = True

    def process(self, m: Measurement) -> bool:
        """robot_localization's processMeasurement: initialize from the first, else predict to m.t and correct."""
        if not self._initialized:
            self._initialize(m)
            return True
        if self._jit is not None and self._t is not None:
            # predict and correct in one compiled call (the common path: half the call overhead)
            dt = m.t - self._t
            code = self._kernel(self._jit.process, m, (self._q, dt, self._params.dynamic_process_noise_covariance,
                                                      MAX_VARIANCE))
            if dt > 0.0:
                self._t = m.t
            return code if code is not None else self._correct_numpy(m)
        if self._t is None or m.t > self._t:
            self.predict(m.t)
        return self.correct(m)

    def _kernel(self, fn: Any, m: Measurement, predict_args: tuple[Any, ...]) -> bool | None:
        """Run a compiled correct (or process); None when S was singular and the numpy path must decide."""
        idx = _mask_indices(m.update_mask)
        gate = _gate_table(m.gate, m.mahalanobis_threshold)
        floor = self._params.variance_floor
        try:
            code = fn(self._x, self._p, *predict_args, idx, m.vector, m.covariance, floor, gate)
        except TypeError:  # numba takes only writable C-contiguous float64: copy what a caller built otherwise
            code = fn(self._x, self._p, *predict_args, idx, np.array(m.vector, dtype=np.float64),
                      np.array(m.covariance, dtype=np.float64), floor, gate)
        if code == ACCEPTED:
            return True
        if code == GATED:
            return False
        if code == REPAIR:
            self._p = ensure_psd(self._p, self._params.variance_floor)
            return True
        return None  # S was not positive definite: nothing changed; numpy inverts by LU

    def correct(self, m: Measurement) -> bool:
        """Fuse one measurement; True if fused, False if gated out or nothing finite was measured."""
        if self._jit is not None:
            code = self._kernel(self._jit.correct, m, ())
            if code is not None:
                return code
        return self._correct_numpy(m)

    def _correct_numpy(self, m: Measurement) -> bool:
        z, r, mask = self._effective(m)
        idx = self._valid_indices(z, r, mask)
        n = idx.size
        if n == 0:
            return False
        r_s = measured_covariance(r, idx, self._params.variance_floor)
        # innovation z - Hx with H selecting idx, angles wrapped
        y = z.take(idx) - self._x.take(idx)
        ang = _IS_ANGLE.take(idx)
        if ang.any():
            y[ang] = (y[ang] + math.pi) % _TWO_PI - math.pi
        # K = P H' (H P H' + R)^-1
        pht = self._p.take(idx, 1)
        s_inv = inv_spd(pht.take(idx, 0) + r_s)
        # Gate on the squared Mahalanobis distance y' S^-1 y; pinned two_d variables do not count as dimensions.
        d2 = float(y @ s_inv @ y)
        dim = int(np.count_nonzero(~_FORCED_MASK[idx])) if self._params.two_d_mode else n
        if d2 >= gate_threshold_sq(m.gate, m.mahalanobis_threshold, dim):
            return False
        k_gain = pht @ s_inv
        # x = x + K (z - Hx)
        self._x += k_gain @ y
        # Joseph form: P = (I - KH) P (I - KH)' + K R K'
        a = self._eye.copy()
        a[:, idx] -= k_gain
        p = a @ self._p @ a.T
        p += k_gain @ r_s @ k_gain.T
        self._p = ensure_psd(0.5 * (p + p.T), self._params.variance_floor)
        self._x[3:6] = (self._x[3:6] + math.pi) % _TWO_PI - math.pi
        return True
