"""Heading alignment from motion: the rotation from an IMU's yaw reference to ENU, from GPS against odometry.

A phone's rotation vector is often not ENU (mounted sideways, magnetic declination, motors next to it), and a
wrong heading turns every GPS fix the map filter fuses. The aligner dead-reckons the robot in the IMU's own yaw
reference (forward speed turned by the IMU yaw) and fits, over a sliding window of travelled distance, the
rotation and translation that carry that track onto the GPS fixes (2D least squares: the rotation has a
closed form, the angle of sum(p x g), sum(p . g) over the centred tracks). That is the maximum-likelihood
offset for white GPS noise over every angle at once, so there is no bank of hypotheses to discretise or prune
(ArduPilot's EKF-GSF needs one because it sees only velocity innovations, one at a time); a second pass
without the fixes far from the first fit refuses outliers. The window follows a slowly drifting offset. The
configured offset is a prior: either right (Gaussian about it) or not (any angle), whichever the fit favours.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

# The median of the length of a 2D residual with per-axis sigma s is s * sqrt(2 ln 2).
_MEDIAN_NORM = math.sqrt(2.0 * math.log(2.0))
# After alignment the offset only drifts: refit once per this much travel, not at every fix (cost).
_REFIT_EVERY_M = 0.5
_MIN_POINTS = 8
# 1.5 m of Gauss-Markov GPS bias (tau 100 s) changes by about a metre over a 40 m window at walking pace:
# about 3 degrees of rotation between its two halves.
_FIT_FLOOR_RAD = 0.05


def wrap(angle_rad: float) -> float:
    """An angle in [-pi, pi) (rad)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class RotationFit:
    """A 2D fit g = R(angle) p + t: angle and its sigma (rad), translation (m), per-axis residual sigma (m)."""

    angle_rad: float
    sigma_rad: float
    tx_m: float
    ty_m: float
    residual_sigma_m: float
    inliers: int
    cx_m: float = 0.0  # the fixes' centroid (m): the point the fit pivots about
    cy_m: float = 0.0


def _fit_once(p: np.ndarray, g: np.ndarray) -> RotationFit | None:
    n = len(p)
    if n < 3:
        return None
    pm, gm = p.mean(axis=0), g.mean(axis=0)
    pc, gc = p - pm, g - gm
    spread = float(np.einsum("ij,ij->", pc, pc))
    if spread <= 1e-9:
        return None
    # argmin_angle sum |gc - R pc|^2: tan(angle) = sum(pc x gc) / sum(pc . gc)
    cross = float(np.sum(pc[:, 0] * gc[:, 1] - pc[:, 1] * gc[:, 0]))
    dot = float(np.einsum("ij,ij->", pc, gc))
    angle = math.atan2(cross, dot)
    c, s = math.cos(angle), math.sin(angle)
    tx = float(gm[0] - (c * pm[0] - s * pm[1]))
    ty = float(gm[1] - (s * pm[0] + c * pm[1]))
    rx = g[:, 0] - (c * p[:, 0] - s * p[:, 1]) - tx
    ry = g[:, 1] - (s * p[:, 0] + c * p[:, 1]) - ty
    # 3 parameters (angle, tx, ty) from 2n values
    sigma = math.sqrt(float(np.sum(rx * rx + ry * ry)) / max(2 * n - 3, 1))
    # var(angle) = sigma^2 / sum |pc|^2 (Gauss-Newton at the optimum)
    return RotationFit(angle, sigma / math.sqrt(spread), tx, ty, sigma, n, float(gm[0]), float(gm[1]))


def fit_rotation(p: np.ndarray, g: np.ndarray, outlier_sigmas: float = 3.5) -> RotationFit | None:
    """Least-squares rotation + translation carrying track p (N x 2, m) onto g (N x 2, m), outliers refused."""
    first = _fit_once(p, g)
    if first is None:
        return None
    c, s = math.cos(first.angle_rad), math.sin(first.angle_rad)
    rx = g[:, 0] - (c * p[:, 0] - s * p[:, 1]) - first.tx_m
    ry = g[:, 1] - (s * p[:, 0] + c * p[:, 1]) - first.ty_m
    norm = np.hypot(rx, ry)
    # a robust scale: the least-squares sigma itself is inflated by the outliers it should find
    robust = float(np.median(norm)) / _MEDIAN_NORM
    keep = norm <= outlier_sigmas * max(robust, 1e-3)
    if int(np.count_nonzero(keep)) == len(p) or int(np.count_nonzero(keep)) < 3:
        return first
    return _fit_once(p[keep], g[keep]) or first


@dataclass(frozen=True)
class YawAlignParams:
    """Prior offset (rad, IMU yaw + offset = ENU yaw) and its sigma; the window and when to call it known."""

    prior_rad: float = 0.0
    prior_sigma_rad: float = 0.05  # the configured offset's accuracy when it is right
    prior_probability: float = 0.5  # that it is right; 1: taken as true from the start; 0: any offset
    window_m: float = 40.0  # fit over the fixes of the last this many metres travelled
    min_distance_m: float = 25.0  # travel needed in the window before the fit can decide
    aligned_sigma_rad: float = 0.05  # the offset is known once its sigma is below this
    spacing_m: float = 0.1  # a fix is kept only this far from the last one kept (standing still adds none)
    # random walk of the known offset while the window's fits track it (without a GPS error model; with one,
    # its bank owns the offset and learns the heading's error: core/gps_model.py)
    drift_rad_per_sqrt_s: float = math.radians(1.0) / math.sqrt(60.0)


class YawAligner:
    """Estimates the offset from IMU yaw to ENU yaw from odometry (add_motion) and fixes (add_fix)."""

    def __init__(self, params: YawAlignParams) -> None:
        self.p = params
        self._x = 0.0  # dead reckoning in the IMU's yaw reference (m)
        self._y = 0.0
        self._s = 0.0  # distance travelled (m)
        self._t: float | None = None
        self._v = 0.0
        self._yaw: float | None = None
        self._points: deque[tuple[float, float, float, float, float]] = deque()  # (s, px, py, gx, gy)
        self._last_fit_s = -math.inf
        self.fit: RotationFit | None = None
        self._fit_t: float | None = None
        self.offset_rad = wrap(params.prior_rad)
        self.aligned = params.prior_probability >= 1.0
        self.sigma_rad = params.prior_sigma_rad if self.aligned else math.pi
        # once known: the offset the fits alone follow, and its variance (the prior is applied on top)
        self._track, self._track_var = self.offset_rad, self.sigma_rad**2
        # once something else refines the known offset (`refine`: the GPS model's heading state), the
        # window's fits no longer move it
        self.refined = False

    def add_motion(self, t: float, v_forward_mps: float, yaw_rad: float) -> None:
        """A forward speed (m/s) at time t (s) and the IMU's latest yaw (rad, its own reference)."""
        if self._t is not None and self._yaw is not None and t > self._t:
            # the speed held since the last sample, along the heading of then
            d = self._v * (t - self._t)
            self._x += d * math.cos(self._yaw)
            self._y += d * math.sin(self._yaw)
            self._s += abs(d)
        if self._t is None or t >= self._t:
            self._t, self._v, self._yaw = t, v_forward_mps, yaw_rad

    @property
    def travelled_m(self) -> float:
        """Distance dead-reckoned so far (m)."""
        return self._s

    def add_fix(self, x_m: float, y_m: float) -> bool:
        """A fix in an ENU-parallel frame (m) at the latest motion's time; True when it made the offset known."""
        if self._yaw is None:
            return False
        pts = self._points
        if pts and math.hypot(self._x - pts[-1][1], self._y - pts[-1][2]) < self.p.spacing_m:
            return False
        pts.append((self._s, self._x, self._y, x_m, y_m))
        while pts and pts[0][0] < self._s - self.p.window_m:
            pts.popleft()
        if len(pts) < _MIN_POINTS or pts[-1][0] - pts[0][0] < self.p.min_distance_m:
            return False
        if self.aligned and (self.refined or self._s - self._last_fit_s < _REFIT_EVERY_M):
            return False
        self._last_fit_s = self._s
        a = np.array(pts)
        fit = fit_rotation(a[:, 1:3], a[:, 3:5])
        if fit is None:
            return False
        self.fit = fit
        fit_var = max(fit.sigma_rad, 1e-9) ** 2
        if self.aligned:
            # Tracking a drifting offset: a one-state Kalman filter, random walk between fits. Successive
            # windows share all but _REFIT_EVERY_M of their fixes, so each fit carries only that share of
            # new information: its variance is scaled up by window / refit spacing.
            t = self._t if self._t is not None else 0.0
            dt = max(t - self._fit_t, 0.0) if self._fit_t is not None else 0.0
            self._fit_t = t
            var = self._track_var + self.p.drift_rad_per_sqrt_s**2 * dt
            # A window's fit is no better than the GPS error's wander over it allows (a slowly changing
            # bias looks like a rotation): at least _FIT_FLOOR_RAD, whatever its white residuals say.
            r = max(fit_var, _FIT_FLOOR_RAD**2) * self.p.window_m / _REFIT_EVERY_M
            gain = var / (var + r)
            self._track = wrap(self._track + gain * wrap(fit.angle_rad - self._track))
            self._track_var = (1.0 - gain) * var
            # the prior again: a compass that agrees is the steadier heading (GPS errors wander over minutes)
            self.offset_rad, self.sigma_rad = self._with_prior(self._track, self._track_var)
            return False
        self.offset_rad, self.sigma_rad = self._with_prior(fit.angle_rad, fit_var)
        if self.sigma_rad <= self.p.aligned_sigma_rad:
            self.aligned = True
            self._track, self._track_var = fit.angle_rad, fit_var
            self._fit_t = self._t
            return True
        return False

    def _with_prior(self, fit_rad: float, fit_var: float) -> tuple[float, float]:
        """The fit and the prior as two hypotheses: the configured offset right (Gaussian), or any (uniform).

        The likelier one given the fit wins: a compass that agrees with the fit is averaged with it (it is
        usually the better heading), one that does not is ignored, however far off it is.
        """
        p = self.p
        right = min(max(p.prior_probability, 0.0), 1.0)
        var0 = p.prior_sigma_rad**2
        d = wrap(fit_rad - p.prior_rad)
        like_right = right * math.exp(-0.5 * d * d / (var0 + fit_var)) / math.sqrt(2.0 * math.pi * (var0 + fit_var))
        like_any = (1.0 - right) / (2.0 * math.pi)
        if like_right <= like_any:
            return fit_rad, math.sqrt(fit_var)
        # the product of the two Gaussians
        var = 1.0 / (1.0 / var0 + 1.0 / fit_var)
        return wrap(p.prior_rad + var / fit_var * d), math.sqrt(var)

    def start_variance(self) -> float:
        """The known offset's variance (rad^2) for a filter that refines it from here: the fit's (floored as
        when tracking: a window's fit is no better than the GPS error's wander over it allows) with the
        prior's hypothesis if it agrees; the prior's own when it was taken as true."""
        f = self.fit
        if f is None:
            return self.sigma_rad**2
        _, sigma = self._with_prior(f.angle_rad, max(f.sigma_rad**2, _FIT_FLOOR_RAD**2))
        return sigma * sigma

    def lever_m(self) -> tuple[float, float]:
        """The robot now against the last fit's pivot, the centroid of its fixes (m; 0 without a fit): an
        offset error e puts the fitted position e J lever off."""
        now, f = self.position_now(), self.fit
        if now is None or f is None:
            return 0.0, 0.0
        return now[0] - f.cx_m, now[1] - f.cy_m

    def refine(self, delta_rad: float, variance_rad2: float) -> None:
        """Turn the known offset by delta (rad) with this variance (rad^2): another estimator owns it now."""
        self.refined = True
        self.offset_rad = wrap(self.offset_rad + delta_rad)
        self.sigma_rad = math.sqrt(max(variance_rad2, 0.0))
        self._track, self._track_var = self.offset_rad, variance_rad2

    def position_now(self) -> tuple[float, float] | None:
        """Where the last fit puts the robot now, in the fixes' frame (m); None before a fit."""
        f = self.fit
        if f is None:
            return None
        c, s = math.cos(f.angle_rad), math.sin(f.angle_rad)
        return c * self._x - s * self._y + f.tx_m, s * self._x + c * self._y + f.ty_m
