"""Compiled predict and correct of the 15-state filter (Ekf), in place on its x and P.

Why compiled: a 15-state step through numpy is ~40 calls of ~1 us overhead each on 15x15 matrices, so a
robot_localization-style 3D replay spent most of its time in call overhead. numba compiles these loops once
(cached beside the module) and a predict + correct then costs a few microseconds. The arithmetic is the numpy
reference's in core/ekf.py (the same named Jacobian entries, the same Joseph update and variance cap;
summation order may differ in the last bits); tests/test_ekf_jit.py holds the two equal. Without numba
(`AVAILABLE` False) Ekf runs its numpy path. core/kernels_aot.py compiles the same functions ahead of time
(SIGNATURES, PYTHON) into a module that needs no numba; `Ekf(params, compiled=True)` takes it where it is built
and imports this module only where it is not, so neither the live daemon nor a replay loads numba then.

Not covered: two_d_mode (its forcing of seven variables; FusionEngine runs Ekf2d for it, and Ekf(compiled=True)
in two_d_mode takes the numpy path).

`process` is predict (when dt > 0) then correct in one call, as Ekf.process. `correct` returns
core/kernel_cache.py's codes: ACCEPTED, GATED (also: nothing finite was measured), REPAIR (accepted; P failed
the Cholesky check and the caller must run the eigenvalue repair), SINGULAR (S not positive definite: nothing
changed, the caller takes the numpy path, which falls back to LU).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from roverd.core.jit_kernels import AVAILABLE as AVAILABLE
from roverd.core.jit_kernels import (  # the shared loops the kernels below call
    OPTS,
    numba,
)
from roverd.core.jit_kernels import ab as _ab
from roverd.core.jit_kernels import abt as _abt
from roverd.core.jit_kernels import cap_variances as _cap_variances
from roverd.core.jit_kernels import cholesky_ok as _cholesky_ok
from roverd.core.jit_kernels import inv_spd as _inv_spd
from roverd.core.jit_kernels import mv as _mv
from roverd.core.jit_kernels import store_symmetric as _store_symmetric
from roverd.core.jit_kernels import wrap as _wrap
from roverd.core.kernel_cache import ACCEPTED, GATED, REPAIR, SINGULAR

N = 15  # state size
# robot_localization's StateMember order (core/filter_common.py), as plain ints numba folds into the code
X, Y, Z, ROLL, PITCH, YAW = 0, 1, 2, 3, 4, 5
VX, VY, VZ, VROLL, VPITCH, VYAW = 6, 7, 8, 9, 10, 11
AX, AY, AZ = 12, 13, 14
MIN_COS_PITCH = 0.01  # as core/ekf.py: |sec(pitch)| <= 100



def _transfer(x: Any, dt: float, f: Any, j: Any) -> None:
    """F (starting as the identity) and its Jacobian J for one step of dt seconds: core/ekf.py motion_model."""
    roll, pitch, yaw = x[ROLL], x[PITCH], x[YAW]
    vx, vy, vz = x[VX], x[VY], x[VZ]
    vpitch, vyaw = x[VPITCH], x[VYAW]
    ax, ay, az = x[AX], x[AY], x[AZ]
    sp, cp = math.sin(pitch), math.cos(pitch)
    cpi = 1.0 / math.copysign(max(abs(cp), MIN_COS_PITCH), cp)
    tp = sp * cpi
    sr, cr = math.sin(roll), math.cos(roll)
    sy, cy = math.sin(yaw), math.cos(yaw)
    h = 0.5 * dt * dt

    # Body-frame velocity to world-frame position: R(roll, pitch, yaw) = Rz Ry Rx.
    r00, r01, r02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    r10, r11, r12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    r20, r21, r22 = -sp, cp * sr, cp * cr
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

    # J = d(F(x) x)/dx: F plus the derivatives of the angle-dependent terms.
    dx0, dx1, dx2 = -cy * sp, cy * cp * sr, cy * cp * cr  # d(row X of R)/dpitch
    dy0, dy1, dy2 = -sy * sp, sy * cp * sr, sy * cp * cr  # d(row Y of R)/dpitch
    dz0, dz1, dz2 = -cp, -sp * sr, -sp * cr  # d(row Z of R)/dpitch
    for r in range(N):
        for c in range(N):
            j[r, c] = f[r, c]
    # d/droll of the position rows: d(column VY of R)/droll = column VZ, d(column VZ)/droll = -column VY
    j[X, ROLL] = (r02 * vy - r01 * vz) * dt + (r02 * ay - r01 * az) * h
    j[Y, ROLL] = (r12 * vy - r11 * vz) * dt + (r12 * ay - r11 * az) * h
    j[Z, ROLL] = (r22 * vy - r21 * vz) * dt + (r22 * ay - r21 * az) * h
    # d/dpitch of the position rows
    j[X, PITCH] = (dx0 * vx + dx1 * vy + dx2 * vz) * dt + (dx0 * ax + dx1 * ay + dx2 * az) * h
    j[Y, PITCH] = (dy0 * vx + dy1 * vy + dy2 * vz) * dt + (dy0 * ax + dy1 * ay + dy2 * az) * h
    j[Z, PITCH] = (dz0 * vx + dz1 * vy + dz2 * vz) * dt + (dz0 * ax + dz1 * ay + dz2 * az) * h
    # d/dyaw of x and y: d(row X of R)/dyaw = -row Y, d(row Y)/dyaw = row X
    j[X, YAW] = -(r10 * vx + r11 * vy + r12 * vz) * dt - (r10 * ax + r11 * ay + r12 * az) * h
    j[Y, YAW] = (r00 * vx + r01 * vy + r02 * vz) * dt + (r00 * ax + r01 * ay + r02 * az) * h
    # Euler-rate rows
    j[ROLL, ROLL] = 1.0 + (cr * tp * vpitch - sr * tp * vyaw) * dt
    j[ROLL, PITCH] = (cpi * cpi * sr * vpitch + cpi * cpi * cr * vyaw) * dt
    j[PITCH, ROLL] = (-sr * vpitch - cr * vyaw) * dt
    j[YAW, ROLL] = (cr * cpi * vpitch - sr * cpi * vyaw) * dt
    j[YAW, PITCH] = (sr * tp * cpi * vpitch + cr * tp * cpi * vyaw) * dt



def _predict(x: Any, p: Any, q: Any, dt: float, dynamic: bool, cap: float) -> None:
    f = np.eye(N)
    j = np.empty((N, N))
    _transfer(x, dt, f, j)
    new = _mv(f, x)  # x = f(x)
    speed_sq = 0.0
    if dynamic:  # filter_base.cpp computeDynamicProcessNoiseCovariance: the pose block times |twist|^2
        for i in range(VX, VYAW + 1):
            speed_sq += x[i] * x[i]
    out = _abt(_ab(j, p), j)  # P = J P J' + Q dt
    for r in range(N):
        for c in range(N):
            qrc = q[r, c]
            if dynamic and r < VX and c < VX:
                qrc *= speed_sq
            out[r, c] += dt * qrc
    _store_symmetric(p, out)
    _cap_variances(p, cap)
    for r in range(N):
        x[r] = new[r]
    for i in range(ROLL, YAW + 1):
        x[i] = _wrap(x[i])


def _correct(x: Any, p: Any, mask_idx: Any, vec: Any, cov: Any, floor: float, gate_by_dim: Any) -> int:
    # the measured entries with a finite value and variance (NaN/inf ones are left out, as in ekf.cpp)
    idx = np.empty(mask_idx.size, dtype=np.int64)
    n = 0
    for i in range(mask_idx.size):
        f = mask_idx[i]
        if math.isfinite(vec[f]) and math.isfinite(cov[f, f]):
            idx[n] = f
            n += 1
    if n == 0:
        return GATED  # nothing to fuse: Ekf.correct answers False
    r = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            v = cov[idx[a], idx[b]]
            r[a, b] = v if math.isfinite(v) else 0.0
        # negative variances: the absolute value; tiny ones: the floor (ekf.cpp)
        r[a, a] = max(abs(r[a, a]), floor)
    # innovation z - Hx with H selecting idx, angles wrapped
    y = np.empty(n)
    for a in range(n):
        d = vec[idx[a]] - x[idx[a]]
        if ROLL <= idx[a] <= YAW:
            d = _wrap(d)
        y[a] = d
    # K = P H' (H P H' + R)^-1
    pht = np.empty((N, n))
    for row in range(N):
        for a in range(n):
            pht[row, a] = p[row, idx[a]]
    s = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            s[a, b] = pht[idx[a], b] + r[a, b]
    s_inv, ok = _inv_spd(s, n)
    if not ok:
        return SINGULAR
    sy = _mv(s_inv, y)
    d2 = 0.0  # squared Mahalanobis distance y' S^-1 y
    for a in range(n):
        d2 += y[a] * sy[a]
    if d2 >= gate_by_dim[n]:
        return GATED
    k = _ab(pht, s_inv)
    # x = x + K (z - Hx)
    gain = _mv(k, y)
    for row in range(N):
        x[row] += gain[row]
    # Joseph form: P = (I - KH) P (I - KH)' + K R K'
    amat = np.eye(N)
    for row in range(N):
        for a in range(n):
            amat[row, idx[a]] -= k[row, a]
    _store_symmetric(p, _abt(_ab(amat, p), amat) + _abt(_ab(k, r), k))
    for i in range(ROLL, YAW + 1):
        x[i] = _wrap(x[i])
    return ACCEPTED if _cholesky_ok(p, N, floor) else REPAIR


def _process(x: Any, p: Any, q: Any, dt: float, dynamic: bool, cap: float, mask_idx: Any, vec: Any, cov: Any,
             floor: float, gate_by_dim: Any) -> int:
    if dt > 0.0:
        _predict(x, p, q, dt, dynamic, cap)
    return _correct(x, p, mask_idx, vec, cov, floor, gate_by_dim)


# The kernels' signatures: numba compiles them at import (JIT) and core/kernels_aot.py ahead of time.
SIGNATURES = {
    "predict": "void(float64[::1], float64[:, ::1], float64[:, ::1], float64, boolean, float64)",
    "correct": "int64(float64[::1], float64[:, ::1], int64[::1], float64[::1], float64[:, ::1], float64, float64[::1])",
    "process": "int64(float64[::1], float64[:, ::1], float64[:, ::1], float64, boolean, float64, int64[::1],"
               " float64[::1], float64[:, ::1], float64, float64[::1])",
}
PYTHON = {"predict": _predict, "correct": _correct, "process": _process}  # the functions as written
predict: Any = None
correct: Any = None
process: Any = None
transfer: Any = None
if numba is not None:
    _opts = OPTS
    transfer = numba.njit("void(float64[::1], float64, float64[:, ::1], float64[:, ::1])", **_opts)(_transfer)
    _transfer = transfer
    predict = numba.njit(SIGNATURES["predict"], **_opts)(_predict)
    correct = numba.njit(SIGNATURES["correct"], **_opts)(_correct)
    _predict, _correct = predict, correct
    process = numba.njit(SIGNATURES["process"], **_opts)(_process)
