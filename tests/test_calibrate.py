"""`roverd calibrate`: its maths, and ticks / track / pid against the simulator over the real serial path.

The procedures run on virtual time (`roverd.clock.VirtualClock`): the components, the simulator and the
procedure share one clock that jumps whenever every one of them waits, so a 30 s drive takes what the CPU
needs for it, and the loop timings they measure carry no scheduling noise of a loaded machine.
"""

from __future__ import annotations

import argparse
import io
import math
from collections.abc import Awaitable, Callable, Sequence
from typing import TypeVar

import pytest
from hypothesis import given
from hypothesis import strategies as st

from roverd import config as config_mod
from roverd.calibrate import (
    STEP_OVERSHOOT_MAX,
    STEP_SETTLE_MAX_S,
    CalibrationError,
    CalibrationRun,
    PidResult,
    Probe,
    StraightRun,
    YawUnwrapper,
    calibrate_pid,
    calibrate_track,
    drive_straight,
    run_in_daemon,
    skid_multiplier,
    speeds_from_counts,
    step_metrics,
    ticks_per_m,
    ticks_result,
    wheel_distances_from_chord,
    with_ticks,
)
from roverd.calibrate_cli import add_calibrate_parser
from roverd.clock import VirtualClock
from roverd.config import Config
from roverd.host import RunOptions
from roverd.progress import Progress

T = TypeVar("T")
CAL_SPEED_MPS = 0.4  # the command's default: 25 s of driving averages the simulated wheel slip (1 %, 3 s)
TEST_SPEED_MPS = 0.8  # the check drive: twice as fast, to halve its time


def sim_config(**overrides: object) -> Config:
    return config_mod.load(None, overrides={"api.port": 0, **overrides})


def on_virtual_time(cfg: Config, procedure: Callable[[CalibrationRun, Probe], Awaitable[T]],
                    disabled: Sequence[str] = ()) -> T:
    """run_in_daemon against the simulator, everything on one VirtualClock."""
    clock = VirtualClock()
    return clock.run(run_in_daemon(cfg, RunOptions(sim=True, clock=clock), procedure, disabled=disabled))


def true_ticks_per_m(cfg: Config) -> tuple[float, float]:
    cpr = cfg.geometry.counts_per_rev
    return cpr / (math.pi * cfg.sim.left_wheel_diameter_m), cpr / (math.pi * cfg.sim.right_wheel_diameter_m)


# --- maths ------------------------------------------------------------------------------------------------


@given(
    left_m=st.floats(1.0, 50.0),
    curve=st.floats(-0.05, 0.05),
    track_m=st.floats(0.2, 0.6),
)
def test_chord_and_yaw_recover_each_wheels_distance(left_m: float, curve: float, track_m: float) -> None:
    right_m = left_m * (1.0 + curve)
    # A constant-curvature run: arc s = (L + R) / 2, turn (R - L) / b, chord s sin(t/2) / (t/2)
    arc, dyaw = 0.5 * (left_m + right_m), (right_m - left_m) / track_m
    chord = arc if dyaw == 0 else arc * math.sin(dyaw / 2) / (dyaw / 2)
    got_l, got_r = wheel_distances_from_chord(chord, dyaw, track_m)
    assert got_l == pytest.approx(left_m, rel=1e-9)
    assert got_r == pytest.approx(right_m, rel=1e-9)


def test_ticks_per_metre_of_a_curved_run_and_bad_runs() -> None:
    # 10 m arc turning 0.25 rad on a 0.4 m effective track: L = 9.95 m, R = 10.05 m
    chord = 10.0 * math.sin(0.125) / 0.125
    lt, rt = ticks_per_m(5000, 5100, chord, 0.25, 0.4)
    assert lt == pytest.approx(5000 / 9.95) and rt == pytest.approx(5100 / 10.05)
    with pytest.raises(CalibrationError):
        ticks_per_m(0, 100, 1.0, 0.0, 0.4)


def test_skid_multiplier_from_a_spin() -> None:
    # 3 turns with a 1.6 multiplier on a 0.255 m track: the wheels roll -+ 3 x 2 pi x 0.408 / 2
    half = 3 * math.tau * 0.255 * 1.6 / 2
    assert skid_multiplier(-half, half, 3 * math.tau, 0.255) == pytest.approx(1.6)
    with pytest.raises(CalibrationError):
        skid_multiplier(-0.01, 0.01, 0.1, 0.255)


def test_yaw_unwraps_across_pi() -> None:
    u = YawUnwrapper()
    angles = [0.1 * i for i in range(200)]  # 20 rad, more than three turns
    for a in angles:
        out = u.update(math.remainder(a, math.tau))
    assert out == pytest.approx(angles[-1])


def test_step_metrics_of_a_first_order_step() -> None:
    t = [0.01 * i for i in range(200)]
    v = [0.5 * (1 - math.exp(-ti / 0.1)) for ti in t]
    m = step_metrics(t, v, 0.0, 0.5)
    assert m.settle_s == pytest.approx(0.1 * math.log(20), abs=0.011)  # e^{-t/tau} = 5 %
    assert m.overshoot == 0.0 and m.final_mps == pytest.approx(0.5, rel=1e-3)
    spiky = [0.6 if i == 150 else x for i, x in enumerate(v)]
    assert step_metrics(t, spiky, 0.0, 0.5).settle_s == pytest.approx(1.51)
    assert step_metrics(t, spiky, 0.0, 0.5).overshoot == pytest.approx(0.2)


def test_speeds_from_counts_ignore_delivery_jitter() -> None:
    # 0.5 m/s at 500 counts/m, sampled every 20 ms on the device clock, received 0-15 ms late at random
    log = []
    for i in range(100):
        jitter = (i * 7919 % 16) / 1000.0
        log.append((100.0 + 0.02 * i + jitter, 20 * i, 5 * i, -5 * i))
    out = speeds_from_counts(log, 500.0, 500.0, window_s=0.2)
    assert len(out) > 80
    assert all(left == pytest.approx(0.5) and right == pytest.approx(-0.5) for _, left, right in out)
    assert out[0][0] - 0.02 * 5 == pytest.approx(100.0)  # device time zero maps to the earliest receipt


def test_cli_parses_the_three_commands() -> None:
    parser = argparse.ArgumentParser()
    add_calibrate_parser(parser.add_subparsers(dest="command"))
    a = parser.parse_args(["calibrate", "ticks", "--sim", "--distance-m", "5", "--measured-m", "4.98"])
    assert (a.distance_m, a.measured_m, a.speed_mps, a.sim) == (5.0, 4.98, 0.4, True)
    a = parser.parse_args(["calibrate", "track", "--turns", "2"])
    assert (a.turns, a.rate_rps) == (2.0, 1.0)
    a = parser.parse_args(["calibrate", "pid", "--wheel", "left"])
    assert a.wheel == "left"
    with pytest.raises(SystemExit):
        parser.parse_args(["calibrate", "ticks", "--sim", "--serial", "/dev/ttyACM0"])


# --- against the simulator over the pty ---------------------------------------------------------------------


def test_ticks_then_odometry_and_track_with_the_calibration() -> None:
    cfg = sim_config()
    true_l, true_r = true_ticks_per_m(cfg)

    shown = io.StringIO()

    async def ticks(d: CalibrationRun, p: Probe) -> StraightRun:
        return await drive_straight(d, p, 10.0, CAL_SPEED_MPS, "sim", progress=Progress("ticks", 10.0, out=shown))

    run = on_virtual_time(cfg, ticks)
    assert run.chord_m is not None
    # Not a terminal: a line every 10 % of the distance, the last one when the rover has stopped.
    assert shown.getvalue().splitlines() == [f"ticks: {p}%" for p in range(0, 101, 10)]
    cal = ticks_result(cfg, run.left_ticks, run.right_ticks, run.dyaw_rad, run.chord_m)
    uncalibrated_error = abs(run.odom_chord_m / run.chord_m - 1.0)
    print(f"ticks: left {cal.left_ticks_per_m:.2f} (true {true_l:.2f}), right {cal.right_ticks_per_m:.2f} "
          f"(true {true_r:.2f}); turned {math.degrees(run.dyaw_rad):.1f} deg; "
          f"nominal odometry error {uncalibrated_error:.2%}")
    assert cal.left_ticks_per_m == pytest.approx(true_l, rel=0.01)
    assert cal.right_ticks_per_m == pytest.approx(true_r, rel=0.01)
    assert abs(run.dyaw_rad) > math.radians(3)  # the wheels differ: the run curved, and the yaw split mattered

    calibrated = with_ticks(cfg, cal.left_ticks_per_m, cal.right_ticks_per_m)

    async def straight_then_spin(d: CalibrationRun, p: Probe) -> tuple[StraightRun, float]:
        straight = await drive_straight(d, p, 10.0, TEST_SPEED_MPS, "sim")
        track = await calibrate_track(d, p, turns=3.0, rate_rps=2.0)
        return straight, track.skid_multiplier

    straight, multiplier = on_virtual_time(calibrated, straight_then_spin)
    assert straight.chord_m is not None and straight.chord_m > 9.5
    error = abs(straight.odom_chord_m / straight.chord_m - 1.0)
    print(f"10 m straight: odometry {straight.odom_chord_m:.3f} m, true {straight.chord_m:.3f} m ({error:.2%}); "
          f"skid multiplier {multiplier:.3f} (true {cfg.sim.true_skid_multiplier})")
    assert error <= 0.02
    assert error < uncalibrated_error
    assert multiplier == pytest.approx(cfg.sim.true_skid_multiplier, rel=0.05)


def test_pid_autotune_gains_meet_the_step_spec() -> None:
    cfg = sim_config()

    async def tune(d: CalibrationRun, p: Probe) -> PidResult:
        return await calibrate_pid(d, p, "both")

    r = on_virtual_time(cfg, tune, disabled=("drive",))
    for w in ("left", "right"):
        rel, g, m = r.relays[w], r.wheel_gains[w], r.step[w]
        print(f"{w}: Tu {rel.period_s:.3f} s Ku {rel.ultimate_gain:.2f} K {rel.static_gain_mps:.3f} -> kff {g.kff:.3f} "
              f"kp {g.kp:.3f} ki {g.ki:.3f}; step settles in {m.settle_s:.3f} s, overshoot {m.overshoot:.1%}")
        # The sim's motors: 1.264 m/s per unit command at a full battery, less the 0.03 deadband allowance
        assert rel.static_gain_mps == pytest.approx(1.264 * 0.396 / (0.396 - 0.03), rel=0.05)
        # On virtual time the relay's period and the step carry no scheduling noise: the spec holds as it is.
        assert m.settle_s <= STEP_SETTLE_MAX_S and m.overshoot <= STEP_OVERSHOOT_MAX
    assert r.meets_step_spec  # and calibrate says so
