"""A GPS error model learned from the data: white noise plus a first-order Gauss-Markov error, estimated online.

Receivers differ by orders of magnitude in how their errors are correlated (a phone's wander over minutes, an
open-sky receiver's nearly white scatter, a u-blox's centimetre-smooth drift), and the reported accuracy (hAcc,
a NavSatFix covariance) says little about that. `GpsErrorModel` learns it from what the fixes do against
dead reckoning: each fix gives d = fix - dead-reckoned position (ENU-parallel, m), per horizontal axis

    d_k = o_k + b_k + w_k,   o: dead reckoning's offset, a random walk (odometry drift, q)
                             b: the GPS's correlated error, Gauss-Markov (sigma_b, tau)
                             w: the GPS's white error (sigma_w)

A bank of Kalman filters over a fixed grid of (sigma_w, sigma_b, tau, q) hypotheses runs on that series;
each hypothesis is weighted by the likelihood of its innovations (multiple-model adaptive estimation). Once
the heading is known (`begin_heading`) each filter also estimates the heading's error delta, which turns
every dead-reckoned step (o grows by delta J step), and the caller turns its heading by the bank's estimate
(`take_heading`). The whole bank is a few dozen numpy operations on arrays of the grid's size per fix.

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
    """The multiple-model bank over (white sigma, bias sigma, tau, q); `fuse` once per fused fix.

    Each hypothesis' filter has five states: dead reckoning's offset o (x, y), the GPS bias b (x, y) and,
    once `begin_heading` turns it on, the error delta (rad) of the heading dead reckoning is integrated
    with. A heading that is delta off turns every dead-reckoned step: o then grows by delta J (step), J the
    90-degree rotation, between fixes. Without it (delta's variance 0) the axes are independent and the
    filter is the two-state one per axis.
    """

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
        # state per hypothesis: o (x, y), b (x, y), heading error delta; hypotheses last (vector operations
        # over the bank per element of the small matrices)
        self._x = np.zeros((5, n))
        self._p = np.zeros((5, 5, n))
        self._p[0, 0] = self._p[1, 1] = _UNKNOWN_OFFSET_VAR
        self._p[2, 2] = self._p[3, 3] = self._sb2
        self._t: float | None = None
        self._dr: tuple[float, float] | None = None  # dead reckoning at the last fix (m), for its steps
        self._heading_q = 0.0  # delta's random walk (rad^2/s); 0 with the heading state off
        self.heading_on = False
        self.fixes = 0

    @property
    def hypotheses(self) -> int:
        """Size of the bank."""
        return len(self._grid)

    def _weights(self) -> FloatArray:
        w = np.exp(self._logw - self._logw.max())
        out: FloatArray = w / w.sum()
        return out

    def _predict(self, t: float, dr_xy: tuple[float, float] | None) -> bool:
        if self._t is not None:
            dt = t - self._t
            if dt < 0.0:
                return False  # out of order: the model is a time series
            a = np.exp(-dt / self._tau)  # tau inf: 1 (and no bias to carry)
            x, p = self._x, self._p
            x[2:4] *= a
            p[2:4] *= a
            p[:, 2:4] *= a
            if self.heading_on and dr_xy is not None and self._dr is not None:
                # o += delta J step: F = I + e_o (J step) e_delta'
                jx, jy = -(dr_xy[1] - self._dr[1]), dr_xy[0] - self._dr[0]
                x[0] += jx * x[4]
                x[1] += jy * x[4]
                p[0] += jx * p[4]
                p[1] += jy * p[4]
                p[:, 0] += jx * p[:, 4]
                p[:, 1] += jy * p[:, 4]
                p[4, 4] += self._heading_q * dt
            grow = self._q * dt
            p[0, 0] += grow
            p[1, 1] += grow
            fill = self._sb2 * (1.0 - a * a)
            p[2, 2] += fill
            p[3, 3] += fill
        self._t = t
        if dr_xy is not None:
            self._dr = dr_xy
        return True

    def update(self, t: float, d_xy: tuple[float, float], dr_xy: tuple[float, float] | None = None) -> bool:
        """One fix at time t (s): d = fix - dead-reckoned position (m, ENU-parallel axes), dr_xy that dead
        reckoning (m; its step since the last fix feeds the heading state); False if out of order."""
        if not self._predict(t, dr_xy):
            return False
        x, p = self._x, self._p
        y0 = d_xy[0] - x[0] - x[2]
        y1 = d_xy[1] - x[1] - x[3]
        ph = p[:, 0:2] + p[:, 2:4]  # P H' (5, 2, n) for H = [I I 0]
        s00 = ph[0, 0] + ph[2, 0] + self._sw2
        s11 = ph[1, 1] + ph[3, 1] + self._sw2
        s01 = ph[0, 1] + ph[2, 1]
        det = s00 * s11 - s01 * s01
        # S^-1 y and S^-1 as (2, n) and its three elements
        i00, i11, i01 = s11 / det, s00 / det, -s01 / det
        v0 = i00 * y0 + i01 * y1
        v1 = i01 * y0 + i11 * y1
        if self.fixes > 0:  # the first fix only places the offset: every hypothesis explains it alike
            ll = -0.5 * (y0 * v0 + y1 * v1 + np.log(det))
            logw = self._logw + ll
            logw -= logw.max()
            logw -= math.log(float(np.exp(logw).sum()))
            self._logw = np.maximum(logw, math.log(_WEIGHT_FLOOR / len(logw)))
        x += ph[:, 0] * v0 + ph[:, 1] * v1
        # P - K (P H')' with K = P H' S^-1
        k0 = ph[:, 0] * i00 + ph[:, 1] * i01
        k1 = ph[:, 0] * i01 + ph[:, 1] * i11
        p -= k0[:, None] * ph[None, :, 0] + k1[:, None] * ph[None, :, 1]
        # kept symmetric: through the heading's coupling round-off otherwise grows into a covariance that
        # is no longer positive (seen in low-noise hypotheses)
        p += p.transpose(1, 0, 2)
        p *= 0.5
        self.fixes += 1
        return True

    def fuse(self, t: float, d_xy: tuple[float, float],
             dr_xy: tuple[float, float] | None = None) -> tuple[float, float, float]:
        """`update`, then the bank's offset of dead reckoning (m, per axis) and its variance (m^2 per axis).

        Dead reckoning + that offset is the bank's estimate of where the robot is; `pseudo_fix` turns it into
        what a global filter fuses. The variance mixes the hypotheses' (their spread included).
        """
        if not self.update(t, d_xy, dr_xy):
            return math.nan, math.nan, math.inf
        w = self._weights()
        oo = self._x[0:2]
        o = oo @ w
        spread = float(np.dot(w, (oo[0] - o[0]) ** 2 + (oo[1] - o[1]) ** 2)) / 2.0
        return float(o[0]), float(o[1]), self.offset_variance() + spread

    def begin(self, offset_xy: tuple[float, float], variance_m2: float) -> None:
        """Before the first fix: where a mean of earlier fixes put dead reckoning (m; a datum window, a heading
        fit) and that mean's white-noise variance (m^2), so that the bank does not start from nothing.

        Those fixes carried the bias of their time, which the next fix shares: the mean estimates o + b, so
        per hypothesis o gets variance + sigma_b^2 and a covariance of -sigma_b^2 with b.
        """
        if self.fixes == 0:
            x, p = self._x, self._p
            x[0], x[1] = offset_xy
            p[0:4, 0:4] = 0.0
            for i in (0, 1):
                p[i, i] = max(variance_m2, 1e-6) + self._sb2
                p[i, i + 2] = p[i + 2, i] = -self._sb2
                p[i + 2, i + 2] = self._sb2

    def begin_heading(self, variance_rad2: float, drift_rad2_per_s: float,
                      lever_xy: tuple[float, float] = (0.0, 0.0)) -> None:
        """Estimate the heading's error too, from now: its variance (rad^2), random walk (rad^2/s) and lever.

        lever_xy (m): the robot's position now against the point the heading was fitted about (the centroid
        of an alignment's fixes): a heading error delta has put the estimate delta J lever off, so o's
        error is correlated with delta's by that. Call after `begin` (the first fix's offset) or later.
        """
        p = self._p
        jl = np.array([-lever_xy[1], lever_xy[0]])
        p[4] = 0.0
        p[:, 4] = 0.0
        p[4, 4] = variance_rad2
        p[0:2, 4] = p[4, 0:2] = variance_rad2 * jl[:, None]
        p[0:2, 0:2] += variance_rad2 * np.outer(jl, jl)[:, :, None]
        self._x[4] = 0.0
        self._heading_q = drift_rad2_per_s
        self.heading_on = True

    def take_heading(self) -> tuple[float, float]:
        """The bank's heading correction (rad, weighted over the hypotheses) and its variance (rad^2).

        The caller turns dead reckoning by it from now on; every hypothesis' delta is re-centred by it
        (each is then the error left after the correction), to first order the same model.
        """
        if not self.heading_on:
            return 0.0, 0.0
        w = self._weights()
        delta = self._x[4]
        mean = float(w @ delta)
        var = float(w @ (self._p[4, 4] + (delta - mean) ** 2))
        self._x[4] -= mean
        return mean, var

    def shift(self) -> None:
        """Dead reckoning's offset is unknown again (the map position was re-seeded)."""
        p = self._p
        p[0:2] = 0.0
        p[:, 0:2] = 0.0
        p[0, 0] = p[1, 1] = _UNKNOWN_OFFSET_VAR

    def offset_variance(self) -> float:
        """The bank's variance of dead reckoning's offset per axis (m^2): the global position's."""
        return float(np.dot(self._weights(), 0.5 * (self._p[0, 0] + self._p[1, 1])))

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
