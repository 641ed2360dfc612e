"""Sensors that fall silent with their ports open: the estimate stops with the rover and says it is stale.

The simulator drives at 0.3 m/s through the daemon's nodes on virtual time (sim/headless.py); for 6 s every
device (or the Arduino alone) sends nothing and MOTOR frames are lost, so the firmware's watchdog stops the
motors. The engine-level tests feed messages with explicit times.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from roverd.bus import Bus
from roverd.config import Config, ConfigError, load
from roverd.core.odometry import WheelOdometry
from roverd.messages import FusedState, SimTruth, WheelOdom
from roverd.nodes.fusion import build_engines
from roverd.sim.headless import Silence, run_headless
from roverd.sim.scenarios import Scenario, Segment
from roverd.topics import FUSION_GLOBAL, FUSION_LOCAL, SIM_TRUTH

SILENT_FROM, SILENT_TO = 4.0, 10.0
MAX_SILENT_MOTION_M = 0.3
RECONNECT_TOLERANCE_M = 0.02


def _silent_drive(silence: Silence) -> dict[str, list[Any]]:
    """0.3 m/s straight for 10 s (the joystick held through the silence), then standing for 2 s."""
    got: dict[str, list[Any]] = {"local": [], "global": [], "truth": []}

    def observe(bus: Bus) -> None:
        bus.get(FUSION_LOCAL).listen("test", got["local"].append)
        bus.get(FUSION_GLOBAL).listen("test", got["global"].append)
        bus.get(SIM_TRUTH).listen("test", got["truth"].append)

    scenario = Scenario("straight", "0.3 m/s, then stop", (Segment(SILENT_TO, 0.3), Segment(2.0, 0.0)))
    run_headless(Config(), scenario, silence=silence, watch=observe)
    return got


def _last_before(states: list[Any], t: float) -> Any:
    return [s for s in states if s.t < t][-1]


def _moved(a: FusedState | SimTruth, b: FusedState | SimTruth) -> float:
    return math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)


def _check(got: dict[str, list[Any]], silent_sensors: dict[str, tuple[str, ...]]) -> None:
    truth = got["truth"]
    before, at_end = _last_before(truth, SILENT_FROM), _last_before(truth, SILENT_TO)
    assert 0.05 < _moved(before, at_end) < 0.2  # the rover coasts to a stop after the watchdog
    for chain in ("local", "global"):
        states: list[FusedState] = got[chain]
        start, end = _last_before(states, SILENT_FROM), _last_before(states, SILENT_TO)
        assert start.vx_mps == pytest.approx(0.3, abs=0.03) and not start.stale
        assert _moved(start, end) <= MAX_SILENT_MOTION_M, chain
        assert end.stale and end.silent == silent_sensors[chain] and abs(end.vx_mps) < 0.01
        # Reconnection: over the next second the estimate moves no more than the rover does.
        for s in (s for s in states if SILENT_TO <= s.t < SILENT_TO + 1.0):
            true_motion = _moved(at_end, _last_before(truth, s.t + 1e-6))
            assert _moved(end, s) <= true_motion + RECONNECT_TOLERANCE_M, (chain, s.t)
        assert not states[-1].stale and states[-1].silent == ()


def test_every_sensor_silent_for_6_s_stops_the_estimate_and_reconnecting_does_not_jump() -> None:
    # a pulled USB cable and a hung phone: the Uno reboots when the cable is back, so its counts restart at 0
    got = _silent_drive(Silence(SILENT_FROM, SILENT_TO, arduino=True, phone=True, reset=True))
    _check(got, {"local": ("odom", "imu"), "global": ("odom", "imu", "gps")})


def test_arduino_alone_silent_stops_the_estimate_and_its_counts_continue_after_the_reconnect() -> None:
    got = _silent_drive(Silence(SILENT_FROM, SILENT_TO, arduino=True, phone=False, reset=False))
    _check(got, {"local": ("odom",), "global": ("odom",)})


# -- the engine, with explicit time ---------------------------------------------------------------------------


def _wheel(t: float, v: float) -> WheelOdom:
    return WheelOdom(t=t, x_m=0, y_m=0, yaw_rad=0, vx_mps=v, vyaw_rps=0.0, var_vx=1e-3, var_vyaw=1e-3)


def _drive_then_silence(cfg: Config, name: str = "wheel", source: str = "odom/wheel") -> list[FusedState]:
    """2 s at 0.3 m/s (wheel twists at 50 Hz, steps at 30 Hz), 6 s of nothing, 1 s standing."""
    engine = build_engines(cfg, [name])[name]
    out: list[FusedState] = []
    k = 0
    for i in range(1, 9 * 30 + 1):
        now = i / 30.0
        while (k + 1) * 0.02 <= now:
            k += 1
            t = k * 0.02
            if t <= 2.0:
                engine.add(source, _wheel(t, 0.3))
            elif t > 8.0:
                engine.add(source, _wheel(t, 0.0))
        est = engine.step(now)
        assert est is not None
        out.append(est)
    return out


def test_engine_fuses_zero_velocity_once_the_watchdog_has_stopped_the_wheels() -> None:
    states = _drive_then_silence(Config())
    at_2 = _last_before(states, 2.01)
    held = [s for s in states if 2.0 < s.t <= 8.0]
    # until 0.35 s after the last twist the rover may still run: the estimate goes on at 0.3 m/s ...
    assert not any(s.stale for s in held if s.t <= 2.35) and all(s.stale for s in held if s.t > 2.36)
    assert all(s.silent == ("odom",) for s in held if s.t > 2.36)
    # ... and then stands: 0.3 m/s x 0.35 s, not 0.3 m/s x 6 s
    assert _moved(at_2, held[-1]) == pytest.approx(0.3 * 0.35, abs=0.03)
    assert _moved(_last_before(states, 3.0), held[-1]) < 0.005
    assert abs(held[-1].vx_mps) < 1e-3
    after = [s for s in states if s.t > 8.0]
    assert max(_moved(held[-1], s) for s in after) < 0.005 and not after[-1].stale


def test_robot_localizations_behaviour_is_kept_when_configured() -> None:
    odom = {"source": "odom/wheel", "kind": "odometry", "config": WHEEL_TWIST}
    cfg = load_with({"fusion": {"local": "wheel", "global": "", "configs": {
        "wheel": {"stop_when_wheels_silent": False, "sensors": {"odom": odom}}}}})
    states = _drive_then_silence(cfg)
    held = _last_before(states, 8.0)
    assert _moved(_last_before(states, 2.01), held) > 1.5  # the last velocity drives on for 6 s
    assert held.stale and held.silent == ("odom",)  # stale all the same: nothing measures the motion


def test_a_bags_odometry_is_not_stopped_its_robot_has_another_watchdog() -> None:
    cfg = load_with({"fusion": {"local": "bag", "global": "", "configs": {"bag": {"sensors": {"odom": {
        "source": "bag/odom", "kind": "odometry", "config": WHEEL_TWIST}}}}}})
    engine = build_engines(cfg, ["bag"])["bag"]
    for k in range(1, 101):
        engine.add("bag/odom", _wheel(k * 0.02, 0.3))  # type: ignore[arg-type]
    engine.step(2.0)
    est = engine.step(5.0)
    assert est is not None and est.stale and est.vx_mps == pytest.approx(0.3, abs=0.01)
    assert engine.standstills == 0


WHEEL_TWIST = [False] * 6 + [True, True, False, False, False, True] + [False] * 3


def load_with(data: dict[str, Any]) -> Config:
    return Config.model_validate(data)


def test_silent_after_shorter_than_the_motor_watchdog_is_refused(tmp_path: Any) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[fusion]\nlocal = "wheel"\nglobal = ""\n'
                   '[fusion.configs.wheel.sensors.odom]\nsource = "odom/wheel"\nkind = "odometry"\n'
                   f"config = {str(WHEEL_TWIST).lower()}\nsilent_after_s = 0.2\n")
    with pytest.raises(ConfigError) as exc:
        load(bad)
    assert "fusion.configs.wheel.sensors.odom.silent_after_s" in str(exc.value)
    assert "motor_timeout_ms" in str(exc.value)


# -- odometry across a reconnect ------------------------------------------------------------------------------


def test_counts_that_continue_through_a_reconnect_are_not_taken_as_ticks_since_a_reset() -> None:
    odo = WheelOdometry()
    odo.update(0.0, 0, 0)
    odo.update(6.0, 1500, 1500)  # 2.8 m driven, within rebase_max_ticks
    before = odo.update(6.02, 1500, 1500)
    odo.rebase()  # the link came back: a new session
    after = odo.update(12.0, 1510, 1510)  # the board kept counting: 10 ticks coasted meanwhile
    assert after.rebased and after.left_ticks_total - before.left_ticks_total == 10
    odo.rebase()
    reset = odo.update(12.5, 3, 3)  # a rebooted board counts from 0 again
    assert reset.left_ticks_total - after.left_ticks_total == 3
