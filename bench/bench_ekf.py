"""Microseconds per fused measurement (predict + correct): Ekf (compiled and numpy), Ekf in two_d_mode, Ekf2d
(compiled ahead of time where built, numba's JIT, numpy) and filterpy's EKF; and per GPS fix, the learned GPS
error model's bank (without and with the heading's error). Goal: the 15-state step (compiled, as replay runs
it) at most 1/3 of filterpy's.

All filters run side by side in each round on the same 6-value measurements (yaw, vx, vy, vyaw, ax, ay at
50 Hz). filterpy's ExtendedKalmanFilter gets the same state size (15), the same measurement size and, to do
the same work, the same transfer function and Jacobian each step; "filterpy_fixed_f" is its cheapest use with
a constant F; "filterpy_numpy_inv" swaps its scipy.linalg.inv for numpy's (scipy 1.17's dominates under load).
Numbers are medians over interleaved blocks.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from roverd.core import kernels_aot
from roverd.core.ekf import STATE_SIZE, Ekf, EkfParams, StateMember, motion_model
from roverd.core.ekf2d import Ekf2d
from roverd.core.gps_model import GpsErrorModel, GpsModelParams
from roverd.core.measurement import Measurement

S = StateMember
MEASURED = (S.YAW, S.VX, S.VY, S.VYAW, S.AX, S.AY)


def _measurements(n: int) -> list[Measurement]:
    rng = np.random.default_rng(0)
    mask = tuple(i in MEASURED for i in range(STATE_SIZE))
    r = np.zeros((STATE_SIZE, STATE_SIZE))
    for i in MEASURED:
        r[i, i] = 1e-3
    out = []
    for k in range(n):
        t = 0.02 * (k + 1)
        z = np.zeros(STATE_SIZE)
        z[S.YAW] = math.remainder(0.2 * t, 2 * math.pi) + rng.normal(0, 0.01)
        z[S.VX] = 1.0 + rng.normal(0, 0.02)
        z[S.VYAW] = 0.2 + rng.normal(0, 0.01)
        z[S.AX] = rng.normal(0, 0.05)
        out.append(Measurement(t, z, r, mask))
    return out


Block = list[Measurement]


def _planar_jit() -> Any:
    """numba's planar kernels, or None (then the stepper runs numpy) where numba is not installed."""
    from roverd.core import planar_jit

    return planar_jit if planar_jit.AVAILABLE else None


def _ekf_jit() -> Any:
    """numba's 15-state kernels, or None (then the stepper runs numpy) where numba is not installed."""
    from roverd.core import ekf_jit

    return ekf_jit if ekf_jit.AVAILABLE else None


def _roverd_stepper(ekf: Ekf | Ekf2d, first: Measurement) -> Callable[[Block], float]:
    ekf.process(first)

    def step(block: Block) -> float:
        start = time.perf_counter()
        for m in block:
            ekf.process(m)
        return time.perf_counter() - start

    return step


class _NumpyLinalg:
    """Stands in for scipy.linalg inside filterpy (scipy 1.17's inv swings from 5 to 300 us with load here)."""

    inv = staticmethod(np.linalg.inv)


def _filterpy_stepper(first: Measurement, with_model: bool, numpy_inv: bool) -> Callable[[Block], float]:
    import filterpy.kalman.EKF as fp_ekf
    from filterpy.kalman import ExtendedKalmanFilter

    idx = np.array(MEASURED)
    h = np.zeros((len(idx), STATE_SIZE))
    h[np.arange(len(idx)), idx] = 1.0
    dt = 0.02
    kf = ExtendedKalmanFilter(dim_x=STATE_SIZE, dim_z=len(idx))
    kf.x = np.zeros((STATE_SIZE, 1))
    kf.P = np.eye(STATE_SIZE) * 1e-3
    kf.F = motion_model(np.zeros(STATE_SIZE), dt)[1]
    kf.Q = EkfParams().process_noise_matrix() * dt
    r = first.covariance[np.ix_(idx, idx)]

    def h_jacobian(_x: np.ndarray) -> np.ndarray:
        return h

    def hx(x: np.ndarray) -> np.ndarray:
        out: np.ndarray = h @ x
        return out

    def step(block: Block) -> float:
        saved = fp_ekf.linalg
        if numpy_inv:
            fp_ekf.linalg = _NumpyLinalg
        try:
            start = time.perf_counter()
            for m in block:
                if with_model:
                    # the same transfer-function Jacobian as roverd's filter, so both do the same work
                    kf.F = motion_model(kf.x[:, 0], dt)[1]
                kf.predict()
                kf.update(m.vector[idx].reshape(-1, 1), h_jacobian, hx, R=r)
            return time.perf_counter() - start
        finally:
            fp_ekf.linalg = saved

    return step


def _gps_bank_us_per_fix(fixes: int, heading: bool) -> float:
    """Median microseconds per fix of the learned GPS error model (the default bank: every hypothesis of white,
    bias, tau, odometry drift and, with `heading`, the heading's error) on a wandering GPS along a drive."""
    rng = np.random.default_rng(3)
    model = GpsErrorModel(GpsModelParams())
    model.begin((0.0, 0.0), 4.0)
    if heading:
        model.begin_heading(0.05**2)
    bias = np.zeros(2)
    times = []
    for k in range(fixes):
        bias = bias * math.exp(-1.0 / 60.0) + rng.normal(0.0, 1.5 * math.sqrt(1.0 - math.exp(-2.0 / 60.0)), 2)
        d = bias + rng.normal(0.0, 0.5, 2)
        dr = (0.5 * k, 0.1 * k)
        start = time.perf_counter()
        model.fuse(float(k), (float(d[0]), float(d[1])), dr)
        if heading:
            model.take_heading()
        times.append(time.perf_counter() - start)
    return statistics.median(times[10:]) * 1e6


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Median microseconds per fused measurement for each filter, and their ratios to filterpy."""
    # Blocks of 50 measurements, every filter in turn on each block: load bursts on a shared machine hit all
    # of them alike, and the median over blocks drops the bursts.
    n, block = (301, 50) if quick else (3001, 50)
    ms = _measurements(n)
    first, rest = ms[0], ms[1:]
    planar = EkfParams(two_d_mode=True)
    steppers = {
        "ekf15": _roverd_stepper(Ekf(EkfParams()), first),
        "ekf15_compiled": _roverd_stepper(Ekf(EkfParams(), compiled=True), first),  # ahead of time where built
        "ekf15_jit": _roverd_stepper(Ekf(EkfParams(), kernels=_ekf_jit()), first),  # numba's JIT where available
        "ekf15_two_d": _roverd_stepper(Ekf(planar), first),
        "ekf2d": _roverd_stepper(Ekf2d(planar, compiled=True), first),  # compiled ahead of time where built
        "ekf2d_jit": _roverd_stepper(Ekf2d(planar, kernels=_planar_jit()), first),  # numba's JIT where available
        "ekf2d_numpy": _roverd_stepper(Ekf2d(planar), first),
        "filterpy": _filterpy_stepper(first, with_model=True, numpy_inv=False),
        "filterpy_fixed_f": _filterpy_stepper(first, with_model=False, numpy_inv=False),
        "filterpy_numpy_inv": _filterpy_stepper(first, with_model=True, numpy_inv=True),
    }
    runs: dict[str, list[float]] = {k: [] for k in steppers}
    for b in range(0, len(rest), block):
        chunk = rest[b:b + block]
        for name, step in steppers.items():
            runs[name].append(step(chunk) / len(chunk) * 1e6)
    med = {k: statistics.median(v) for k, v in runs.items()}
    compiled_ratio = med["ekf15_compiled"] / med["filterpy"]
    return {
        "ekf15_us_per_measurement": round(med["ekf15"], 2),
        "ekf15_compiled_us_per_measurement": round(med["ekf15_compiled"], 2),
        "ekf15_compiled": int(Ekf(EkfParams(), compiled=True).compiled),
        "ekf15_ahead_of_time": int(kernels_aot.load("ekf") is not None),
        "ekf15_jit_us_per_measurement": round(med["ekf15_jit"], 2),
        "ratio_ekf15_numpy_to_compiled": round(med["ekf15"] / med["ekf15_compiled"], 2),
        "ekf15_two_d_us_per_measurement": round(med["ekf15_two_d"], 2),
        "ekf2d_us_per_measurement": round(med["ekf2d"], 2),
        "ekf2d_compiled": int(Ekf2d(planar, compiled=True).compiled),
        "ekf2d_ahead_of_time": int(kernels_aot.load("planar") is not None),
        "ekf2d_jit_us_per_measurement": round(med["ekf2d_jit"], 2),
        "ekf2d_numpy_us_per_measurement": round(med["ekf2d_numpy"], 2),
        "ratio_ekf2d_numpy_to_compiled": round(med["ekf2d_numpy"] / med["ekf2d"], 2),
        "filterpy_ekf_us_per_measurement": round(med["filterpy"], 2),
        "filterpy_ekf_fixed_f_us_per_measurement": round(med["filterpy_fixed_f"], 2),
        "filterpy_ekf_numpy_inv_us_per_measurement": round(med["filterpy_numpy_inv"], 2),
        "ratio_ekf15_to_filterpy": round(med["ekf15"] / med["filterpy"], 3),
        "ratio_ekf15_to_filterpy_numpy_inv": round(med["ekf15"] / med["filterpy_numpy_inv"], 3),
        "ratio_ekf15_compiled_to_filterpy": round(compiled_ratio, 3),
        "ratio_ekf15_compiled_to_filterpy_numpy_inv": round(med["ekf15_compiled"] / med["filterpy_numpy_inv"], 3),
        "goal_ekf15_compiled_to_filterpy": f"<= 0.333: {'met' if compiled_ratio <= 1 / 3 else 'missed'}",
        "ratio_ekf2d_to_filterpy": round(med["ekf2d"] / med["filterpy"], 3),
        "ratio_ekf2d_to_filterpy_numpy_inv": round(med["ekf2d"] / med["filterpy_numpy_inv"], 3),
        "ratio_ekf2d_to_ekf15_two_d": round(med["ekf2d"] / med["ekf15_two_d"], 3),
        "measurement_dim": len(MEASURED),
        "measurements": len(rest),
        "block": block,
        # the GPS error model's bank per fix (the global filter fuses GPS at 1-10 Hz, beside 100 Hz of the above)
        "gps_bank_us_per_fix": round(_gps_bank_us_per_fix(60 if quick else 300, heading=False), 1),
        "gps_bank_heading_us_per_fix": round(_gps_bank_us_per_fix(60 if quick else 300, heading=True), 1),
    }


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key}: {value}")
