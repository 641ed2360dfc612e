"""A GPS error model learned from the data: white noise plus a first-order Gauss-Markov error, estimated online.

Receivers differ by orders of magnitude in how their errors are correlated (a phone's wander over minutes, an
open-sky receiver's nearly white scatter, a u-blox's centimetre-smooth drift), and the reported accuracy (hAcc,
a NavSatFix covariance) says little about that. `GpsErrorModel` learns it from what the fixes do against
dead reckoning: each fix gives d = fix - dead-reckoned position (ENU-parallel, m), per horizontal axis

    d_k = o_k + b_k + w_k,   o: dead reckoning's offset, a random walk (odometry drift)
                             b: the GPS's correlated error, Gauss-Markov (sigma_b, tau)
                             w: the GPS's white error (sigma_w)

A bank of two-state Kalman filters over a fixed grid of (sigma_w, sigma_b, tau) hypotheses runs on that
series; each hypothesis is weighted by the likelihood of its innovations (multiple-model adaptive
estimation). The covariance of a hypothesis' filter does not depend on the data, so one covariance serves
both axes, and the whole bank is a handful of numpy operations on arrays of the grid's size per fix.

`fix_variance(dt)` gives the variance per axis a global filter should give a fix dt after the previous one,
so that its running average of fixes is as uncertain as the learned error makes it: the white part as it is,
the correlated part scaled by (1 + rho) / (1 - rho), rho = exp(-dt / tau) (the variance factor of the mean
of a Gauss-Markov process), averaged over the hypotheses in the log (a geometric mean: the bank's spread is
in orders of magnitude). Pure maths: no clock, no I/O.

Also here, for offline analysis of stationary logs: `structure_function` and `second_difference_sigma`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from roverd.core.ekf import FloatArray

# The grid: white sigmas from a survey receiver's centimetres to a phone's metres, correlated sigmas from
# none to a poor phone's, time constants from seconds to many minutes (Sensors 20(21) 6050 finds the bend of
# civilian receivers' autocorrelation near a minute, with tails of several).
WHITE_SIGMAS_M = (0.05, 0.2, 0.5, 1.0, 2.0, 3.0, 4.5)
BIAS_SIGMAS_M = (0.3, 0.7, 1.5, 3.0)
TAUS_S = (10.0, 30.0, 100.0, 300.0)
_UNKNOWN_OFFSET_VAR = 1e6  # dead reckoning's offset before the first fix: unknown (m^2)
_WEIGHT_FLOOR = 1e-6  # no hypothesis' weight falls below this share: the bank stays able to change its mind


@dataclass(frozen=True)
class GpsModelParams:
    """The hypothesis grid and dead reckoning's drift (m^2/s per axis, a random walk of its offset)."""

    white_sigmas_m: tuple[float, ...] = WHITE_SIGMAS_M
    bias_sigmas_m: tuple[float, ...] = BIAS_SIGMAS_M
    taus_s: tuple[float, ...] = TAUS_S
    # wheels + IMU drift 0.003-0.009 m^2/s on the simulator's loop (docs/fusion.md); the middle of that
    odometry_drift_m2_per_s: float = 0.005
    min_fixes: int = 20  # before this many, fix_variance gives the grid's prior (uniform weights)


@dataclass(frozen=True)
class LearnedGpsModel:
    """What the bank has learned: weighted sigmas (m), time constant (s), the likeliest hypothesis, fixes used."""

    white_sigma_m: float
    bias_sigma_m: float
    tau_s: float
    best: tuple[float, float, float]  # (white sigma, bias sigma, tau) of the heaviest hypothesis
    best_weight: float
    fixes: int

    def as_dict(self) -> dict[str, float | int | list[float]]:
        """JSON-ready: the state document's and `replay --json`'s `gps_model`."""
        return {"white_sigma_m": round(self.white_sigma_m, 3), "bias_sigma_m": round(self.bias_sigma_m, 3),
                "tau_s": round(self.tau_s, 1), "best": [round(v, 3) for v in self.best],
                "best_weight": round(self.best_weight, 3), "fixes": self.fixes}


class GpsErrorModel:
    """The multiple-model bank over (white sigma, bias sigma, tau); `update` once per fused fix."""

    def __init__(self, params: GpsModelParams | None = None) -> None:
        p = params or GpsModelParams()
        self.p = p
        rows = [(w, 0.0, math.inf) for w in p.white_sigmas_m]  # no correlated part: tau does not matter
        rows += [(w, b, tau) for w in p.white_sigmas_m for b in p.bias_sigmas_m for tau in p.taus_s]
        grid = np.array(rows)
        self._sw2 = grid[:, 0] ** 2
        self._sb2 = grid[:, 1] ** 2
        self._tau = grid[:, 2]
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

    def update(self, t: float, d_xy: tuple[float, float]) -> None:
        """One fix at time t (s): d = fix - dead-reckoned position (m, east and north or any ENU-parallel axes)."""
        if self._t is not None:
            dt = t - self._t
            if dt < 0.0:
                return  # out of order: the model is a time series
            with np.errstate(divide="ignore", invalid="ignore"):
                a = np.where(np.isfinite(self._tau), np.exp(-dt / self._tau), 1.0)
            self._b *= a[:, None]
            self._pbb = a * a * self._pbb + self._sb2 * (1.0 - a * a)
            self._pob = a * self._pob
            self._poo = self._poo + self.p.odometry_drift_m2_per_s * dt
        self._t = t
        d = np.asarray(d_xy, dtype=np.float64)
        y = d[None, :] - self._o - self._b  # (n, 2)
        s = self._poo + 2.0 * self._pob + self._pbb + self._sw2
        if self.fixes > 0:  # the first fix only places the offset: every hypothesis explains it alike
            ll = -0.5 * (np.einsum("ij,ij->i", y, y) / s + 2.0 * np.log(s))
            logw = self._logw + ll
            logw -= logw.max()
            logw -= math.log(np.exp(logw).sum())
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

    def shift(self) -> None:
        """Dead reckoning's offset is unknown again (the map position was re-seeded)."""
        self._poo = np.full_like(self._poo, _UNKNOWN_OFFSET_VAR)
        self._pob = np.zeros_like(self._pob)

    def fix_variance(self, dt_s: float | None) -> float:
        """Variance per axis (m^2) for a fix dt_s after the previous fused one (None: the first)."""
        w = self._weights() if self.fixes >= self.p.min_fixes else np.full(len(self._grid), 1.0 / len(self._grid))
        if dt_s is None:
            factor = np.ones(len(self._grid))
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.where(np.isfinite(self._tau), np.exp(-max(dt_s, 0.0) / self._tau), 0.0)
            factor = (1.0 + rho) / np.maximum(1.0 - rho, 1e-12)
        var = self._sw2 + self._sb2 * factor
        return float(np.exp(np.dot(w, np.log(var))))

    def learned(self) -> LearnedGpsModel:
        """The weighted model (sigmas as RMS over the weights, tau as a geometric mean over correlated ones)."""
        w = self._weights()
        corr = self._sb2 > 0.0
        wc = w[corr]
        tau = float(np.exp(np.dot(wc, np.log(self._tau[corr])) / wc.sum())) if wc.sum() > 0 else math.inf
        i = int(np.argmax(w))
        g = self._grid[i]
        return LearnedGpsModel(math.sqrt(float(np.dot(w, self._sw2))), math.sqrt(float(np.dot(w, self._sb2))),
                               tau, (float(g[0]), float(g[1]), float(g[2])), float(w[i]), self.fixes)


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
