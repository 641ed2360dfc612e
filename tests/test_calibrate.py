"""`roverd calibrate`: its maths, and ticks / track / pid against the simulator over the real serial path.

The procedures run on virtual time (`roverd.clock.VirtualClock`): the components, the simulator and the
procedure share one clock that jumps whenever every one of them waits, so a 30 s drive takes what the CPU
needs for it, and the loop timings they measure carry no scheduling noise of a loaded machine.
"""

from __future__ import annotations

import argparse
import asyncio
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


# --- motors: the first power-on check ----------------------------------------------------------------------


def _spin(side: str, own: int, other: int, observed: str | None) -> object:
    from roverd.calibrate import SideSpin

    return SideSpin(side, 0.25, 1.5, own, other, observed)  # type: ignore[arg-type]


@pytest.mark.parametrize(("own", "observed", "invert_motor", "invert_encoder", "changes"), [
    (+250, "forward", False, False, {}),                                              # wired right
    (-250, "forward", False, False, {"invert_left_encoder": True}),                   # encoder A/B swapped
    (-250, "backward", False, False, {"invert_left_motor": True}),                    # motor wires swapped
    (+250, "backward", False, False, {"invert_left_motor": True, "invert_left_encoder": True}),  # both
    # Already inverted in the config, and the spin still shows it backwards: the fix is to undo that key.
    (-250, "backward", True, False, {"invert_left_motor": False}),
    (+250, "backward", False, True, {"invert_left_motor": True, "invert_left_encoder": False}),
])
def test_motors_verdict_names_the_key_that_fixes_each_miswiring(
    own: int, observed: str, invert_motor: bool, invert_encoder: bool, changes: dict[str, bool],
) -> None:
    from roverd.calibrate import judge_spin

    v = judge_spin(_spin("left", own, 0, observed), invert_motor, invert_encoder)  # type: ignore[arg-type]
    assert v.changes == changes
    assert v.ok is (not changes)
    assert v.motor_reversed is ("invert_left_motor" in changes)
    assert v.encoder_reversed is ("invert_left_encoder" in changes)


def test_motors_verdict_without_a_witness_and_for_faults_no_key_fixes() -> None:
    from roverd.calibrate import judge_spin

    # Nobody saw the wheels: counting up is consistent (both right or both reversed), down is not.
    up = judge_spin(_spin("right", 240, 0, None), False, False)  # type: ignore[arg-type]
    assert not up.ok and up.changes == {} and up.motor_reversed is None and "watch the wheels" in (up.problem or "")
    down = judge_spin(_spin("right", -240, 0, None), False, False)  # type: ignore[arg-type]
    assert "invert_right_motor = true" in (down.problem or "") and "invert_right_encoder = true" in (down.problem or "")
    # Only the other side's encoder counted: swapped between the sides, no invert key can fix it.
    swapped = judge_spin(_spin("left", 2, 245, "forward"), False, False)  # type: ignore[arg-type]
    assert swapped.changes == {} and "swapped between the sides" in (swapped.problem or "")
    # A wheel that turned with an encoder that did not count; a motor that did not turn.
    dead = judge_spin(_spin("left", 0, 0, "forward"), False, False)  # type: ignore[arg-type]
    assert "pins 3/7" in (dead.problem or "")
    still = judge_spin(_spin("right", 3, 0, "still"), False, False)  # type: ignore[arg-type]
    assert "Sabertooth" in (still.problem or "") and "pin 6" in (still.problem or "")


def _run_motors_check(cfg: Config, spin_s: float = 0.8, during: object = None) -> tuple[object, dict]:
    """calibrate_motors in the daemon against the simulator (virtual time); what the motors were told and did at
    its end."""
    from roverd.calibrate import calibrate_motors
    from roverd.topics import MOTOR_CMD

    seen: dict = {"cmds": []}

    async def proc(d: CalibrationRun, p: Probe) -> object:
        d.bus.get(MOTOR_CMD).listen("test", lambda m: seen["cmds"].append((m.left, m.right)))
        task = asyncio.create_task(during(d)) if callable(during) else None  # type: ignore[operator]
        try:
            return await calibrate_motors(d, p, duty=0.25, duration_s=spin_s)
        finally:
            await asyncio.sleep(0.3)  # the last MOTOR frame reaches the simulated board
            seen["last_cmd"] = seen["cmds"][-1]
            seen["rover_motors"] = d.simulator.rover.motors
            seen["truth_wheels_mps"] = _truth_wheels(p)
            seen["max_duty"] = max(max(abs(a), abs(b)) for a, b in seen["cmds"])
            if task is not None:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

    try:
        result = on_virtual_time(cfg, proc, disabled=("drive",))
    except CalibrationError as exc:
        result = exc
    return result, seen


def _truth_wheels(p: Probe) -> tuple[float, float]:
    extra = dict(p.truth.extra) if p.truth is not None else {}
    return extra.get("wheel_left_mps", math.nan), extra.get("wheel_right_mps", math.nan)


@pytest.mark.slow
@pytest.mark.parametrize(("sim_wiring", "changes"), [
    ({}, {}),
    ({"sim.right_motor_reversed": True, "sim.left_encoder_reversed": True},
     {"invert_right_motor": True, "invert_left_encoder": True}),
    ({"sim.left_motor_reversed": True, "sim.left_encoder_reversed": True},  # counts up, yet the wheel goes back
     {"invert_left_motor": True, "invert_left_encoder": True}),
], ids=["wired-right", "right-motor-and-left-encoder-reversed", "left-motor-and-encoder-reversed"])
def test_motors_check_on_the_simulator_finds_the_miswiring_and_ends_at_zero(
    sim_wiring: dict[str, bool], changes: dict[str, bool],
) -> None:
    from roverd.calibrate import motors_snippet, report_motors

    cfg = sim_config(**sim_wiring)
    spins, seen = _run_motors_check(cfg)
    assert not isinstance(spins, BaseException), spins
    verdicts, text = report_motors(cfg, spins, "simulator")  # type: ignore[arg-type]
    got = {k: v for vd in verdicts for k, v in vd.changes.items()}
    assert got == changes, text
    assert all(v.problem is None for v in verdicts), text
    for s in spins:  # type: ignore[attr-defined]
        # 0.8 s at 25 % (about 0.3 m/s, 527 counts/m) and the coast: some 120 counts, none on the idle side
        assert 60 <= abs(s.own_counts) <= 300 and abs(s.other_counts) < 5, s
    assert seen["max_duty"] == pytest.approx(0.25)
    assert seen["last_cmd"] == (0.0, 0.0) and seen["rover_motors"] == (0.0, 0.0)
    assert max(abs(v) for v in seen["truth_wheels_mps"]) < 0.01
    # The snippet, pasted into the config, makes the same miswired rover check out right.
    snippet = motors_snippet(cfg, verdicts)
    fixed = sim_config(**sim_wiring, **{f"arduino.{k}": v for k, v in changes.items()})
    for k, v in changes.items():
        assert f"{k} = {str(v).lower()}" in snippet
    if changes:
        spins2, _ = _run_motors_check(fixed)
        assert not isinstance(spins2, BaseException), spins2
        verdicts2, text2 = report_motors(fixed, spins2, "simulator")  # type: ignore[arg-type]
        assert all(v.ok for v in verdicts2), text2


@pytest.mark.slow
def test_motors_check_stops_at_zero_when_the_estop_is_engaged_mid_spin() -> None:
    async def engage(d: CalibrationRun) -> None:
        await asyncio.sleep(2.0)  # mid-way through the left side's 3 s spin (it starts after a ~0.5 s settle)
        d.runtime.safety.engage_estop("test")

    result, seen = _run_motors_check(sim_config(), spin_s=3.0, during=engage)
    assert isinstance(result, CalibrationError) and "e-stop" in str(result)
    assert sum(1 for a, _ in seen["cmds"] if a) < 2.2 * 50  # stopped early: well under the 3 s at 50 Hz
    assert seen["last_cmd"] == (0.0, 0.0) and seen["rover_motors"] == (0.0, 0.0)


def test_motors_spin_stops_at_zero_when_the_encoders_fall_silent() -> None:
    from roverd.bus import Bus
    from roverd.calibrate import MOTOR_STALE_S, spin_side
    from roverd.messages import WheelOdom
    from roverd.topics import MOTOR_CMD, ODOM_WHEEL

    bus = Bus()
    clock = VirtualClock()
    probe = Probe(bus)
    cmds: list[tuple[float, float, float]] = []
    odom_t: list[float] = []
    bus.get(MOTOR_CMD).listen("test", lambda m: cmds.append((clock.now(), m.left, m.right)))
    bus.get(ODOM_WHEEL).listen("test", lambda m: odom_t.append(m.t))

    async def encoders_until_the_motor_runs() -> None:
        while not any(left for _, left, _ in cmds):
            bus.get(ODOM_WHEEL).publish(WheelOdom(t=clock.now(), x_m=0.0, y_m=0.0, yaw_rad=0.0, vx_mps=0.0,
                                                  vyaw_rps=0.0, var_vx=1e-4, var_vyaw=1e-3))
            await clock.sleep(0.02)

    async def main() -> None:
        feeder = asyncio.create_task(encoders_until_the_motor_runs())
        try:
            with pytest.raises(CalibrationError, match="no encoder counts"):
                await spin_side(bus, probe, "left", 0.25, 3.0, 50.0, lambda: None, 2.5, clock)
        finally:
            await asyncio.gather(feeder, return_exceptions=True)
            probe.close()

    clock.run(main())
    running = [t for t, left, _ in cmds if left]
    assert running and cmds[-1][1:] == (0.0, 0.0)
    # Stopped at the first command period past the staleness limit after the last count (virtual time: no
    # scheduling noise), not after the 3 s asked for.
    assert MOTOR_STALE_S - 0.02 - 1e-6 <= running[-1] - odom_t[-1] <= MOTOR_STALE_S + 1e-6
    assert running[-1] - running[0] <= MOTOR_STALE_S + 1e-6
    assert all(left <= 0.25 and right == 0.0 for _, left, right in cmds)


def test_motors_command_refuses_unbounded_duty_and_time(capsys: pytest.CaptureFixture[str]) -> None:
    from roverd.calibrate import cmd_motors

    parser = argparse.ArgumentParser()
    add_calibrate_parser(parser.add_subparsers(dest="command"))
    for argv, word in ((["--duty", "0.9"], "--duty"), (["--spin-s", "10"], "--spin-s"), (["--duty", "0"], "--duty")):
        args = parser.parse_args(["calibrate", "motors", "--sim", *argv])
        assert cmd_motors(args) == 2
        assert word in capsys.readouterr().err


def test_motors_check_asks_the_watcher_and_a_closed_stdin_is_not_an_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    from roverd import calibrate

    answers = iter(["sideways", "B"])
    monkeypatch.setattr("builtins.input", lambda prompt: next(answers))
    assert calibrate._ask_observed("left") == "backward"  # asked again after an answer it does not know
    monkeypatch.setattr("builtins.input", lambda prompt: "?")
    assert calibrate._ask_observed("right") is None

    def closed(prompt: str) -> str:
        raise EOFError

    monkeypatch.setattr("builtins.input", closed)
    assert calibrate._ask_observed("right") is None
    with pytest.raises(CalibrationError, match="--yes"):
        calibrate._confirm_lifted()


def test_a_failed_calibration_is_one_line_and_exit_code_1(monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from roverd import calibrate

    def fails(args: argparse.Namespace) -> int:
        raise CalibrationError("stopped the left spin: the e-stop is engaged")

    monkeypatch.setattr(calibrate, "cmd_motors", fails)
    parser = argparse.ArgumentParser()
    add_calibrate_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["calibrate", "motors", "--sim"])
    assert args.func(args) == 1
    assert capsys.readouterr().err == "calibrate motors: stopped the left spin: the e-stop is engaged\n"
