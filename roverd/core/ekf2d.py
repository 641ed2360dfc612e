"""Fast path for two_d_mode: an 8-state filter (x, y, yaw, vx, vy, vyaw, ax, ay) equal to the 15-state model.

Why it equals Ekf in two_d_mode: with z, roll, pitch, vz, vroll, vpitch and az held at exactly zero, the
15-state Jacobian is block diagonal between those seven and the other eight, every measurement measures the
seven as 0 (innovation 0), so the eight evolve exactly as below. Needs Q and P0 without cross terms between
the two blocks (checked).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from roverd.core import kernels_aot
from roverd.core.ekf import (
    MAX_VARIANCE,
    STATE_SIZE,
    TWO_D_FORCED,
    EkfParams,
    FloatArray,
    Gate,
    Rewindable,
    StateMember,
    cap_variances,
    ensure_psd,
    gate_threshold_sq,
    inv_spd,
    measured_covariance,
    wrap_angle,
)
from roverd.core.identity_cache import IdentityCache
from roverd.core.kernel_cache import ACCEPTED, GATED, REPAIR

if TYPE_CHECKING:
    from types import ModuleType

    from roverd.core.measurement import Measurement

# Full-state index of each 2D state entry.
PLANAR = np.array(
    [StateMember.X, StateMember.Y, StateMember.YAW, StateMember.VX, StateMember.VY, StateMember.VYAW,
     StateMember.AX, StateMember.AY],
    dtype=np.intp,
)
PLANAR_SIZE = 8
_TO_PLANAR = np.full(STATE_SIZE, -1, dtype=np.intp)
_TO_PLANAR[PLANAR] = np.arange(PLANAR_SIZE)
# Index of each planar state entry (the Jacobian below is written entry by entry, as ekf.cpp does)
PX, PY, PYAW, PVX, PVY, PVYAW, PAX, PAY = range(PLANAR_SIZE)
_YAW2 = PYAW
_EYE8 = np.eye(PLANAR_SIZE)
_PLANAR_LIST = [int(i) for i in PLANAR]
_FLAT_PLANAR = (PLANAR[:, None] * STATE_SIZE + PLANAR[None, :]).ravel()  # the 8x8 block inside 15x15
_PUBLISHED_PLANAR = np.array([0, 1, PLANAR_SIZE, PLANAR_SIZE + 1, 2 * (PLANAR_SIZE + 1)])  # xx xy yx yy yaw-yaw


class _Layout(NamedTuple):
    """Where the entries a 15-entry update mask selects are, in the planar state and in a Measurement."""

    keep: NDArray[np.intp]  # planar indices measured
    full: NDArray[np.intp]  # their full-state indices
    variances: NDArray[np.intp]  # flat indices of their variances in a 15x15 covariance
    block: NDArray[np.intp]  # flat indices of their rows' and columns' block in a 15x15 covariance, row-major
    yaw_at: int  # position of the yaw among them, -1 when it is not measured
    h: FloatArray  # the measurement matrix H: row k has a 1 at planar index keep[k]


# Measurements come with a handful of distinct masks; their index arrays are computed once.
_LAYOUTS: dict[tuple[bool, ...], _Layout] = {}


def _layout(mask: tuple[bool, ...]) -> _Layout:
    """The layout of the planar entries a 15-entry mask selects."""
    layout = _LAYOUTS.get(mask)
    if layout is None:
        keep = [k for k, f in enumerate(_PLANAR_LIST) if mask[f]]
        full = [_PLANAR_LIST[k] for k in keep]
        layout = _LAYOUTS[mask] = _Layout(
            np.array(keep, dtype=np.int64), np.array(full, dtype=np.int64),
            np.array([f * (STATE_SIZE + 1) for f in full], dtype=np.intp),
            np.array([i * STATE_SIZE + j for i in full for j in full], dtype=np.intp),
            keep.index(PYAW) if PYAW in keep else -1, _EYE8[keep])
    return layout


class PlanarMeasurement(NamedTuple):
    """The planar part of a Measurement: what a correction reads of it."""

    idx: NDArray[np.intp]  # planar indices measured (NaN/inf values and variances left out)
    z: FloatArray  # their values
    r: FloatArray  # their covariance: non-finite entries 0, variances |v| raised to the variance floor
    yaw_at: int  # position of the yaw in idx, -1 when it is not measured
    h: FloatArray  # the measurement matrix: row k has a 1 at planar index idx[k]
    gate_sq: float  # squared Mahalanobis distance at or above which the measurement is rejected


def planar_measurement(m: Measurement, variance_floor: float, reference: bool = False) -> PlanarMeasurement:
    """The planar part of a measurement, NaN/inf values and variances left out.

    reference: always the general conversion (entry by entry), which the all-finite fast path equals
    (tests/test_ekf.py holds the two equal).
    """
    layout = _layout(m.update_mask)
    idx, fidx = layout.keep, layout.full
    vec = m.vector
    r_full = m.covariance
    zs = vec.take(fidx)
    r_s = r_full.take(layout.block)
    if not reference and math.isfinite(float(zs.sum() + r_s.sum())):
        # every value and every entry of the block is finite (a sum of finite values that overflows lands in
        # the general case below, which gives the same): nothing is left out, nothing zeroed
        n = idx.size
        r_s = r_s.reshape(n, n)
        r_s.flat[:: n + 1] = np.maximum(np.abs(r_s.diagonal()), variance_floor)
        return PlanarMeasurement(idx, zs, r_s, layout.yaw_at, layout.h,
                                 gate_threshold_sq(m.gate, m.mahalanobis_threshold, n))
    if not math.isfinite(float(zs.sum() + r_full.take(layout.variances).sum())):
        # some value or variance is NaN/inf: leave those entries out
        ok = (np.isfinite(zs) & np.isfinite(r_full.take(layout.variances))).nonzero()[0]
        idx, fidx, zs = idx.take(ok), fidx.take(ok), zs.take(ok)
    at = np.flatnonzero(idx == PYAW)
    return PlanarMeasurement(idx, zs, measured_covariance(r_full, fidx, variance_floor),
                             int(at[0]) if at.size else -1, _EYE8[idx],
                             gate_threshold_sq(m.gate, m.mahalanobis_threshold, idx.size))


class PlanarConversions:
    """The planar part of each measurement, made once and shared by every Ekf2d of the process.

    The live node fuses most measurements in two filters (the local and the global configuration share a
    wheel twist, or an IMU sample that does not depend on the filter state), and a rewind runs every
    measurement after a late one through its filter again: each would take the same entries out of the same
    15-vector and 15x15 covariance. A Measurement is frozen and nothing writes its arrays once it is built, so
    its identity stands for its content (`IdentityCache`), and the cached arrays are read-only. A hit comes
    within the history's length (about a second of measurements).
    """

    def __init__(self, size: int = 256) -> None:
        self._cache: IdentityCache[PlanarMeasurement] = IdentityCache(size)

    def get(self, m: Measurement, variance_floor: float) -> PlanarMeasurement:
        """The planar part of m with this variance floor, converted on the first call."""
        planar = self._cache.get(m, variance_floor)
        if planar is not None:
            return planar
        planar = planar_measurement(m, variance_floor)
        planar.z.flags.writeable = False
        planar.r.flags.writeable = False
        planar.h.flags.writeable = False
        self._cache.put(m, variance_floor, planar)
        return planar


CONVERSIONS = PlanarConversions()


@lru_cache(maxsize=256)
def _gate_table(gate: Gate, threshold: float) -> FloatArray:
    """Squared-Mahalanobis gate for each measurement dimension 0..8 (the compiled correct picks by size)."""
    return np.array([gate_threshold_sq(gate, threshold, n) if n else math.inf for n in range(PLANAR_SIZE + 1)])


def _planar_block(mat: FloatArray, name: str) -> FloatArray:
    forced = np.array(TWO_D_FORCED, dtype=np.intp)
    if np.any(mat[np.ix_(PLANAR, forced)] != 0.0):
        raise ValueError(f"{name} has cross terms between planar and pinned variables; use Ekf")
    return mat[np.ix_(PLANAR, PLANAR)].copy()


def planar_motion_model(x: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """One planar step of dt seconds: (Jacobian J, new state unwrapped) for the 8-state vector.

    core/planar_jit.py compiles the same entries (tests/test_planar_jit.py holds the two equal).
    """
    yaw, vx, vy = float(x[PYAW]), float(x[PVX]), float(x[PVY])
    ax, ay = float(x[PAX]), float(x[PAY])
    sy, cy = math.sin(yaw), math.cos(yaw)
    h = 0.5 * dt * dt
    j = _EYE8.copy()
    # position += R(yaw) v dt + R(yaw) a dt^2 / 2; yaw += vyaw dt; v += a dt
    j[PX, PVX], j[PX, PVY], j[PX, PAX], j[PX, PAY] = cy * dt, -sy * dt, cy * h, -sy * h
    j[PY, PVX], j[PY, PVY], j[PY, PAX], j[PY, PAY] = sy * dt, cy * dt, sy * h, cy * h
    j[PYAW, PVYAW] = dt
    j[PVX, PAX], j[PVY, PAY] = dt, dt
    new = j @ x  # the transfer function F x (J equals F but for the yaw column)
    # d/dyaw of the position rows
    j[PX, PYAW] = -(sy * vx + cy * vy) * dt - (sy * ax + cy * ay) * h
    j[PY, PYAW] = (cy * vx - sy * vy) * dt + (cy * ax - sy * ay) * h
    return j, new


class Ekf2d(Rewindable):
    """Same API and results as Ekf(params) with params.two_d_mode, on the eight planar variables only."""

    def __init__(self, params: EkfParams, compiled: bool = False, native: bool = False,
                 kernels: ModuleType | None = None) -> None:
        """compiled=True runs compiled kernels: the ahead-of-time module (core/kernels_aot.py) when it is built,
        else numba's (planar_jit) where numba is installed. native=True runs the ahead-of-time module when it
        is built and never imports numba. Else (and as the fallback) the numpy path, the reference.

        kernels: the module of kernels to run (predict, correct and process as planar_jit's), chosen by the
        caller: the tests hold each equal to the reference.
        """
        if not params.two_d_mode:
            raise ValueError("Ekf2d needs params.two_d_mode = True")
        self._jit: Any = kernels if kernels is not None else kernels_aot.load("planar") if compiled or native else None
        if self._jit is None and compiled:
            # planar_jit is imported only when asked for: numba and its kernels hold ~110 MB, which a replay
            # earns back in speed and a live daemon (100 measurements a second) does not.
            from roverd.core import planar_jit

            self._jit = planar_jit if planar_jit.AVAILABLE else None
        self.compiled = self._jit is not None
        self._params = params
        self._q = _planar_block(params.process_noise_matrix(), "process_noise_covariance")
        self._p = _planar_block(params.initial_covariance_matrix(), "initial_estimate_covariance")
        full = params.initial_state_vector()
        self._x = full[PLANAR].copy()
        self._t: float | None = None
        self._initialized = False
        self._eye = np.eye(PLANAR_SIZE)
        self._floor_eye = self._eye * params.variance_floor  # what ensure_psd adds before its Cholesky check

    @property
    def params(self) -> EkfParams:
        """The parameters the filter was built with."""
        return self._params

    @property
    def state(self) -> FloatArray:
        """15-vector state; the pinned variables are exactly 0."""
        full = np.zeros(STATE_SIZE)
        full.put(PLANAR, self._x)
        return full

    @property
    def covariance(self) -> FloatArray:
        """15x15 covariance; rows and columns of the pinned variables are 0 (Ekf keeps ~1e-6 there)."""
        full = np.zeros((STATE_SIZE, STATE_SIZE))
        full.put(_FLAT_PLANAR, self._p)
        return full

    def estimate(self, t: float | None) -> tuple[list[float], tuple[float, float, float, float, float]]:
        """As Ekf.estimate, from the planar state directly (this runs for every published estimate)."""
        x, p = self._x, self._p
        if t is not None and self._t is not None and t > self._t:
            if self._jit is not None:
                x, p = x.copy(), p.copy()
                self._jit.predict(x, p, self._q, t - self._t, self._params.dynamic_process_noise_covariance,
                                  MAX_VARIANCE)
            else:
                x, p = self._predicted(t - self._t)
        px, py, yaw, vx, vy, vyaw, ax, ay = x.tolist()
        p00, p01, p10, p11, pyaw = p.take(_PUBLISHED_PLANAR).tolist()
        return ([px, py, 0.0, 0.0, 0.0, yaw, vx, vy, 0.0, 0.0, 0.0, vyaw, ax, ay, 0.0],
                (p00, p01, p10, p11, pyaw))

    @property
    def planar_state(self) -> FloatArray:
        """Copy of the 8-vector (x, y, yaw, vx, vy, vyaw, ax, ay)."""
        return self._x.copy()

    def set_state(self, state: FloatArray, covariance: FloatArray, t: float) -> None:
        """Overwrite from a 15-vector, a 15x15 covariance (planar block used) and time t (s)."""
        self._x = np.asarray(state, dtype=np.float64).reshape(STATE_SIZE)[PLANAR].copy()
        cov = np.asarray(covariance, dtype=np.float64).reshape(STATE_SIZE, STATE_SIZE)
        self._p = cov[np.ix_(PLANAR, PLANAR)].copy()
        self._t = float(t)
        self._initialized = True

    def predict(self, t: float) -> None:
        """Propagate to absolute time t (s); no-op if t is not after the last time."""
        if self._t is None:
            self._t = t
            return
        dt = t - self._t
        if dt <= 0.0:
            return
        if self._jit is not None:
            self._jit.predict(self._x, self._p, self._q, dt, self._params.dynamic_process_noise_covariance,
                              MAX_VARIANCE)
            self._t = t
            return
        self._x, self._p = self._predicted(dt)
        self._t = t

    def _predicted(self, dt: float) -> tuple[FloatArray, FloatArray]:
        """(x, P) predicted dt > 0 seconds ahead on the numpy path, the filter left as it is."""
        q = self._q
        if self._params.dynamic_process_noise_covariance:
            # |twist|^2 scales the pose block (x, y, yaw here); the pinned velocities are 0.
            q = q.copy()
            speed_sq = float(self._x[3:6] @ self._x[3:6])
            q[0:3, 0:3] *= speed_sq
        j, x = planar_motion_model(self._x, dt)
        x[_YAW2] = wrap_angle(float(x[_YAW2]))
        # P = J P J' + Q dt
        p = j @ self._p @ j.T
        p += dt * q
        return x, cap_variances(0.5 * (p + p.T))  # keep exact symmetry against rounding; Ekf's variance cap

    def _initialize(self, m: Measurement) -> None:
        idx, z = CONVERSIONS.get(m, self._params.variance_floor)[:2]
        self._x[idx] = z
        # as Ekf: the measured covariance is copied as it is (no floor), NaN entries as 0
        full_idx = PLANAR[idx]
        self._p[np.ix_(idx, idx)] = np.nan_to_num(m.covariance[np.ix_(full_idx, full_idx)])
        self._x[_YAW2] = wrap_angle(float(self._x[_YAW2]))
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
            if code is not None:
                return code
            return self._correct_numpy(m)
        if self._t is None or m.t > self._t:
            self.predict(m.t)
        return self.correct(m)

    def _kernel(self, fn: Any, m: Measurement, predict_args: tuple[Any, ...]) -> bool | None:
        """Run a compiled correct (or process); None when S was singular and the numpy path must decide."""
        layout = _layout(m.update_mask)
        keep, full = layout.keep, layout.full
        gate = _gate_table(m.gate, m.mahalanobis_threshold)
        floor = self._params.variance_floor
        try:
            code = fn(self._x, self._p, *predict_args, keep, full, m.vector, m.covariance, floor, gate)
        except TypeError:  # numba accepts only C-contiguous float64: convert what a caller built otherwise
            code = fn(self._x, self._p, *predict_args, keep, full,
                      np.ascontiguousarray(m.vector, dtype=np.float64),
                      np.ascontiguousarray(m.covariance, dtype=np.float64), floor, gate)
        if code == ACCEPTED:
            return True
        if code == GATED:
            return False
        if code == REPAIR:
            self._p = ensure_psd(self._p, self._params.variance_floor)
            return True
        return None  # S was not positive definite: nothing changed; numpy inverts by LU as Ekf does

    def correct(self, m: Measurement) -> bool:
        """Fuse the planar part of a measurement; True if fused (as Ekf in two_d_mode), False if gated out."""
        if self._jit is not None:
            code = self._kernel(self._jit.correct, m, ())
            if code is not None:
                return code
        return self._correct_numpy(m)

    def _correct_numpy(self, m: Measurement) -> bool:
        planar = CONVERSIONS.get(m, self._params.variance_floor)
        if planar.idx.size == 0:
            # Ekf in two_d_mode still fuses the pinned zeros (which leave the planar block alone): accepted
            return True
        return self._correct_planar(planar)

    def _correct_planar(self, m: PlanarMeasurement) -> bool:
        idx, r_s = m.idx, m.r
        x0, p0 = self._x, self._p
        y = m.z - x0.take(idx)
        if m.yaw_at >= 0:
            y[m.yaw_at] = wrap_angle(float(y[m.yaw_at]))
        # K = P H' (H P H' + R)^-1
        pht = p0.take(idx, 1)
        s_inv = inv_spd(pht.take(idx, 0) + r_s)
        sy = s_inv @ y
        if float(y @ sy) >= m.gate_sq:
            return False
        k_gain = pht @ s_inv
        x = x0 + pht @ sy
        # Joseph form: P = (I - KH) P (I - KH)' + K R K' (as Ekf: the short form can lose definiteness). K H
        # has K's columns at the measured indices and zeros elsewhere, exactly (one product by 1 per entry).
        a = _EYE8 - k_gain @ m.h
        p = a @ p0 @ a.T
        p += k_gain @ r_s @ k_gain.T
        self._p = ensure_psd(0.5 * (p + p.T), self._params.variance_floor, self._floor_eye)
        x[_YAW2] = wrap_angle(float(x[_YAW2]))
        self._x = x
        return True
