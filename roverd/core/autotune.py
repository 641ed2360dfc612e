"""Astrom-Hagglund relay auto-tune of a wheel's velocity loop, as pure maths and a pure state machine.

A relay u = bias +- d around a speed setpoint makes the loop oscillate at the frequency where the plant's phase
is about -180 deg. The period gives Tu and the amplitude a gives the ultimate gain Ku = 4 d / (pi a) (the
describing function of an ideal relay). Because the relay is biased, the mean speed over the mean command also
gives the static gain, hence the feed-forward, and with it a first-order-plus-delay model of the wheel that sets
the PID's reference model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from roverd.core.pid import PidGains

TuningRule = Literal["simc", "zn", "tl"]


@dataclass(frozen=True, slots=True)
class RelayParams:
    """Relay experiment around one speed setpoint; the command stays in one direction (bias > amplitude)."""

    setpoint_mps: float = 0.5
    bias: float = 0.4  # starting command the relay switches around (about kff x setpoint); it adapts
    amplitude: float = 0.2  # relay half-swing d, command units
    hysteresis_mps: float = 0.03  # keeps encoder quantisation from chattering the relay
    settle_cycles: int = 3  # oscillations dropped while the limit cycle forms and the bias adapts
    cycles: int = 6  # oscillations recorded and analysed
    max_duration_s: float = 30.0

    def __post_init__(self) -> None:
        if not (0.0 < self.amplitude < abs(self.bias) and abs(self.bias) + self.amplitude <= 1.0):
            raise ValueError("need 0 < amplitude < |bias| and |bias| + amplitude <= 1")
        if self.setpoint_mps * self.bias <= 0.0:
            raise ValueError("setpoint_mps and bias must be non-zero with the same sign")
        if self.hysteresis_mps < 0 or self.cycles < 2 or self.settle_cycles < 0:
            raise ValueError("hysteresis_mps >= 0, cycles >= 2, settle_cycles >= 0")


@dataclass(frozen=True, slots=True)
class RelayResult:
    """What one relay experiment measured, and the first-order-plus-delay model fitted to it."""

    period_s: float  # Tu
    amplitude_mps: float  # a, half the peak-to-peak speed swing
    ultimate_gain: float  # Ku, command per m/s
    phase_rad: float  # plant phase at 2 pi / Tu: -pi, plus asin(eps / a) with hysteresis
    static_gain_mps: float  # K, m/s per unit command
    cycles: int
    model_tau_s: float  # first-order time constant of the fitted model
    model_delay_s: float  # dead time of the fitted model (wheel, sampling and transport together)
    measurement_window_s: float = 0.0  # the averaging window that was divided out of the model


def analyse_relay(
    t_s: Sequence[float],
    measured_mps: Sequence[float],
    command: Sequence[float],
    amplitude: float,
    hysteresis_mps: float = 0.0,
    deadband: float = 0.0,
    measurement_window_s: float = 0.0,
) -> RelayResult:
    """Tu, a, Ku, static gain and an FOPDT wheel model from a recorded steady relay oscillation (s, m/s, cmd).

    measurement_window_s is the odometry's averaging window: its known response is divided out before the
    wheel model is fitted, so the model describes the wheel and the PID's reference model adds the window back.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(measured_mps, dtype=float)
    u = np.asarray(command, dtype=float)
    if not (t.shape == y.shape == u.shape) or t.size < 8:
        raise ValueError("t_s, measured_mps and command must be equal-length series of at least 8 samples")

    ups = _upward_crossings(t, y - float(np.mean(y)), 0.5 * hysteresis_mps)
    if len(ups) < 3:
        raise ValueError(f"only {len(ups)} upward crossings: the relay did not oscillate")
    # Re-centre on whole cycles only, so a partial cycle at either end does not bias the mean.
    whole = (t >= ups[0]) & (t <= ups[-1])
    y_mean = float(np.mean(y[whole]))
    ups = _upward_crossings(t, y - y_mean, 0.5 * hysteresis_mps)
    if len(ups) < 3:
        raise ValueError(f"only {len(ups)} upward crossings: the relay did not oscillate")
    whole = (t >= ups[0]) & (t <= ups[-1])
    period_s = float(np.median(np.diff(ups)))
    swings = [0.5 * float(np.ptp(y[(t >= a) & (t < b)])) for a, b in zip(ups[:-1], ups[1:], strict=True)]
    a = float(np.median(swings))
    if a <= hysteresis_mps:
        raise ValueError(f"oscillation amplitude {a:.4f} m/s is inside the hysteresis")

    # Describing function of a relay with hysteresis eps: N(a) = 4d/(pi a) (sqrt(1 - r^2) - j r), r = eps/a;
    # the loop oscillates where G = -1/N: |G| = pi a / (4 d), arg G = -pi + asin(r).
    r = hysteresis_mps / a
    magnitude = math.pi * a / (4.0 * amplitude)
    phase = -math.pi + math.asin(r)
    # Astrom-Hagglund: Ku = 4 d / (pi sqrt(a^2 - eps^2)), i.e. 4 d / (pi a) without hysteresis.
    ku = 4.0 * amplitude / (math.pi * math.sqrt(a * a - hysteresis_mps * hysteresis_mps))

    u_mean = float(np.mean(u[whole]))
    drive = u_mean - math.copysign(deadband, u_mean)
    if drive == 0.0:
        raise ValueError("mean command is zero: cannot estimate the static gain")
    k = y_mean / drive
    omega = 2.0 * math.pi / period_s
    if measurement_window_s > 0.0:
        # A moving average over W: M(jw) = e^{-jwW/2} sin(wW/2) / (wW/2)
        half = 0.5 * omega * measurement_window_s
        magnitude /= math.sin(half) / half
        phase += half
    tau, delay = _fit_fopdt(abs(k), magnitude, phase, omega)
    return RelayResult(
        period_s=period_s,
        amplitude_mps=a,
        ultimate_gain=ku,
        phase_rad=phase,
        static_gain_mps=k,
        cycles=len(ups) - 1,
        model_tau_s=tau,
        model_delay_s=delay,
        measurement_window_s=measurement_window_s,
    )


def tune_from_relay(
    result: RelayResult, rule: TuningRule = "simc", deadband: float = 0.0, kff: float | None = None
) -> PidGains:
    """PI gains with feed-forward and reference model from a relay result; rule 'simc', 'zn' or 'tl'.

    kff defaults to 1 / the measured static gain; pass the full-battery value when calibrating on a sagged
    battery, since a feed-forward that is too strong overshoots on a fresh one.
    """
    ku, tu = result.ultimate_gain, result.period_s
    k, tau, delay = abs(result.static_gain_mps), result.model_tau_s, result.model_delay_s
    # The feedback sees the odometry window too, roughly as a dead time of half of it.
    loop_delay = max(delay + 0.5 * result.measurement_window_s, 1e-3)
    if rule == "zn":
        # Ziegler-Nichols PI: kp = 0.45 Ku, Ti = Tu / 1.2
        kp, ti = 0.45 * ku, tu / 1.2
    elif rule == "tl":
        # Tyreus-Luyben PI: kp = Ku / 3.2, Ti = 2.2 Tu (more damping, slower integral)
        kp, ti = ku / 3.2, 2.2 * tu
    elif rule == "simc":
        # Skogestad SIMC PI on the fitted FOPDT model: kp = tau / (K (tau_c + theta)),
        # Ti = min(tau, 4 (tau_c + theta)). With the feed-forward and the reference model the target is
        # followed open-loop; the feedback only rejects the battery's gain change, so tau_c = theta / 2 (tighter
        # than SIMC's theta) is used. In simulation this met the 0.5 s step spec up to ~0.1 s of loop delay.
        tau_c = 0.5 * loop_delay
        kp, ti = tau / (k * (tau_c + loop_delay)), min(tau, 4.0 * (tau_c + loop_delay))
    else:
        raise ValueError(f"unknown tuning rule {rule!r}")
    return PidGains(
        kff=1.0 / k if kff is None else kff,
        kp=kp,
        ki=kp / max(ti, 1e-3),
        kd=0.0,
        reference_tau_s=tau,
        measurement_lag_s=delay,
        measurement_window_s=result.measurement_window_s,
        deadband=deadband,
    )


class RelayExperiment:
    """Relay feedback as a state machine: step(measured m/s, dt s) -> command, until `done`."""

    def __init__(self, params: RelayParams | None = None) -> None:
        self.params = params if params is not None else RelayParams()
        self._t = 0.0
        self._high = True  # start pushing up: the wheel starts below the setpoint
        self._switches = 0
        self._bias = self.params.bias
        self._cycle_y: list[float] = []  # speeds and commands since the last upward switch
        self._cycle_u: list[float] = []
        self._record_from_switch = 2 * self.params.settle_cycles + 1
        self._t_s: list[float] = []
        self._y: list[float] = []
        self._u: list[float] = []
        self.done = False
        self.error: str | None = None

    @property
    def elapsed_s(self) -> float:
        """Time since the experiment started, s."""
        return self._t

    def step(self, measured_mps: float, dt_s: float) -> float:
        """One control period: the wheel's measured speed, m/s, and the period, s -> relay command."""
        p = self.params
        if self.done:
            return 0.0
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        # Work in the setpoint's direction so a negative setpoint (reverse) runs the same logic.
        sign = 1.0 if p.setpoint_mps > 0 else -1.0
        e = sign * (measured_mps - p.setpoint_mps)
        if self._high and e > p.hysteresis_mps:
            self._high = False
            self._switches += 1
        elif not self._high and e < -p.hysteresis_mps:
            self._high = True
            self._switches += 1
            self._adapt_bias()
        command = self._bias + (p.amplitude if self._high else -p.amplitude) * sign
        self._cycle_y.append(measured_mps)
        self._cycle_u.append(command)

        if self._switches >= self._record_from_switch:
            self._t_s.append(self._t)
            self._y.append(measured_mps)
            self._u.append(command)
        self._t += dt_s
        if self._switches >= self._record_from_switch + 2 * p.cycles:
            self.done = True
            return 0.0
        if self._t > p.max_duration_s:
            self.done = True
            self.error = f"no steady oscillation after {p.max_duration_s:.0f} s ({self._switches} switches)"
            return 0.0
        return command

    def _adapt_bias(self) -> None:
        # An off-centre bias gives a lopsided oscillation whose describing-function estimate is biased; during
        # the settle cycles move the bias to the command that holds the setpoint on average (Astrom-Hagglund's
        # bias adjustment), assuming speed proportional to command over the cycle.
        p = self.params
        ys, us = self._cycle_y, self._cycle_u
        self._cycle_y, self._cycle_u = [], []
        if self._switches >= self._record_from_switch or len(ys) < 4 or self._switches < 3:
            return
        y_mean, u_mean = sum(ys) / len(ys), sum(us) / len(us)
        if y_mean * p.setpoint_mps <= 0.0:
            return
        bias = u_mean * p.setpoint_mps / y_mean
        limit = 1.0 - p.amplitude
        self._bias = math.copysign(min(max(abs(bias), p.amplitude * 1.05), limit), p.bias)

    def result(self, deadband: float = 0.0, measurement_window_s: float = 0.0) -> RelayResult:
        """Analyse the recorded oscillation; raises ValueError if the experiment failed or is not done."""
        if not self.done:
            raise ValueError("relay experiment still running")
        if self.error is not None:
            raise ValueError(self.error)
        return analyse_relay(
            self._t_s,
            self._y,
            self._u,
            self.params.amplitude,
            self.params.hysteresis_mps,
            deadband,
            measurement_window_s,
        )


def _upward_crossings(t: np.ndarray, x: np.ndarray, arm: float) -> list[float]:
    # Schmitt trigger: a crossing of zero counts only after x has been below -arm since the previous one,
    # so quantisation noise around zero does not add crossings. The time is interpolated linearly.
    out: list[float] = []
    armed = False
    for i in range(1, x.size):
        if x[i - 1] < -arm:
            armed = True
        if armed and x[i - 1] < 0.0 <= x[i]:
            frac = -x[i - 1] / (x[i] - x[i - 1])
            out.append(float(t[i - 1] + frac * (t[i] - t[i - 1])))
            armed = False
    return out


def _fit_fopdt(k: float, magnitude: float, phase_rad: float, omega: float) -> tuple[float, float]:
    # G = K e^{-L s} / (tau s + 1): |G(jw)| = K / sqrt(1 + (tau w)^2), arg G(jw) = -w L - atan(tau w)
    ratio = k / magnitude
    tau = math.sqrt(ratio * ratio - 1.0) / omega if ratio > 1.0 else 0.0
    delay = max(0.0, (-phase_rad - math.atan(tau * omega)) / omega)
    return tau, delay
