"""Fast path for two_d_mode: an 8-state filter (x, y, yaw, vx, vy, vyaw, ax, ay) equal to the 15-state model.

Why it equals Ekf in two_d_mode: with z, roll, pitch, vz, vroll, vpitch and az held at exactly zero, the
15-state Jacobian is block diagonal between those seven and the other eight, every measurement measures the
seven as 0 (innovation 0), so the eight evolve exactly as below. Needs Q and P0 without cross terms between
the two blocks (checked).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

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


_Layout = tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]
# Measurements come with a handful of distinct masks; their index arrays are computed once.
_LAYOUTS: dict[tuple[bool, ...], _Layout] = {}


def _layout(mask: tuple[bool, ...]) -> _Layout:
    """(planar indices, full-state indices, flat indices of their variances) a 15-entry mask selects."""
    layout = _LAYOUTS.get(mask)
    if layout is None:
        keep = [k for k, f in enumerate(_PLANAR_LIST) if mask[f]]
        full = [_PLANAR_LIST[k] for k in keep]
        layout = _LAYOUTS[mask] = (np.array(keep, dtype=np.int64), np.array(full, dtype=np.int64),
                                   np.array([f * (STATE_SIZE + 1) for f in full], dtype=np.intp))
    return layout
_IS_YAW = np.arange(PLANAR_SIZE) == 2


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

    def __init__(self, params: EkfParams, compiled: bool = False) -> None:
        """compiled=True runs the numba kernels (planar_jit) where numba is installed; else the numpy path."""
        if not params.two_d_mode:
            raise ValueError("Ekf2d needs params.two_d_mode = True")
        # planar_jit is imported only when asked for: numba and its kernels hold ~110 MB, which a replay earns
        # back in speed and a live daemon (100 measurements a second) does not.
        self._jit: ModuleType | None = None
        if compiled:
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
                snap = self.snapshot()
                self.predict(t)
                x, p = self._x, self._p
                self.restore(snap)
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
        q = self._q
        if self._params.dynamic_process_noise_covariance:
            # |twist|^2 scales the pose block (x, y, yaw here); the pinned velocities are 0.
            q = q.copy()
            speed_sq = float(self._x[3:6] @ self._x[3:6])
            q[0:3, 0:3] *= speed_sq
        j, x = planar_motion_model(self._x, dt)
        x[_YAW2] = wrap_angle(float(x[_YAW2]))
        self._x = x
        # P = J P J' + Q dt
        p = j @ self._p @ j.T
        p += dt * q
        self._p = cap_variances(0.5 * (p + p.T))  # keep exact symmetry against rounding; Ekf's variance cap
        self._t = t

    def _planar(self, m: Measurement) -> tuple[NDArray[np.intp], FloatArray, FloatArray]:
        """(planar indices measured, values, covariance) of a measurement, NaN/inf left out."""
        idx, fidx, dflat = _layout(m.update_mask)
        vec = m.vector
        r_full = m.covariance
        zs = vec.take(fidx)
        if not math.isfinite(float(zs.sum() + r_full.take(dflat).sum())):
            # some value or variance is NaN/inf: leave those entries out
            ok = (np.isfinite(zs) & np.isfinite(r_full.take(dflat))).nonzero()[0]
            idx, fidx, zs = idx.take(ok), fidx.take(ok), zs.take(ok)
        r = measured_covariance(r_full, fidx, self._params.variance_floor)
        return idx, zs, r

    def _initialize(self, m: Measurement) -> None:
        idx, z, _ = self._planar(m)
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
        keep, full, _ = _layout(m.update_mask)
        gate = _gate_table(m.gate, m.mahalanobis_threshold)
        floor = self._params.variance_floor
        try:
            code = fn(self._x, self._p, *predict_args, keep, full, m.vector, m.covariance, floor, gate)
        except TypeError:  # numba accepts only C-contiguous float64: convert what a caller built otherwise
            code = fn(self._x, self._p, *predict_args, keep, full,
                      np.ascontiguousarray(m.vector, dtype=np.float64),
                      np.ascontiguousarray(m.covariance, dtype=np.float64), floor, gate)
        jit = self._jit
        assert jit is not None  # only the compiled paths call this
        if code == jit.ACCEPTED:
            return True
        if code == jit.GATED:
            return False
        if code == jit.REPAIR:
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
        idx, z, r_s = self._planar(m)
        if idx.size == 0:
            # Ekf in two_d_mode still fuses the pinned zeros (which leave the planar block alone): accepted
            return True
        return self._correct_planar(idx, z, r_s, gate_threshold_sq(m.gate, m.mahalanobis_threshold, idx.size))

    def _correct_planar(self, idx: NDArray[np.intp], z: FloatArray, r_s: FloatArray, gate_sq: float) -> bool:
        y = z - self._x.take(idx)
        yaw_at = _IS_YAW.take(idx)
        if yaw_at.any():
            y[yaw_at] = (y[yaw_at] + math.pi) % (2.0 * math.pi) - math.pi
        # K = P H' (H P H' + R)^-1
        pht = self._p.take(idx, 1)
        s_inv = inv_spd(pht.take(idx, 0) + r_s)
        sy = s_inv @ y
        if float(y @ sy) >= gate_sq:
            return False
        k_gain = pht @ s_inv
        x = self._x + pht @ sy
        # Joseph form: P = (I - KH) P (I - KH)' + K R K' (as Ekf: the short form can lose definiteness)
        a = _EYE8.copy()
        a[:, idx] -= k_gain
        p = a @ self._p @ a.T
        p += k_gain @ r_s @ k_gain.T
        self._p = ensure_psd(0.5 * (p + p.T), self._params.variance_floor)
        x[_YAW2] = (x[_YAW2] + math.pi) % (2.0 * math.pi) - math.pi
        self._x = x
        return True
