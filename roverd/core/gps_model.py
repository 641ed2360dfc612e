"""A GPS error model learned from the data: white noise plus a first-order Gauss-Markov error, estimated online.

Receivers differ by orders of magnitude in how their errors are correlated (a phone's wander over minutes, an
open-sky receiver's nearly white scatter, a u-blox's centimetre-smooth drift), and the reported accuracy (hAcc,
a NavSatFix covariance) says little about that. `GpsErrorModel` learns it from what the fixes do against
dead reckoning: each fix gives d = fix - dead-reckoned position (ENU-parallel, m), per horizontal axis

    d_k = o_k + b_k + w_k,   o: dead reckoning's offset, a random walk (odometry drift, q)
                             b: the GPS's correlated error, Gauss-Markov (sigma_b, tau)
                             w: the GPS's white error (sigma_w)

A bank of Kalman filters over a fixed grid of (sigma_w, sigma_b, tau, q, sigma_h, tau_h) hypotheses runs on
that series; each hypothesis is weighted by the likelihood of its innovations (multiple-model adaptive
estimation). Once the heading is known (`begin_heading`) each filter also estimates the heading's error,
which turns every dead-reckoned step (o grows by delta J step), and the caller turns its heading by the
bank's estimate (`take_heading`). The heading's error is a constant c (what the alignment got wrong) plus a
first-order Gauss-Markov part m (sigma_h, tau_h: a compass disturbed by the motors or by the ground's
magnetic field as the robot moves), and its size and time constant are learned like the GPS error's. The
whole bank is a few dozen numpy operations on arrays of the grid's size per fix.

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

# The grid, from receivers rather than from any simulator. White sigmas from a u-blox's centimetres (the
# NEO-M8N log in ../shared/data: 1-3 cm from second differences) to a poor phone's 4.5 m, spaced by about 3
# below a metre and 1.5-2 above. Correlated sigmas from none to a poor phone's 4 m, spaced by about 2 (the
# same log's 0.83 m^2 per axis of change over 11 s is a bias of 1.6-2.8 m for a tau of 30-100 s). Time
# constants spaced by 2 about a minute, where Sensors 20(21) 6050 finds the bend of civilian receivers'
# autocorrelation, to 5 minutes for its tails: a sigma and tau hypothesis of the same sigma^2 / tau look
# alike over seconds, and with taus 3x apart a 60-s receiver was learned as 1.5 m / 30 s.
WHITE_SIGMAS_M = (0.02, 0.07, 0.2, 0.5, 1.0, 2.0, 3.0, 4.5)
BIAS_SIGMAS_M = (0.0, 0.4, 0.9, 2.0, 4.0)
TAUS_S = (15.0, 30.0, 60.0, 120.0, 300.0)
# The heading's Gauss-Markov error once the heading is known, beside the alignment's constant error: none
# (sigma 0), 1 or 3 degrees, changing over half a minute (the ground's and the chassis' field as the robot
# moves at walking pace) or five (temperature, the motors' steady field); a steady drift of the compass is
# followed as a slow Gauss-Markov error. No recording with a true heading is at hand: these bracket, by
# factors of 3 and 10, the few degrees that phones' compasses wander, and are not measured values. With 1.5
# and 5 degrees the bank took a constant heading error on a circle for a wandering one and ended 30 % further
# from the truth than without any heading state (tests/test_gps_model.py allows 25 %).
HEADING_SIGMAS_RAD = (0.0, math.radians(1.0), math.radians(3.0))
HEADING_TAUS_S = (30.0, 300.0)
# Dead reckoning's offset random walk: wheels + IMU drift 0.003-0.009 m^2/s on the simulator's loop
# (docs/fusion.md); a better or worse phone and rover a factor of a few either way.
ODOMETRY_DRIFTS_M2_PER_S = (0.001, 0.004, 0.016)
_UNKNOWN_OFFSET_VAR = 1e6  # dead reckoning's offset before the first fix: unknown (m^2)
_WEIGHT_FLOOR = 1e-6  # no hypothesis' weight falls below this share: the bank stays able to change its mind
MIN_GAIN = 0.02  # the least gain of a pseudo-fix: a filter surer than the bank is still moved to its mean


@dataclass(frozen=True)
class GpsModelParams:
    """The hypothesis grid: GPS white and bias sigmas (m), tau (s), dead reckoning's drift (m^2/s per axis),
    and the heading's Gauss-Markov error (sigma, rad; tau, s).

    A grid of one is a known receiver and odometry (the benchmark's oracle); bias 0 has no tau, nor does a
    heading sigma of 0.
    """

    white_sigmas_m: tuple[float, ...] = WHITE_SIGMAS_M
    bias_sigmas_m: tuple[float, ...] = BIAS_SIGMAS_M
    taus_s: tuple[float, ...] = TAUS_S
    odometry_drifts_m2_per_s: tuple[float, ...] = ODOMETRY_DRIFTS_M2_PER_S
    heading_sigmas_rad: tuple[float, ...] = HEADING_SIGMAS_RAD
    heading_taus_s: tuple[float, ...] = HEADING_TAUS_S


@dataclass(frozen=True)
class LearnedGpsModel:
    """What the bank has learned: weighted sigmas (m), time constant (s), the likeliest hypothesis, fixes used,
    and the heading's Gauss-Markov error (sigma, rad; tau, s)."""

    white_sigma_m: float
    bias_sigma_m: float
    tau_s: float  # inf when no correlated hypothesis carries weight
    odometry_drift_m2_per_s: float
    best: tuple[float, float, float]  # (white sigma, bias sigma, tau) of the heaviest hypothesis
    best_weight: float
    fixes: int
    heading_sigma_rad: float = 0.0
    heading_tau_s: float = math.inf  # inf when no hypothesis with a heading error carries weight

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the state document's and `replay --json`'s `gps_model` (an infinite tau as null)."""
        def num(v: float, nd: int) -> float | None:
            return round(v, nd) if math.isfinite(v) else None

        return {"white_sigma_m": round(self.white_sigma_m, 3), "bias_sigma_m": round(self.bias_sigma_m, 3),
                "tau_s": num(self.tau_s, 1), "odometry_drift_m2_per_s": round(self.odometry_drift_m2_per_s, 4),
                "best": [num(self.best[0], 3), num(self.best[1], 3), num(self.best[2], 1)],
                "best_weight": round(self.best_weight, 3), "fixes": self.fixes,
                "heading_sigma_deg": round(math.degrees(self.heading_sigma_rad), 2),
                "heading_tau_s": num(self.heading_tau_s, 1)}


# state indices: dead reckoning's offset o, the GPS bias b, the heading's constant error c and its
# Gauss-Markov part m
_OX, _OY, _BX, _BY, _C, _M = range(6)
_N_STATES = 6
_UPPER_ROW, _UPPER_COL = np.triu_indices(_N_STATES)
_UPPER = _UPPER_ROW * _N_STATES + _UPPER_COL  # flat indices of the upper triangle and of its mirror
_LOWER = _UPPER_COL * _N_STATES + _UPPER_ROW


class GpsErrorModel:
    """The multiple-model bank over (white sigma, bias sigma, tau, q, heading sigma, heading tau); `fuse` once
    per fused fix.

    Each hypothesis' filter has six states: dead reckoning's offset o (x, y), the GPS bias b (x, y) and, once
    `begin_heading` turns them on, the heading's error: a constant c (rad) and a Gauss-Markov part m (rad).
    A heading that is e = c + m - (the corrections already applied, `take_heading`) off turns every
    dead-reckoned step: o grows by e J (step) between fixes, J the 90-degree rotation. Without them (their
    variances 0) the axes are independent and the filter is the two-state one per axis.
    """

    def __init__(self, params: GpsModelParams | None = None) -> None:
        p = params or GpsModelParams()
        self.p = p
        heading = [(sh, th) for sh in p.heading_sigmas_rad
                   for th in ((math.inf,) if sh == 0.0 else p.heading_taus_s)]
        rows = [(w, b, tau, q, sh, th) for w in p.white_sigmas_m for b in p.bias_sigmas_m
                for tau in ((math.inf,) if b == 0.0 else p.taus_s) for q in p.odometry_drifts_m2_per_s
                for sh, th in heading]
        grid = np.array(rows)
        self._sw2 = grid[:, 0] ** 2
        self._sb2 = grid[:, 1] ** 2
        self._tau = grid[:, 2]
        self._q = grid[:, 3]
        self._sh2 = grid[:, 4] ** 2
        self._tau_h = grid[:, 5]
        self._grid = grid
        n = len(grid)
        self._logw = np.full(n, -math.log(n))
        self._w: FloatArray | None = None  # the normalised weights, once asked for since the last fix
        # state per hypothesis; hypotheses last (vector operations over the bank per element of the small
        # matrices)
        self._x = np.zeros((_N_STATES, n))
        self._p = np.zeros((_N_STATES, _N_STATES, n))
        self._p[_OX, _OX] = self._p[_OY, _OY] = _UNKNOWN_OFFSET_VAR
        self._work = np.empty((_N_STATES, n))  # the update's buffer
        self._p[_BX, _BX] = self._p[_BY, _BY] = self._sb2
        self._t: float | None = None
        self._dr: tuple[float, float] | None = None  # dead reckoning at the last fix (m), for its steps
        self._applied = 0.0  # the heading corrections the caller has taken so far (rad)
        self.heading_on = False
        self.fixes = 0

    @property
    def hypotheses(self) -> int:
        """Size of the bank."""
        return len(self._grid)

    def _weights(self) -> FloatArray:
        if self._w is None:
            w = np.exp(self._logw - self._logw.max())
            self._w = w / w.sum()
        return self._w

    def _predict(self, t: float, dr_xy: tuple[float, float] | None) -> bool:
        if self._t is not None:
            dt = t - self._t
            if dt < 0.0:
                return False  # out of order: the model is a time series
            x, p = self._x, self._p
            if self.heading_on and dr_xy is not None and self._dr is not None:
                # o += (c + m - applied) J step, with the heading's error of the step's start:
                # F = I + e_o (J step) (e_c + e_m)'
                jx, jy = -(dr_xy[1] - self._dr[1]), dr_xy[0] - self._dr[0]
                e = x[_C] + x[_M] - self._applied
                x[_OX] += jx * e
                x[_OY] += jy * e
                h = p[_C] + p[_M]  # rows c + m: (6, n)
                p[_OX] += jx * h
                p[_OY] += jy * h
                hc = p[:, _C] + p[:, _M]  # columns, after the rows changed
                p[:, _OX] += jx * hc
                p[:, _OY] += jy * hc
                ah = np.exp(-dt / self._tau_h)  # tau inf (no heading error of this kind): 1, variance 0
                x[_M] *= ah
                p[_M] *= ah
                p[:, _M] *= ah
                p[_M, _M] += self._sh2 * (1.0 - ah * ah)
            a = np.exp(-dt / self._tau)  # tau inf: 1 (and no bias to carry)
            x[_BX:_BY + 1] *= a
            p[_BX:_BY + 1] *= a
            p[:, _BX:_BY + 1] *= a
            grow = self._q * dt
            p[_OX, _OX] += grow
            p[_OY, _OY] += grow
            fill = self._sb2 * (1.0 - a * a)
            p[_BX, _BX] += fill
            p[_BY, _BY] += fill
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
        y0 = d_xy[0] - x[_OX] - x[_BX]
        y1 = d_xy[1] - x[_OY] - x[_BY]
        ph = p[:, 0:2] + p[:, 2:4]  # P H' (6, 2, n) for H = [I I 0 0]
        s00 = ph[_OX, 0] + ph[_BX, 0] + self._sw2
        s11 = ph[_OY, 1] + ph[_BY, 1] + self._sw2
        s01 = ph[_OX, 1] + ph[_BX, 1]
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
        # P - K (P H')' with K = P H' S^-1, on the upper triangle and mirrored: kept exactly symmetric
        # (through the heading's coupling round-off otherwise grows into a covariance that is no longer
        # positive, seen in low-noise hypotheses), and half the work
        ph0, ph1 = np.ascontiguousarray(ph[:, 0]), np.ascontiguousarray(ph[:, 1])
        k0 = ph0 * i00 + ph1 * i01
        k1 = ph0 * i01 + ph1 * i11
        # row by row on the upper triangle, mirrored: exactly symmetric (through the heading's coupling
        # round-off otherwise grows into a covariance that is no longer positive, seen in low-noise
        # hypotheses), and the temporaries stay small (the bank's whole covariance does not fit a cache)
        buf = self._work
        for i in range(_N_STATES):
            row = buf[i:]
            np.multiply(k0[i], ph0[i:], out=row)
            row += k1[i] * ph1[i:]
            p[i, i:] -= row
            p[i + 1:, i] = p[i, i + 1:]
        self._w = None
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

    def begin_heading(self, variance_rad2: float, lever_xy: tuple[float, float] = (0.0, 0.0)) -> None:
        """Estimate the heading's error too, from now: the alignment's variance (rad^2) and lever.

        The constant part c starts with that variance; the Gauss-Markov part m with its hypothesis' own
        (sigma_h^2: the compass's disturbance now is as likely as at any time). lever_xy (m): the robot's
        position now against the point the heading was fitted about (the centroid of an alignment's fixes):
        a heading error c has put the estimate c J lever off, so o's error is correlated with c's by that.
        Call after `begin` (the first fix's offset) or later.
        """
        p = self._p
        jl = np.array([-lever_xy[1], lever_xy[0]])
        for i in (_C, _M):
            p[i] = 0.0
            p[:, i] = 0.0
        p[_C, _C] = variance_rad2
        p[_M, _M] = self._sh2
        p[0:2, _C] = p[_C, 0:2] = variance_rad2 * jl[:, None]
        p[0:2, 0:2] += variance_rad2 * np.outer(jl, jl)[:, :, None]
        self._x[_C] = self._x[_M] = 0.0
        self._applied = 0.0
        self.heading_on = True

    def take_heading(self) -> tuple[float, float]:
        """The bank's heading correction since the last call (rad, weighted over the hypotheses) and the
        variance of the heading's error (rad^2).

        The caller turns dead reckoning by it from now on; the bank counts it as applied, so each
        hypothesis' heading error left is c + m minus all that was applied.
        """
        if not self.heading_on:
            return 0.0, 0.0
        w = self._weights()
        total = self._x[_C] + self._x[_M]
        mean = float(w @ total)
        p = self._p
        var = float(w @ (p[_C, _C] + 2.0 * p[_C, _M] + p[_M, _M] + (total - mean) ** 2))
        delta = mean - self._applied
        self._applied = mean
        return delta, var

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
        """The weighted model (sigmas as RMS over the weights, taus as geometric means over the hypotheses
        that have them)."""
        w = self._weights()

        def tau_of(has: np.ndarray, taus: FloatArray) -> float:
            wc = w[has]
            return float(np.exp(np.dot(wc, np.log(taus[has])) / wc.sum())) if wc.sum() > 1e-3 else math.inf

        i = int(np.argmax(w))
        g = self._grid[i]
        return LearnedGpsModel(math.sqrt(float(np.dot(w, self._sw2))), math.sqrt(float(np.dot(w, self._sb2))),
                               tau_of(self._sb2 > 0.0, self._tau), float(np.exp(np.dot(w, np.log(self._q)))),
                               (float(g[0]), float(g[1]), float(g[2])), float(w[i]), self.fixes,
                               math.sqrt(float(np.dot(w, self._sh2))), tau_of(self._sh2 > 0.0, self._tau_h))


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
