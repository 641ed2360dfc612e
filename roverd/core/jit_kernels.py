"""The small compiled loops both filter kernels call (core/planar_jit.py, core/ekf_jit.py): matrix products
that skip the Jacobians' zeros, the variance cap, the Cholesky check and the SPD inverse, and `numba` itself
with the compile options (cached in the directory core/kernel_cache.py names after the kernel files' contents;
without a writable cache, compiled at every start).

Each helper is the numpy reference's operation written as loops (core/ekf.py: cap_variances, ensure_psd's
check, inv_spd); without numba (`AVAILABLE` False) nothing here is compiled and the filters run numpy.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from roverd.core.kernel_cache import KERNEL_FILES as KERNEL_FILES
from roverd.core.kernel_cache import cache_dir, kernel_fingerprint

numba: Any
try:
    import numba
except ImportError:  # no wheel for this platform: the filters run their numpy paths
    numba = None
AVAILABLE = numba is not None
OPTS: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False, "boundscheck": False}

if numba is not None:
    _dir = cache_dir(kernel_fingerprint())
    if _dir is None:
        OPTS["cache"] = False
    else:
        numba.config.CACHE_DIR = str(_dir)  # read when each kernel below and in the two filters is decorated


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi




def ab(a: Any, b: Any) -> Any:
    """a @ b, skipping a's zeros (the Jacobian and I - KH are mostly zeros)."""
    out = np.zeros((a.shape[0], b.shape[1]))
    for r in range(a.shape[0]):
        for k in range(a.shape[1]):
            v = a[r, k]
            if v != 0.0:
                for c in range(b.shape[1]):
                    out[r, c] += v * b[k, c]
    return out


def abt(a: Any, b: Any) -> Any:
    """a @ b', skipping b's zeros."""
    out = np.zeros((a.shape[0], b.shape[0]))
    for c in range(b.shape[0]):
        for k in range(a.shape[1]):
            v = b[c, k]
            if v != 0.0:
                for r in range(a.shape[0]):
                    out[r, c] += a[r, k] * v
    return out


def mv(a: Any, v: Any) -> Any:
    """a @ v."""
    out = np.zeros(a.shape[0])
    for r in range(a.shape[0]):
        acc = 0.0
        for k in range(a.shape[1]):
            acc += a[r, k] * v[k]
        out[r] = acc
    return out


def store_symmetric(p: Any, out: Any) -> None:
    """p = (out + out') / 2: exact symmetry against rounding."""
    n = p.shape[0]
    for r in range(n):
        for c in range(n):
            p[r, c] = 0.5 * (out[r, c] + out[c, r])


def cap_variances(p: Any, cap: float) -> None:
    """core/ekf.py cap_variances in place: P <- S P S, S = diag(min(1, sqrt(cap / P_ii))), when some P_ii > cap."""
    n = p.shape[0]
    big = False
    for i in range(n):
        if p[i, i] > cap:
            big = True
    if not big:
        return
    s = np.empty(n)
    for i in range(n):
        s[i] = math.sqrt(min(1.0, cap / max(p[i, i], cap * 1e-300)))
    capped = np.empty((n, n))
    for r in range(n):
        for c in range(n):
            capped[r, c] = p[r, c] * s[r] * s[c]
    store_symmetric(p, capped)


def cholesky_ok(a: Any, n: int, floor: float) -> bool:
    """True if a + floor I (n x n) has a Cholesky factor (is positive definite to rounding)."""
    low = np.zeros((n, n))
    for i in range(n):
        for k in range(i + 1):
            s = a[i, k] + (floor if i == k else 0.0)
            for m in range(k):
                s -= low[i, m] * low[k, m]
            if i == k:
                if not s > 0.0:
                    return False
                low[i, i] = math.sqrt(s)
            else:
                low[i, k] = s / low[k, k]
    return True


def inv_spd(s: Any, n: int) -> tuple[Any, bool]:
    """Inverse of a symmetric positive-definite n x n matrix by Cholesky; (inverse, ok)."""
    low = np.zeros((n, n))
    for i in range(n):
        for k in range(i + 1):
            acc = s[i, k]
            for m in range(k):
                acc -= low[i, m] * low[k, m]
            if i == k:
                if not acc > 0.0:
                    return low, False
                low[i, i] = math.sqrt(acc)
            else:
                low[i, k] = acc / low[k, k]
    # inverse of L by forward substitution, then S^-1 = L^-T L^-1
    linv = np.zeros((n, n))
    for c in range(n):
        linv[c, c] = 1.0 / low[c, c]
        for i in range(c + 1, n):
            acc = 0.0
            for m in range(c, i):
                acc -= low[i, m] * linv[m, c]
            linv[i, c] = acc / low[i, i]
    inv = np.zeros((n, n))
    for i in range(n):
        for k in range(i, n):
            acc = 0.0
            for m in range(k, n):
                acc += linv[m, i] * linv[m, k]
            inv[i, k] = acc
            inv[k, i] = acc
    return inv, True


if numba is not None:
    try:
        wrap = numba.njit(**OPTS)(wrap)
    except RuntimeError:
        # nowhere writable to cache (a read-only install without NUMBA_CACHE_DIR): compile at every start
        OPTS["cache"] = False
        wrap = numba.njit(**OPTS)(wrap)
    # helpers without signatures: typed and compiled with the kernels that call them
    ab, abt, mv, store_symmetric, cap_variances = (
        numba.njit(**OPTS)(fn) for fn in (ab, abt, mv, store_symmetric, cap_variances))
    cholesky_ok = numba.njit("boolean(float64[:, ::1], int64, float64)", **OPTS)(cholesky_ok)
    inv_spd = numba.njit("Tuple((float64[:, ::1], boolean))(float64[:, ::1], int64)", **OPTS)(inv_spd)
