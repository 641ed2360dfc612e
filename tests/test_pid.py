"""Wheel velocity PID on a first-order motor model: the step spec of issue 5, zero means zero, anti-windup;
and the relay auto-tune whose gains must meet the same spec.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from roverd.core.autotune import RelayExperiment, RelayParams, analyse_relay, tune_from_relay
from roverd.core.odometry import OdometryParams, WheelOdometry
from roverd.core.pid import PidGains, WheelPid

DT = 0.02  # 50 Hz control loop
FULL = 1.26  # m/s at command 1.0: 200 RPM x 0.379 m
SAGGED = 0.9
TPM = 527.4
EXACT = replace(PidGains(), measurement_window_s=0.0, measurement_lag_s=0.0)  # for an exactly measured wheel


@dataclass
class Wheel:
    """First-order-plus-delay wheel: tau dv/dt = K u(t - delay) - v; measured exactly or through the odometry."""

    gain_mps: float
    tau_s: float = 0.1
    delay_s: float = 0.0
    encoder: bool = False
    v_mps: float = 0.0
    distance_m: float = 0.0
    t: float = 0.0
    queue: deque[float] = field(default_factory=deque)
    odom: WheelOdometry = field(default_factory=lambda: WheelOdometry(OdometryParams(left_ticks_per_m=TPM)))

    def __post_init__(self) -> None:
        self.queue.extend([0.0] * round(self.delay_s / DT))

    def measure(self) -> float:
        """The exact speed, or what the odometry node would report: a windowed speed of whole ticks."""
        if not self.encoder:
            return self.v_mps
        return self.odom.update(self.t, math.floor(self.distance_m * TPM), 0).left_mps

    def advance(self, command: float, substeps: int = 10) -> None:
        self.queue.append(command)
        u = self.queue.popleft()
        h = DT / substeps
        for _ in range(substeps):
            self.v_mps += h * (self.gain_mps * u - self.v_mps) / self.tau_s
            self.distance_m += h * self.v_mps
        self.t += DT


def run_step(
    gains: PidGains, wheel: Wheel, target: float = 0.5, duration_s: float = 1.5
) -> tuple[list[float], list[float], list[float]]:
    pid = WheelPid(gains)
    ts, vs, us = [], [], []
    for _ in range(round(duration_s / DT)):
        u = pid.step(target, wheel.measure(), DT)
        wheel.advance(u)
        ts.append(wheel.t)
        vs.append(wheel.v_mps)
        us.append(u)
    return ts, vs, us


def settle_time(ts: list[float], vs: list[float], target: float, band: float = 0.05) -> float:
    """Time after which the speed stays within band x target."""
    outside = [t for t, v in zip(ts, vs, strict=True) if abs(v - target) > band * abs(target)]
    return outside[-1] + DT if outside else 0.0


@pytest.mark.parametrize("gain_mps", [FULL, SAGGED])
@pytest.mark.parametrize(
    ("gains", "encoder", "delay_s"),
    [(EXACT, False, 0.0), (PidGains(), True, 0.0), (PidGains(), True, 0.02)],
    ids=["exact", "odometry", "odometry+20ms"],
)
def test_step_spec_full_and_sagged_battery(gain_mps: float, gains: PidGains, encoder: bool, delay_s: float) -> None:
    # Issue 5: 0 -> 0.5 m/s within 5 % in at most 0.5 s, overshoot at most 10 %; the wheel measured exactly, or
    # as the odometry reports it (0.1 s window of whole ticks), with and without 20 ms of transport delay.
    ts, vs, _ = run_step(gains, Wheel(gain_mps, delay_s=delay_s, encoder=encoder))
    assert settle_time(ts, vs, 0.5) <= 0.5
    assert max(vs) <= 0.55
    assert vs[-1] == pytest.approx(0.5, rel=0.05)


def test_step_spec_reverse_is_mirrored() -> None:
    ts, vs, us = run_step(EXACT, Wheel(SAGGED), target=-0.5)
    assert settle_time(ts, vs, -0.5) <= 0.5
    assert min(vs) >= -0.55
    ts2, vs2, _ = run_step(EXACT, Wheel(SAGGED), target=0.5)
    assert vs == pytest.approx([-v for v in vs2], abs=1e-12)


def test_without_feedback_the_sagged_battery_misses() -> None:
    # The check above is not vacuous: feed-forward alone reaches only 0.9 / 1.26 of the target.
    ts, vs, _ = run_step(replace(EXACT, kp=0.0, ki=0.0), Wheel(SAGGED))
    assert vs[-1] == pytest.approx(0.5 * SAGGED / FULL, rel=0.01)
    assert settle_time(ts, vs, 0.5) > 1.0


def test_zero_target_is_exactly_zero() -> None:
    gains = PidGains(deadband=0.05)
    pid = WheelPid(gains)
    for _ in range(50):
        pid.step(0.5, 0.3, DT)  # build up an integral
    assert pid.integral > 0.0
    assert pid.step(0.0, 0.3, DT) == 0.0  # still rolling: output zero, integral kept
    assert pid.integral > 0.0
    assert pid.step(0.0, 0.0, DT) == 0.0  # stopped: integral reset
    assert pid.integral == 0.0
    assert pid.step(0.0, -0.01, DT) == 0.0


def test_deadband_offset_in_the_command_direction() -> None:
    gains = PidGains(kp=0.0, ki=0.0, deadband=0.06)
    assert WheelPid(gains).step(0.05, 0.05, DT) == pytest.approx(0.79 * 0.05 + 0.06)
    assert WheelPid(gains).step(-0.05, -0.05, DT) == pytest.approx(-0.79 * 0.05 - 0.06)
    # braking while above a small target pushes the other way, past the deadband
    pid = WheelPid(replace(EXACT, kff=0.0, kp=1.0, ki=0.0, deadband=0.06, reference_tau_s=0.0))
    assert pid.step(0.1, 0.3, DT) == pytest.approx(-0.2 - 0.06)


def test_output_clamped() -> None:
    pid = WheelPid(PidGains())
    assert pid.step(5.0, 0.0, DT) == 1.0
    assert pid.step(-5.0, 0.0, DT) == -1.0
    assert pid.last.saturated


def test_anti_windup_recovers_after_saturation() -> None:
    # Ask for 2 m/s (beyond the motors) for 3 s, then 0.5 m/s: back within 5 % in 0.5 s, no big undershoot.
    wheel, pid = Wheel(FULL), WheelPid(EXACT)
    for _ in range(150):
        wheel.advance(pid.step(2.0, wheel.v_mps, DT))
    assert wheel.v_mps == pytest.approx(FULL, rel=0.01)
    assert pid.integral < 0.2  # a windup-prone loop would hold ~0.7 m x 3 s here
    ts, vs = [], []
    for _ in range(50):
        wheel.advance(pid.step(0.5, wheel.v_mps, DT))
        ts.append(wheel.t)
        vs.append(wheel.v_mps)
    assert settle_time([t - ts[0] + DT for t in ts], vs, 0.5) <= 0.5
    assert min(vs) >= 0.45


def test_derivative_acts_on_the_measurement_only() -> None:
    gains = replace(EXACT, kp=0.0, ki=0.0, kd=0.1, derivative_tau_s=0.0, reference_tau_s=0.0)
    pid = WheelPid(gains)
    pid.step(0.2, 0.2, DT)
    # a target step leaves the derivative term at zero (no kick) ...
    assert pid.step(0.6, 0.2, DT) == pytest.approx(0.79 * 0.6)
    assert pid.last.derivative == 0.0
    # ... a measured acceleration of 5 m/s^2 gives -kd x 5
    pid.step(0.6, 0.3, DT)
    assert pid.last.derivative == pytest.approx(-0.5)


def test_derivative_filter_smooths_a_measurement_step() -> None:
    gains = replace(EXACT, kp=0.0, ki=0.0, kd=0.1, derivative_tau_s=0.08, reference_tau_s=0.0)
    pid = WheelPid(gains)
    pid.step(0.5, 0.0, DT)
    pid.step(0.5, 0.1, DT)
    # raw derivative 5 m/s^2, filtered with alpha = 0.02 / (0.08 + 0.02) = 0.2
    assert pid.last.derivative == pytest.approx(-0.1 * 5.0 * 0.2)


def test_bad_dt_and_gains_rejected() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        WheelPid().step(0.5, 0.0, 0.0)
    with pytest.raises(ValueError, match="output_limit"):
        PidGains(output_limit=1.5)


@pytest.mark.parametrize("field_name", ["kff", "kp", "ki", "kd", "derivative_tau_s", "deadband", "output_limit"])
@pytest.mark.parametrize("value", [math.inf, math.nan])
def test_non_finite_gains_are_refused(field_name: str, value: float) -> None:
    with pytest.raises(ValueError, match="finite|output_limit"):
        PidGains(**{field_name: value})


@pytest.mark.parametrize(("target", "measured", "dt"), [
    (0.1, math.nan, DT), (0.1, math.inf, DT), (0.1, -math.inf, DT), (math.nan, 0.1, DT), (math.inf, 0.0, DT),
    (0.1, 0.1, math.nan), (0.1, 0.1, math.inf),
])
def test_a_non_finite_input_gives_zero_and_a_fresh_start(target: float, measured: float, dt: float) -> None:
    pid = WheelPid(replace(PidGains(), deadband=0.03))
    for _ in range(20):
        pid.step(0.3, 0.2, DT)  # running, with an integral
    assert pid.integral != 0.0
    assert pid.step(target, measured, dt) == 0.0  # not -output_limit (the clamp passes NaN through as that)
    assert pid.integral == 0.0 and pid.last.command == 0.0
    fresh = WheelPid(replace(PidGains(), deadband=0.03))
    assert pid.step(0.3, 0.2, DT) == fresh.step(0.3, 0.2, DT)  # the next finite sample starts afresh


def test_an_overflowing_state_gives_zero_not_full_reverse() -> None:
    pid = WheelPid(replace(PidGains(), kp=1e308, kff=1e308))
    assert pid.step(1e300, -1e300, DT) == 0.0  # kp * error overflows to inf; inf - inf is NaN
    assert pid.integral == 0.0


# --- relay auto-tune (core/autotune) ---------------------------------------------------------------------


def relay_tune(wheel: Wheel, window_s: float, kff: float | None = None) -> PidGains:
    experiment = RelayExperiment(RelayParams())
    while not experiment.done:
        wheel.advance(experiment.step(wheel.measure(), DT))
    assert experiment.error is None
    assert experiment.elapsed_s < 10.0
    return tune_from_relay(experiment.result(measurement_window_s=window_s), kff=kff)


def step_response(gains: PidGains, wheel: Wheel, target: float = 0.5) -> tuple[float, float]:
    """(overshoot fraction, time after which the speed stays within 5 %) of a 0 -> target step."""
    ts, vs, _ = run_step(gains, wheel, target)
    return max(vs) / target - 1.0, settle_time(ts, vs, target)


def test_analysis_of_a_known_oscillation() -> None:
    # y = 0.5 + 0.1 sin(2 pi t / 0.25) under a relay of d = 0.2: Tu = 0.25 s, a = 0.1, Ku = 4 d / (pi a)
    t = np.arange(0.0, 2.0, 0.001)
    y = 0.5 + 0.1 * np.sin(2 * np.pi * t / 0.25)
    u = 0.4 + 0.2 * np.sign(-np.sin(2 * np.pi * t / 0.25))
    res = analyse_relay(t.tolist(), y.tolist(), u.tolist(), amplitude=0.2)
    assert res.period_s == pytest.approx(0.25, abs=1e-4)
    assert res.amplitude_mps == pytest.approx(0.1, abs=1e-4)
    assert res.ultimate_gain == pytest.approx(4 * 0.2 / (math.pi * 0.1), rel=1e-3)
    assert res.static_gain_mps == pytest.approx(0.5 / 0.4, rel=1e-2)
    assert res.phase_rad == pytest.approx(-math.pi)
    # with hysteresis eps the Astrom-Hagglund correction: Ku = 4 d / (pi sqrt(a^2 - eps^2))
    res_h = analyse_relay(t.tolist(), y.tolist(), u.tolist(), amplitude=0.2, hysteresis_mps=0.03)
    assert res_h.ultimate_gain == pytest.approx(4 * 0.2 / (math.pi * math.sqrt(0.1**2 - 0.03**2)), rel=1e-3)
    assert res_h.phase_rad == pytest.approx(-math.pi + math.asin(0.3), abs=1e-3)


def test_no_oscillation_is_an_error() -> None:
    t = np.arange(0.0, 1.0, 0.01)
    with pytest.raises(ValueError, match="did not oscillate"):
        analyse_relay(t.tolist(), (0.5 + 0 * t).tolist(), (0.4 + 0 * t).tolist(), amplitude=0.2)


def test_relay_identifies_the_static_gain() -> None:
    for gain in (FULL, SAGGED):
        wheel = Wheel(gain, delay_s=0.04)
        experiment = RelayExperiment(RelayParams())
        while not experiment.done:
            wheel.advance(experiment.step(wheel.measure(), DT))
        res = experiment.result()
        assert res.static_gain_mps == pytest.approx(gain, rel=0.02)
        # FOPDT fit: the 0.04 s delay plus half a control period of hold, the 0.1 s lag (describing-function
        # approximations make these rough, not exact)
        assert res.model_delay_s == pytest.approx(0.05, abs=0.015)
        assert res.model_tau_s == pytest.approx(0.1, rel=0.25)


@pytest.mark.parametrize("encoder", [False, True])
def test_tuned_on_a_full_battery_meets_the_step_spec_full_and_sagged(encoder: bool) -> None:
    window = OdometryParams().velocity_window_s if encoder else 0.0
    delay = 0.02 if encoder else 0.04
    gains = relay_tune(Wheel(FULL, delay_s=delay, encoder=encoder), window)
    assert gains.kff == pytest.approx(1 / FULL, rel=0.02)
    for battery in (FULL, SAGGED):
        overshoot, settle_s = step_response(gains, Wheel(battery, delay_s=delay, encoder=encoder))
        assert overshoot <= 0.10
        assert settle_s <= 0.5


def test_tuned_on_a_sagged_battery_with_nominal_feed_forward() -> None:
    gains = relay_tune(Wheel(SAGGED, delay_s=0.04), 0.0, kff=1 / FULL)
    for battery in (FULL, SAGGED):
        overshoot, settle_s = step_response(gains, Wheel(battery, delay_s=0.04))
        assert overshoot <= 0.10
        assert settle_s <= 0.5


def test_experiment_gives_up_without_oscillation() -> None:
    # A wheel that never reaches the setpoint (stalled): the relay never switches, the experiment times out.
    experiment = RelayExperiment(RelayParams(max_duration_s=2.0))
    commands = []
    while not experiment.done:
        commands.append(experiment.step(0.0, DT))
    assert experiment.error is not None
    assert commands[-1] == 0.0
    assert all(c == pytest.approx(0.6) for c in commands[:-1])
    with pytest.raises(ValueError, match="no steady oscillation"):
        experiment.result()


def test_relay_params_checked() -> None:
    with pytest.raises(ValueError, match="amplitude"):
        RelayParams(bias=0.4, amplitude=0.5)  # would reverse the wheel
    with pytest.raises(ValueError, match="amplitude"):
        RelayParams(bias=0.9, amplitude=0.2)  # beyond full command
    with pytest.raises(ValueError, match="same sign"):
        RelayParams(setpoint_mps=-0.5, bias=0.4)


def test_relay_runs_in_reverse() -> None:
    wheel = Wheel(FULL, delay_s=0.04)
    experiment = RelayExperiment(RelayParams(setpoint_mps=-0.5, bias=-0.4))
    while not experiment.done:
        command = experiment.step(wheel.measure(), DT)
        assert command <= 0.0
        wheel.advance(command)
    assert experiment.result().static_gain_mps == pytest.approx(FULL, rel=0.02)
