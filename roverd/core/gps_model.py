"""A GPS error model learned from the data: white noise plus a first-order Gauss-Markov error, estimated online.

Receivers differ by orders of magnitude in how their errors are correlated (a phone's wander over minutes, an
open-sky receiver's nearly white scatter, a u-blox's centimetre-smooth drift), and the reported accuracy (hAcc,
a NavSatFix covariance) says little about that. `GpsErrorModel` learns it from what the fixes do against
dead reckoning: each fix gives d = fix - dead-reckoned position (ENU-parallel, m), per horizontal axis

    d_k = o_k + b_k + w_k,   o: dead reckoning's offset, a random walk (odometry drift, q)
                             b: the GPS's correlated error, Gauss-Markov (sigma_b, tau)
                             w: the GPS's white error (sigma_w)

A bank of two-state Kalman filters over a fixed grid of (sigma_w, sigma_b, tau, q) hypotheses runs on that
series; each hypothesis is weighted by the likelihood of its innovations (multiple-model adaptive
estimation). The covariance of a hypothesis' filter does not depend on the data, so one covariance serves
both axes, and the whole bank is a handful of numpy operations on arrays of the grid's size per fix.

How a global filter uses it: the bank's estimate of the robot is dead reckoning + o, with the variance of
o's error; on synthetic series its end error is within a few percent of the same bank told the true model (a
bank of one). A global EKF fuses, per fix, the pseudo-measurement that moves its position (mean and
variance) to the bank's (`pseudo_fix`). Nothing about the correlation is then approximated by widening the
fix's covariance, a rule that fits one receiver: it overweights a slow, small bias, which the data cannot
tell from odometry drift, by orders of magnitude, and the filter then ignores a white receiver's fixes.
Pure maths: no clock, no I/O.

Also here, for offline analysis of stationary logs: `structure_function` and `second_difference_sigma`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from roverd.core.ekf import FloatArray

# The grid: white sigmas from a survey receiver's centimetres to a phone's metres, correlated sigmas from
# none to a poor phone's, time constants from seconds to many minutes (Sensors 20(21) 6050 finds the bend of
# civilian receivers' autocorrelation near a minute, with tails of several).
WHITE_SIGMAS_M = (0.05, 0.2, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.5)
BIAS_SIGMAS_M = (0.0, 0.3, 0.7, 1.5, 3.0)
TAUS_S = (10.0, 30.0, 100.0, 300.0)
# Dead reckoning's offset random walk: wheels + IMU drift 0.003-0.009 m^2/s on the simulator's loop
# (docs/fusion.md); a better or worse phone and rover a factor of a few either way.
ODOMETRY_DRIFTS_M2_PER_S = (0.001, 0.004, 0.016)
_UNKNOWN_OFFSET_VAR = 1e6  # dead reckoning's offset before the first fix: unknown (m^2)
_WEIGHT_FLOOR = 1e-6  # no hypothesis' weight falls below this share: the bank stays able to change its mind
MIN_GAIN = 0.02  # the least gain of a pseudo-fix: a filter surer than the bank is still moved to its mean


@dataclass(frozen=True)
class GpsModelParams:
    """The hypothesis grid: GPS white and bias sigmas (m), tau (s), dead reckoning's drift (m^2/s per axis).

    A grid of one is a known receiver and odometry (the benchmark's oracle); bias 0 has no tau.
    """

    white_sigmas_m: tuple[float, ...] = WHITE_SIGMAS_M
    bias_sigmas_m: tuple[float, ...] = BIAS_SIGMAS_M
    taus_s: tuple[float, ...] = TAUS_S
    odometry_drifts_m2_per_s: tuple[float, ...] = ODOMETRY_DRIFTS_M2_PER_S


@dataclass(frozen=True)
class LearnedGpsModel:
    """What the bank has learned: weighted sigmas (m), time constant (s), the likeliest hypothesis, fixes used."""

    white_sigma_m: float
    bias_sigma_m: float
    tau_s: float  # inf when no correlated hypothesis carries weight
    odometry_drift_m2_per_s: float
    best: tuple[float, float, float]  # (white sigma, bias sigma, tau) of the heaviest hypothesis
    best_weight: float
    fixes: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the state document's and `replay --json`'s `gps_model` (an infinite tau as null)."""
        def num(v: float, nd: int) -> float | None:
            return round(v, nd) if math.isfinite(v) else None

        return {"white_sigma_m": round(self.white_sigma_m, 3), "bias_sigma_m": round(self.bias_sigma_m, 3),
                "tau_s": num(self.tau_s, 1), "odometry_drift_m2_per_s": round(self.odometry_drift_m2_per_s, 4),
                "best": [num(self.best[0], 3), num(self.best[1], 3), num(self.best[2], 1)],
                "best_weight": round(self.best_weight, 3), "fixes": self.fixes}


class GpsErrorModel:
    """The multiple-model bank over (white sigma, bias sigma, tau); `fuse` once per fused fix."""

    def __init__(self, params: GpsModelParams | None = None) -> None:
        p = params or GpsModelParams()
        self.p = p
        rows = [(w, b, tau, q) for w in p.white_sigmas_m for b in p.bias_sigmas_m
                for tau in ((math.inf,) if b == 0.0 else p.taus_s) for q in p.odometry_drifts_m2_per_s]
        grid = np.array(rows)
        self._sw2 = grid[:, 0] ** 2
        self._sb2 = grid[:, 1] ** 2
        self._tau = grid[:, 2]
        self._q = grid[:, 3]
        self._grid = grid
        n = len(grid)
        self._logw = np.full(n, -math.log(n))
        # state per hypothesis and axis: o (offset) and b (bias); covariance shared by both axes
        self._o = np.zeros((n, 2))
        self._b = np.zeros((n, 2))
        self._poo = np.full(n, _UNKNOWN_OFFSET_VAR)
        self._pob = np.zeros(n)
        self._pbb = self._sb2.copy()
        self._t: float | None = None
        self.fixes = 0

    @property
    def hypotheses(self) -> int:
        """Size of the bank."""
        return len(self._grid)

    def _weights(self) -> FloatArray:
        w = np.exp(self._logw - self._logw.max())
        out: FloatArray = w / w.sum()
        return out

    def _predict(self, t: float) -> bool:
        if self._t is not None:
            dt = t - self._t
            if dt < 0.0:
                return False  # out of order: the model is a time series
            a = np.exp(-dt / self._tau)  # tau inf: 1 (and no bias to carry)
            self._b *= a[:, None]
            self._pbb = a * a * self._pbb + self._sb2 * (1.0 - a * a)
            self._pob = a * self._pob
            self._poo = self._poo + self._q * dt
        self._t = t
        return True

    def update(self, t: float, d_xy: tuple[float, float]) -> bool:
        """One fix at time t (s): d = fix - dead-reckoned position (m, ENU-parallel axes); False if out of order."""
        if not self._predict(t):
            return False
        d = np.asarray(d_xy, dtype=np.float64)
        y = d[None, :] - self._o - self._b  # (n, 2)
        s = self._poo + 2.0 * self._pob + self._pbb + self._sw2
        if self.fixes > 0:  # the first fix only places the offset: every hypothesis explains it alike
            ll = -0.5 * (np.einsum("ij,ij->i", y, y) / s + 2.0 * np.log(s))
            logw = self._logw + ll
            logw -= logw.max()
            logw -= math.log(float(np.exp(logw).sum()))
            self._logw = np.maximum(logw, math.log(_WEIGHT_FLOOR / len(logw)))
        ko = (self._poo + self._pob) / s
        kb = (self._pob + self._pbb) / s
        self._o += ko[:, None] * y
        self._b += kb[:, None] * y
        # P - K S K' for H = [1 1]
        poo = self._poo - ko * ko * s
        pob = self._pob - ko * kb * s
        pbb = self._pbb - kb * kb * s
        self._poo, self._pob, self._pbb = poo, pob, pbb
        self.fixes += 1
        return True

    def fuse(self, t: float, d_xy: tuple[float, float]) -> tuple[float, float, float]:
        """`update`, then the bank's offset of dead reckoning (m, per axis) and its variance (m^2 per axis).

        Dead reckoning + that offset is the bank's estimate of where the robot is; `pseudo_fix` turns it into
        what a global filter fuses. The variance mixes the hypotheses' (their spread included).
        """
        if not self.update(t, d_xy):
            return math.nan, math.nan, math.inf
        w = self._weights()
        o = w @ self._o
        spread = float(np.dot(w, np.einsum("ij,ij->i", self._o - o, self._o - o))) / 2.0
        return float(o[0]), float(o[1]), float(np.dot(w, self._poo)) + spread

    def begin(self, offset_xy: tuple[float, float], variance_m2: float) -> None:
        """Before the first fix: where a mean of earlier fixes put dead reckoning (m; a datum window, a heading
        fit) and that mean's white-noise variance (m^2), so that the bank does not start from nothing.

        Those fixes carried the bias of their time, which the next fix shares: the mean estimates o + b, so
        per hypothesis o gets variance + sigma_b^2 and a covariance of -sigma_b^2 with b.
        """
        if self.fixes == 0:
            self._o[:] = offset_xy
            self._poo = max(variance_m2, 1e-6) + self._sb2
            self._pob = -self._sb2.copy()
            self._pbb = self._sb2.copy()

    def shift(self) -> None:
        """Dead reckoning's offset is unknown again (the map position was re-seeded)."""
        self._poo = np.full_like(self._poo, _UNKNOWN_OFFSET_VAR)
        self._pob = np.zeros_like(self._pob)

    def offset_variance(self) -> float:
        """The bank's variance of dead reckoning's offset per axis (m^2): the global position's."""
        return float(np.dot(self._weights(), self._poo))

    def learned(self) -> LearnedGpsModel:
        """The weighted model (sigmas as RMS over the weights, tau as a geometric mean over correlated ones)."""
        w = self._weights()
        corr = self._sb2 > 0.0
        wc = w[corr]
        tau = float(np.exp(np.dot(wc, np.log(self._tau[corr])) / wc.sum())) if wc.sum() > 1e-3 else math.inf
        i = int(np.argmax(w))
        g = self._grid[i]
        return LearnedGpsModel(math.sqrt(float(np.dot(w, self._sw2))), math.sqrt(float(np.dot(w, self._sb2))),
                               tau, float(np.exp(np.dot(w, np.log(self._q)))),
                               (float(g[0]), float(g[1]), float(g[2])), float(w[i]), self.fixes)


def pseudo_fix(prior_xy: tuple[float, float], prior_var_m2: float, target_xy: tuple[float, float],
               target_var_m2: float) -> tuple[float, float, float, float]:
    """(x, y, variance, prior variance) of the measurement that moves a filter at prior to target.

    With gain K = 1 - target_var / prior_var a measurement z of variance prior_var (1 - K) / K takes the
    filter's variance to target_var, and z = prior + (target - prior) / K its mean to target. A filter surer
    than target_var / (1 - MIN_GAIN) must first have its position variance raised to that (the fourth value:
    covariance inflation; a measurement cannot add uncertainty), then K = MIN_GAIN.
    """
    prior = max(prior_var_m2, target_var_m2 / (1.0 - MIN_GAIN))
    gain = min(1.0 - target_var_m2 / prior, 1.0 - 1e-9)
    px, py = prior_xy
    tx, ty = target_xy
    return px + (tx - px) / gain, py + (ty - py) / gain, prior * (1.0 - gain) / gain, prior


def structure_function(xy: FloatArray, max_lag: int) -> FloatArray:
    """Half the mean squared change per axis over lags 1..max_lag samples: sigma_w^2 + sigma_b^2 (1 - e^-L/tau).

    xy: (N, 2) positions (m) of a receiver standing still, at a steady rate; returns (max_lag,) m^2.
    """
    x = np.asarray(xy, dtype=np.float64)
    return np.array([0.5 * float(np.mean((x[lag:] - x[:-lag]) ** 2)) for lag in range(1, max_lag + 1)])


def second_difference_sigma(xy: FloatArray) -> float:
    """The white sigma per axis (m) from second differences: var(x[k+1] - 2 x[k] + x[k-1]) = 6 sigma_w^2
    for white noise, and nearly nothing of an error that changes smoothly from fix to fix."""
    x = np.asarray(xy, dtype=np.float64)
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    return math.sqrt(float(np.mean(d2 * d2)) / 6.0)
