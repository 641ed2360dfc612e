"""Compiled predict and correct of the 8-state planar filter (Ekf2d), in place on its x and P.

Why compiled: a planar update is ~1,500 flops on 8x8 matrices; through numpy that is ~20 calls of ~1 us
overhead each, so `roverd replay` spent most of its time in call overhead. numba compiles these loops once
(cached beside the module, ahead of time at import, so no event loop ever waits for a compile) and a predict
+ correct then costs ~2 us. The arithmetic is the numpy reference's in Ekf2d (same formulas, summation order
may differ in the last bits); tests/test_planar_jit.py holds the two equal. Without numba (`AVAILABLE` False)
Ekf2d uses its numpy path.

`predict` applies Ekf's variance cap (core/ekf.py cap_variances) as the numpy path does. `process` is predict
(when dt > 0) then correct in one call, as Ekf2d.process. `correct` returns core/kernel_cache.py's codes:
ACCEPTED, GATED, REPAIR (accepted; P failed the Cholesky check and the caller must run the eigenvalue
repair), SINGULAR (S not positive definite: nothing changed, the caller takes the numpy path, which falls
back to LU as Ekf does). core/kernels_aot.py compiles the same functions ahead of time (SIGNATURES, PYTHON).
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

N = 8  # planar state size
# Index of each planar state entry (core/ekf2d.py's order), as plain ints numba folds into the code
PX, PY, YAW, VX, VY, VYAW, AX, AY = range(N)



def _predict(x: Any, p: Any, q: Any, dt: float, dynamic: bool, cap: float) -> None:
    yaw, vx, vy, vyaw, ax, ay = x[YAW], x[VX], x[VY], x[VYAW], x[AX], x[AY]
    sy, cy = math.sin(yaw), math.cos(yaw)
    h = 0.5 * dt * dt
    j = np.eye(N)
    # position += R(yaw) v dt + R(yaw) a dt^2 / 2; yaw += vyaw dt; v += a dt (core/ekf2d.py planar_motion_model)
    j[PX, VX], j[PX, VY], j[PX, AX], j[PX, AY] = cy * dt, -sy * dt, cy * h, -sy * h
    j[PY, VX], j[PY, VY], j[PY, AX], j[PY, AY] = sy * dt, cy * dt, sy * h, cy * h
    j[YAW, VYAW] = dt
    j[VX, AX], j[VY, AY] = dt, dt
    new = _mv(j, x)
    # d/dyaw of the position rows
    j[PX, YAW] = -(sy * vx + cy * vy) * dt - (sy * ax + cy * ay) * h
    j[PY, YAW] = (cy * vx - sy * vy) * dt + (cy * ax - sy * ay) * h
    speed_sq = vx * vx + vy * vy + vyaw * vyaw
    out = _abt(_ab(j, p), j)  # J P J'
    for r in range(N):
        for c in range(N):
            qrc = q[r, c]
            if dynamic and r < 3 and c < 3:
                qrc *= speed_sq
            out[r, c] += dt * qrc
    _store_symmetric(p, out)
    _cap_variances(p, cap)
    for r in range(N):
        x[r] = new[r]
    x[YAW] = _wrap(x[YAW])



def _correct(x: Any, p: Any, keep: Any, full: Any, vec: Any, cov: Any, floor: float, gate_by_dim: Any) -> int:
    # the measured entries with a finite value and variance (NaN/inf ones are left out)
    idx = np.empty(keep.size, dtype=np.int64)
    fidx = np.empty(keep.size, dtype=np.int64)
    n = 0
    for i in range(keep.size):
        f = full[i]
        if math.isfinite(vec[f]) and math.isfinite(cov[f, f]):
            idx[n] = keep[i]
            fidx[n] = f
            n += 1
    if n == 0:
        return ACCEPTED  # as Ekf in two_d_mode: only the pinned zeros, which leave the planar block alone
    r = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            v = cov[fidx[a], fidx[b]]
            r[a, b] = v if math.isfinite(v) else 0.0
        # negative variances: the absolute value; tiny ones: the floor (ekf.cpp)
        r[a, a] = max(abs(r[a, a]), floor)
    y = np.empty(n)
    for a in range(n):
        d = vec[fidx[a]] - x[idx[a]]
        if idx[a] == YAW:
            d = _wrap(d)
        y[a] = d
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
    d2 = 0.0
    for a in range(n):
        d2 += y[a] * sy[a]
    if d2 >= gate_by_dim[n]:
        return GATED
    k = _ab(pht, s_inv)
    x += _mv(pht, sy)
    # Joseph form: P = (I - KH) P (I - KH)' + K R K' (as Ekf: the short form can lose definiteness)
    amat = np.eye(N)
    for row in range(N):
        for a in range(n):
            amat[row, idx[a]] -= k[row, a]
    _store_symmetric(p, _abt(_ab(amat, p), amat) + _abt(_ab(k, r), k))
    x[YAW] = _wrap(x[YAW])
    return ACCEPTED if _cholesky_ok(p, N, floor) else REPAIR


def _process(x: Any, p: Any, q: Any, dt: float, dynamic: bool, cap: float, keep: Any, full: Any, vec: Any,
             cov: Any, floor: float, gate_by_dim: Any) -> int:
    if dt > 0.0:
        _predict(x, p, q, dt, dynamic, cap)
    return _correct(x, p, keep, full, vec, cov, floor, gate_by_dim)


# The kernels' signatures: numba compiles them at import (JIT) and core/kernels_aot.py ahead of time.
SIGNATURES = {
    "predict": "void(float64[::1], float64[:, ::1], float64[:, ::1], float64, boolean, float64)",
    "correct": "int64(float64[::1], float64[:, ::1], int64[::1], int64[::1], float64[::1], float64[:, ::1], float64,"
               " float64[::1])",
    "process": "int64(float64[::1], float64[:, ::1], float64[:, ::1], float64, boolean, float64, int64[::1],"
               " int64[::1], float64[::1], float64[:, ::1], float64, float64[::1])",
}
PYTHON = {"predict": _predict, "correct": _correct, "process": _process}  # the functions as written
predict: Any = None
correct: Any = None
process: Any = None
if numba is not None:
    _opts = OPTS
    predict = numba.njit(SIGNATURES["predict"], **_opts)(_predict)
    correct = numba.njit(SIGNATURES["correct"], **_opts)(_correct)
    _predict, _correct = predict, correct
    process = numba.njit(SIGNATURES["process"], **_opts)(_process)
