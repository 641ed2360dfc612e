"""Per-wheel velocity PID with feed-forward, anti-windup and Sabertooth deadband compensation.

command = kff r + kp e + ki integral(e) - kd d(measured)/dt, clamped to -1..1 (the normalised Sabertooth input).
The feed-forward does most of the work (the motors are nearly linear); the PI part removes what the battery
voltage and the floor change. So that the PI part does not also fight the wheel's own lag (and overshoot), the
error is taken against a reference model: the target as the measurement would see it if the feed-forward were
exact (a first-order wheel, an optional lag, and the odometry's averaging window). The derivative acts on the
low-pass filtered measurement so that a target step does not kick the output and encoder steps are not amplified.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class PidGains:
    """Gains of one wheel's velocity loop; command units are the normalised motor command (-1..1)."""

    kff: float = 0.79  # command per m/s of target: 1 / (1.26 m/s at command 1.0, 200 RPM x 0.379 m)
    kp: float = 1.0  # command per m/s of error
    ki: float = 10.0  # command per (m/s x s)
    kd: float = 0.0  # command per m/s^2 of measured acceleration
    derivative_tau_s: float = 0.02  # low-pass time constant of the measured derivative
    # Reference model (0 disables each part; all zero gives a one-degree-of-freedom PID):
    reference_tau_s: float = 0.1  # the wheel's first-order time constant
    measurement_lag_s: float = 0.02  # extra first-order lag (serial transport, sampling); calibrate pid measures it
    measurement_window_s: float = 0.1  # the odometry's velocity window (OdometryParams.velocity_window_s)
    output_limit: float = 1.0
    deadband: float = 0.0  # added in the command's direction: the Sabertooth ignores tiny inputs
    stop_speed_mps: float = 0.02  # |measured| below this with a zero target counts as stopped

    def __post_init__(self) -> None:
        values = (self.kff, self.kp, self.ki, self.kd, self.derivative_tau_s, self.reference_tau_s,
                  self.measurement_lag_s, self.measurement_window_s, self.output_limit, self.deadband,
                  self.stop_speed_mps)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("PID gains and time constants must be finite")
        if not 0.0 < self.output_limit <= 1.0:
            raise ValueError("output_limit must be in (0, 1]")
        times = (self.derivative_tau_s, self.reference_tau_s, self.measurement_lag_s, self.measurement_window_s)
        if min(times) < 0 or self.deadband < 0 or self.stop_speed_mps < 0:
            raise ValueError("time constants, deadband and stop_speed_mps must be >= 0")
        if min(self.kp, self.ki, self.kd) < 0:
            raise ValueError("kp, ki and kd must be >= 0")


@dataclass(frozen=True, slots=True)
class PidTerms:
    """The parts of the last command, for telemetry and tuning."""

    reference_mps: float
    feed_forward: float
    proportional: float
    integral: float
    derivative: float
    deadband: float
    command: float
    saturated: bool


class ReferenceModel:
    """The target as the measurement should see it: first-order wheel, lag, then a moving-average window."""

    def __init__(self, tau_s: float, lag_s: float, window_s: float) -> None:
        self.tau_s, self.lag_s, self.window_s = tau_s, lag_s, window_s
        self._wheel = 0.0
        self._lagged = 0.0
        self._steady = 0.0  # value before the last reset, m/s
        self._t = 0.0
        self._area = 0.0  # integral of the lagged reference, m
        self._history: deque[tuple[float, float]] = deque([(0.0, 0.0)])  # (t, area)

    def reset(self, value_mps: float) -> None:
        """Restart at a steady value_mps, m/s."""
        self._wheel = self._lagged = value_mps
        self._t = self._area = 0.0
        self._history = deque([(0.0, 0.0)])
        self._steady = value_mps

    def step(self, target_mps: float, dt_s: float) -> float:
        """Advance dt_s, s, towards target_mps, m/s; returns the modelled measurement, m/s."""
        # x' = x + dt / (tau + dt) (u - x): backward Euler, stable for any dt; tau = 0 passes u through.
        self._wheel += dt_s / (self.tau_s + dt_s) * (target_mps - self._wheel)
        self._lagged += dt_s / (self.lag_s + dt_s) * (self._wheel - self._lagged)
        if self.window_s <= 0.0:
            return self._lagged
        # The same window the odometry uses: distance since the last sample at or before t - window.
        self._t += dt_s
        self._area += self._lagged * dt_s
        hist = self._history
        hist.append((self._t, self._area))
        while len(hist) >= 2 and hist[1][0] <= self._t - self.window_s + 1e-9:
            hist.popleft()
        t_ref, area_ref = hist[0]
        span = self._t - t_ref
        if span < self.window_s - 1e-9:
            # Less than a window since the reset: the part before it was at the steady value.
            return (self._area - area_ref + self._steady * (self.window_s - span)) / self.window_s
        return (self._area - area_ref) / span


class WheelPid:
    """Velocity loop of one wheel: step(target m/s, measured m/s, dt s) -> command in -1..1."""

    def __init__(self, gains: PidGains | None = None) -> None:
        self.gains = gains if gains is not None else PidGains()
        g = self.gains
        self._reference = ReferenceModel(g.reference_tau_s, g.measurement_lag_s, g.measurement_window_s)
        self._integral = 0.0  # integral of the error, m
        self._prev_measured: float | None = None
        self._d_filtered = 0.0  # filtered d(measured)/dt, m/s^2
        self._running = False
        self.last = PidTerms(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)

    @property
    def integral(self) -> float:
        """Integrated error, m."""
        return self._integral

    def reset(self) -> None:
        """Forget the integral, the reference model and the derivative history (link loss, e-stop)."""
        self._integral = 0.0
        self._prev_measured = None
        self._d_filtered = 0.0
        self._running = False

    def step(self, target_mps: float, measured_mps: float, dt_s: float) -> float:
        """One control period: wheel target and measured speed, m/s, period dt_s, s -> command in -1..1."""
        g = self.gains
        if not (math.isfinite(target_mps) and math.isfinite(measured_mps) and math.isfinite(dt_s)):
            # min/max clamping passes NaN through as -output_limit (full reverse); a non-finite input means
            # the loop knows nothing, so it stops and starts afresh from the next finite sample.
            return self._stop()
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self._update_derivative(measured_mps, dt_s)

        if target_mps == 0.0:
            # Zero target is a hard zero: the Sabertooth stops (and brakes) on a centred pulse; any residue
            # of the integral or the deadband offset would creep the rover.
            if abs(measured_mps) < g.stop_speed_mps:
                self._integral = 0.0
            self._running = False
            self.last = PidTerms(0.0, 0.0, 0.0, g.ki * self._integral, 0.0, 0.0, 0.0, False)
            return 0.0

        if not self._running:
            # Start the reference model from the wheel's speed so a new target does not kick the output.
            self._reference.reset(measured_mps)
            self._running = True
        reference = self._reference.step(target_mps, dt_s)
        error = reference - measured_mps
        ff = g.kff * target_mps
        p = g.kp * error
        d = -g.kd * self._d_filtered
        candidate = self._integral + error * dt_s
        u_free = ff + p + g.ki * candidate + d
        # Conditional integration: stop integrating while the output is saturated and the error would push it
        # further into the limit; integrating back out of saturation is always allowed.
        winding = abs(u_free + self._offset(u_free)) > g.output_limit and error * u_free > 0.0
        if winding:
            # The wheel cannot follow: hold the reference model at the wheel's speed too, so that when the
            # target comes back within reach the loop starts from where the wheel is, not from the request.
            self._reference.reset(measured_mps)
        else:
            self._integral = candidate
        i = g.ki * self._integral
        u = ff + p + i + d
        if not math.isfinite(u):
            # Finite inputs can still overflow (a huge gain, an integral grown without bound): the state is
            # no longer a valid one to continue from.
            return self._stop()
        offset = self._offset(u)
        command = min(g.output_limit, max(-g.output_limit, u + offset))
        self.last = PidTerms(reference, ff, p, i, d, offset, command, command != u + offset)
        return command

    def _stop(self) -> float:
        """Output 0 and forget the state: what the loop does when its inputs or state are not finite."""
        self.reset()
        self.last = PidTerms(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)
        return 0.0

    def _offset(self, u: float) -> float:
        if u == 0.0:
            return 0.0
        return math.copysign(self.gains.deadband, u)

    def _update_derivative(self, measured_mps: float, dt_s: float) -> None:
        prev = self._prev_measured
        self._prev_measured = measured_mps
        if prev is None:
            return
        raw = (measured_mps - prev) / dt_s
        # First-order low-pass: d' = d + dt / (tau + dt) (raw - d)
        alpha = dt_s / (self.gains.derivative_tau_s + dt_s)
        self._d_filtered += alpha * (raw - self._d_filtered)
