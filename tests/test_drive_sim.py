"""The drive's Done-when against the simulator over the real serial path (the whole daemon, pty in between).

The step is judged on the wheel speeds the encoder counts give on the firmware's clock (see
calibrate.speeds_from_counts); odom/wheel's own 0.1 s estimate carries the pty's delivery jitter.
They run on virtual time (`roverd.clock.VirtualClock`): the components, the simulator and the test share one
clock that jumps whenever all of them wait, so what is measured (settling, the deadman's delay) carries no
scheduling noise of a loaded machine, and the seconds driven take what the CPU needs for them.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from typing import TypeVar

import pytest

from roverd import config as config_mod
from roverd.calibrate import (
    STEP_OVERSHOOT_MAX,
    STEP_SETTLE_MAX_S,
    CalibrationRun,
    Probe,
    StepMetrics,
    as_step,
    drive_until,
    run_in_daemon,
    stop_and_settle,
    wait_for,
)
from roverd.clock import VirtualClock
from roverd.config import Config
from roverd.core.odometry import WheelOdometry
from roverd.host import RunOptions
from roverd.messages import ArduinoStatus, CmdVel, EncoderTicks, FusedState, MotorCmd, SimTruth
from roverd.params import odometry
from roverd.sim.sensors import SensorReading
from roverd.topics import ARDUINO_ENCODERS, ARDUINO_STATUS, CMD_VEL, FUSION_LOCAL, MOTOR_CMD, SIM_TRUTH

T = TypeVar("T")


def sim_config(**overrides: object) -> Config:
    return config_mod.load(None, overrides={"api.port": 0, **overrides})


def on_virtual_time(cfg: Config, procedure: Callable[[CalibrationRun, Probe], Awaitable[T]]) -> T:
    """run_in_daemon against the simulator, everything on one VirtualClock."""
    clock = VirtualClock()
    return clock.run(run_in_daemon(cfg, RunOptions(sim=True, clock=clock), procedure))


@pytest.mark.parametrize("battery_v", [8.4, 7.0], ids=["full", "sagged"])
def test_step_to_half_a_metre_per_second_full_and_sagged_battery(battery_v: float) -> None:
    from roverd.calibrate import step_response

    cfg = as_step(sim_config(**{"sim.start_battery_v": battery_v}))

    async def step(d: CalibrationRun, p: Probe) -> dict[str, StepMetrics]:
        return await step_response(d, p, 0.5, hold_s=1.5)

    m = on_virtual_time(cfg, step)
    for w in ("left", "right"):
        print(f"{battery_v} V {w}: within 5 % after {m[w].settle_s:.3f} s, overshoot {m[w].overshoot:.1%} "
              f"(odom/wheel's estimate: {m['odom_' + w].settle_s:.3f} s, {m['odom_' + w].overshoot:.1%})")
        assert m[w].settle_s <= STEP_SETTLE_MAX_S
        assert m[w].overshoot <= STEP_OVERSHOOT_MAX
        assert m[w].final_mps == pytest.approx(0.5, rel=0.03)


def test_deadman_zeroes_the_motors_within_the_timeout_plus_one_period() -> None:
    cfg = sim_config()
    motor: list[MotorCmd] = []

    async def teleop_then_silence(d: CalibrationRun, p: Probe) -> tuple[float, float]:
        d.bus.get(MOTOR_CMD).listen("test", motor.append)
        cmd = d.bus.get(CMD_VEL)
        last = [0.0]

        clock = d.clock

        def sent_for(duration_s: float) -> bool:
            now = clock.now()
            cmd.publish(CmdVel(t=now, linear_mps=0.4, angular_rps=0.0, source="api"))
            last[0] = now
            return now - start >= duration_s

        start = clock.now()
        await wait_for(lambda: sent_for(1.0), 5.0, "teleop", poll_s=0.05, clock=clock)
        await wait_for(lambda: clock.now() - last[0] > 1.5, 5.0, "the deadman", clock=clock)
        stopped = next(m.t for m in motor if m.t > last[0] and m.left == 0.0 and m.right == 0.0)
        await stop_and_settle(d.bus, p, clock=clock)
        return last[0], stopped

    last, stopped = on_virtual_time(cfg, teleop_then_silence)
    period = 1.0 / cfg.drive.rate_hz
    driving = [m for m in motor if last - 0.5 < m.t <= last]
    assert driving and all(m.left > 0.1 and m.right > 0.1 for m in driving)
    delay = stopped - last
    print(f"deadman: motor_cmd zero {delay * 1000:.1f} ms after the last teleop command "
          f"(limit {(cfg.drive.deadman_timeout_s + period) * 1000:.0f} ms)")
    assert delay <= cfg.drive.deadman_timeout_s + period
    assert delay >= cfg.drive.deadman_timeout_s - period  # the command really was held for the deadman
    # after it: zero, and only zero
    assert all(m.left == 0.0 and m.right == 0.0 for m in motor if m.t >= stopped)


def test_int32_wrap_and_a_firmware_reset_mid_drive_leave_the_pose_continuous() -> None:
    start_counts = 2**31 - 700  # about 1.3 m before both counters wrap
    cfg = sim_config(**{"sim.encoder_start_counts": start_counts})
    one_tick_m = 1.0 / cfg.geometry.ticks_per_m("left")
    seen: list[EncoderTicks] = []
    events: list[str] = []

    async def drive(d: CalibrationRun, p: Probe) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        d.bus.get(ARDUINO_ENCODERS).listen("test", seen.append)
        d.bus.get(ARDUINO_STATUS).listen("test", lambda s: events.append(s.event) if isinstance(s, ArduinoStatus)
                                         else None)
        sim, clock = d.simulator, d.clock
        assert sim is not None and sim.arduino is not None and sim.rover is not None
        arduino, rover = sim.arduino, sim.rover
        # The physical truth: the wheels' own counts (never wrapped by the board, never reset), sampled with
        # every ENCODERS frame the board sends, integrated offline with the daemon's own odometry maths.
        truth = WheelOdometry(odometry(d.config))
        reset_at: list[float] = []

        next_frame_s = [arduino._next_enc_s]

        def hook(t_s: float, _: list[SensorReading]) -> None:
            # This step sent ENCODERS when the board's next-frame time moved on. (Not device_ms % 20 == 0:
            # after a loop overrun under load the board re-phases its frames off the 20 ms grid, and a reset
            # between two frames then loses the ticks since the last one: the firmware's loss, not ours.)
            sent = arduino._next_enc_s != next_frame_s[0]
            next_frame_s[0] = arduino._next_enc_s
            if sent:
                left, right = rover.encoder_counts()
                truth.update(t_s, left, right)
                # Reset right after a frame, so no ticks are lost between the last frame and the reset (a
                # real board loses those; that is the firmware's loss, not the odometry's).
                # ... and once that frame has left the board: a reset drops what is still in the UART's
                # transmit buffer (as on a real Uno), which under load would be the frame just sent.
                if reset_at and t_s >= reset_at[0] and not arduino._tx:
                    reset_at.clear()
                    arduino.reset()

        remove = arduino.runner.add_hook(hook)
        try:
            await stop_and_settle(d.bus, p, clock=clock)
            o0 = p.odom
            tr0 = truth.update(rover.t_s, *rover.encoder_counts())
            t0 = clock.now()
            await drive_until(d.bus, 0.5, 0.0, lambda: clock.now() - t0 > 3.5, 10.0, clock)
            reset_at.append(rover.t_s)  # past the wrap (about 2.6 s in): reset the board while driving
            await drive_until(d.bus, 0.5, 0.0, lambda: clock.now() - t0 > 5.0, 10.0, clock)
            await stop_and_settle(d.bus, p, clock=clock)
            o1 = p.odom
            tr1 = truth.update(rover.t_s, *rover.encoder_counts())
        finally:
            remove()
        assert o0 is not None and o1 is not None
        daemon_delta = (o1.x_m - o0.x_m, o1.y_m - o0.y_m, o1.yaw_rad - o0.yaw_rad)
        truth_delta = (tr1.x_m - tr0.x_m, tr1.y_m - tr0.y_m, tr1.yaw_rad - tr0.yaw_rad)
        return daemon_delta, truth_delta

    (dx, dy, dyaw), (tx, ty, tyaw) = on_virtual_time(cfg, drive)
    lefts = [m.left_ticks for m in seen]
    assert any(v > 2**31 - 800 for v in lefts) and any(v < -(2**31) + 5000 for v in lefts)  # it wrapped
    assert "reset" in events  # and the board reset mid-drive
    after_reset = [m.left_ticks for m in seen[lefts.index(min(lefts, key=abs)):]]
    assert min(abs(v) for v in after_reset) < 50  # counting from zero again
    assert math.hypot(tx, ty) > 2.0
    err_m = math.hypot(dx - tx, dy - ty)
    print(f"wrap + reset over {math.hypot(tx, ty):.2f} m: pose differs from the unbroken count by "
          f"{err_m * 1000:.2f} mm (one tick {one_tick_m * 1000:.2f} mm), "
          f"yaw by {math.degrees(abs(dyaw - tyaw)):.4f} deg")
    assert err_m < one_tick_m
    b = cfg.geometry.track_m * cfg.geometry.skid_multiplier
    assert abs(dyaw - tyaw) < one_tick_m / b


def test_a_zero_command_stops_the_rover_within_half_a_second() -> None:
    # The page's stop: driving at its 0.5 m/s max speed with commands at its 20 Hz, then a zero. Judged on what
    # the page shows (the local estimate, fusion/local, below 0.05 m/s) and on the simulator's truth, from the
    # instant the zero is published, on virtual time (test_page measures the same on a shared machine's clock).
    cfg = sim_config()
    local: list[FusedState] = []
    truth: list[SimTruth] = []

    async def drive_then_zero(d: CalibrationRun, p: Probe) -> float:
        d.bus.get(FUSION_LOCAL).listen("test", local.append)
        d.bus.get(SIM_TRUTH).listen("test", truth.append)
        cmd, clock = d.bus.get(CMD_VEL), d.clock
        start = clock.now()

        def sending(linear_mps: float, until_s: float) -> bool:
            cmd.publish(CmdVel(t=clock.now(), linear_mps=linear_mps, angular_rps=0.0, source="ws"))
            return clock.now() - start >= until_s

        await wait_for(lambda: sending(0.5, 2.0), 5.0, "driving", poll_s=0.05, clock=clock)
        zero_t = clock.now()
        await wait_for(lambda: sending(0.0, 3.5), 5.0, "stopping", poll_s=0.05, clock=clock)
        await stop_and_settle(d.bus, p, clock=clock)
        return zero_t

    zero_t = on_virtual_time(cfg, drive_then_zero)
    before = [s for s in local if zero_t - 0.3 <= s.t <= zero_t]
    assert before and all(s.vx_mps > 0.4 for s in before), before[-3:]
    shown = next(s.t for s in local if s.t > zero_t and abs(s.vx_mps) < 0.05) - zero_t
    real = next(s.t for s in truth if s.t > zero_t and abs(s.vx_mps) < 0.05) - zero_t
    print(f"stop from 0.5 m/s: the estimate under 0.05 m/s after {shown:.3f} s, the rover itself after {real:.3f} s")
    assert real <= shown + 0.05  # the estimate does not claim a stop before the rover has one
    assert shown <= 0.5
    assert all(abs(s.vx_mps) < 0.05 for s in local if s.t > zero_t + 0.6)  # and it stays stopped
