"""Simulator physics: analytic kinematics, motor lag, battery sag and cut-off, slip, collisions."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from roverd.sim.physics import PhysicsParams, SkidSteerPhysics
from roverd.sim.rover import RoverParams, SimRover
from roverd.sim.sensors import SensorReading
from roverd.sim.world import Datum, Pose2D, Rect, World

TAU_S = 0.1
NOISELESS = replace(PhysicsParams().noiseless(), battery_run_time_s=math.inf)


def empty_world(*rects: Rect) -> World:
    return World(
        name="test",
        datum=Datum(27.0, -82.0),
        bounds_m=(-100.0, -100.0, 100.0, 100.0),
        start=Pose2D(0.0, 0.0, 0.0),
        rects=rects,
    )


def arc_length_m(v_mps: float, t_s: float, tau_s: float = TAU_S) -> float:
    """Distance covered from rest after a step to v_mps, through a first-order lag."""
    return v_mps * (t_s - tau_s * (1.0 - math.exp(-t_s / tau_s)))


def drive(params: PhysicsParams, left: float, right: float, t_s: float, world: World | None = None,
          seed: int = 0) -> SkidSteerPhysics:
    ph = SkidSteerPhysics(params, world, np.random.default_rng(seed), Pose2D(0.0, 0.0, 0.0))
    for _ in range(round(t_s * params.step_hz)):
        ph.step(left, right)
    return ph


def test_full_command_is_200_rpm_of_a_4_75_inch_wheel() -> None:
    p = PhysicsParams()
    assert p.max_speed_mps == pytest.approx(200 / 60 * math.pi * 0.1207, rel=1e-9)
    assert p.max_speed_mps == pytest.approx(1.264, abs=1e-3)
    assert 1.5 <= p.track_multiplier <= 1.9


@pytest.mark.parametrize("cmd", [0.25, 0.5, 1.0, -0.6])
def test_straight_drive_matches_lagged_kinematics(cmd: float) -> None:
    t = 6.0
    ph = drive(NOISELESS, cmd, cmd, t)
    v = cmd * NOISELESS.max_speed_mps
    # Bound: the discrete integration of the lag is within one step of travel (v dt = 6 mm at full speed).
    assert ph.x_m == pytest.approx(arc_length_m(v, t), abs=abs(v) * NOISELESS.dt_s)
    assert ph.y_m == pytest.approx(0.0, abs=1e-12)
    assert ph.yaw_rad == pytest.approx(0.0, abs=1e-12)
    assert ph.v_mps == pytest.approx(v, rel=1e-6)


@pytest.mark.parametrize(("left", "right"), [(0.3, 0.6), (0.8, 0.2), (-0.4, -0.1)])
def test_constant_curvature_drive_stays_on_the_analytic_circle(left: float, right: float) -> None:
    p = NOISELESS
    vl, vr = left * p.max_speed_mps, right * p.max_speed_mps
    v, w = (vl + vr) / 2, (vr - vl) / p.effective_track_m
    radius = v / w
    t = 7.0
    ph = drive(p, left, right, t)
    # Both wheels lag identically, so the curvature is constant from the first step: a circle of radius v/w.
    theta = arc_length_m(v, t) / radius
    assert ph.x_m == pytest.approx(radius * math.sin(theta), abs=0.01)
    assert ph.y_m == pytest.approx(radius * (1.0 - math.cos(theta)), abs=0.01)
    assert math.remainder(ph.yaw_rad - theta, math.tau) == pytest.approx(0.0, abs=0.01)
    assert ph.w_rps == pytest.approx(w, rel=1e-6)


def test_spin_in_place_turns_with_the_effective_track() -> None:
    p = NOISELESS
    ph = drive(p, -0.5, 0.5, 3.0)
    assert math.hypot(ph.x_m, ph.y_m) < 1e-9
    assert ph.w_rps == pytest.approx(p.max_speed_mps / p.effective_track_m, rel=1e-6)
    geometric = drive(replace(p, track_multiplier=1.0), -0.5, 0.5, 3.0)
    assert geometric.w_rps / ph.w_rps == pytest.approx(p.track_multiplier, rel=1e-6)


def test_motor_lag_reaches_63_percent_after_one_time_constant() -> None:
    ph = drive(NOISELESS, 1.0, 1.0, TAU_S)
    assert ph.v_mps / NOISELESS.max_speed_mps == pytest.approx(1 - math.exp(-1), abs=0.01)


def test_speed_is_proportional_to_battery_voltage() -> None:
    full = drive(NOISELESS, 0.7, 0.7, 2.0)
    low = drive(replace(NOISELESS, start_battery_v=7.2), 0.7, 0.7, 2.0)
    assert low.v_mps / full.v_mps == pytest.approx(7.2 / 8.4, rel=1e-6)


def test_battery_sag_slows_the_rover_then_cuts_off_at_6_volts() -> None:
    p = replace(NOISELESS, battery_run_time_s=60.0, idle_load=0.0)
    ph = SkidSteerPhysics(p, None, np.random.default_rng(0), Pose2D(0.0, 0.0, 0.0))
    speeds, volts = [], []
    for k in range(round(70.0 * p.step_hz)):
        ph.step(1.0, 1.0)
        if k % 200 == 199:
            speeds.append(ph.v_mps)
            volts.append(ph.battery_v)
    # Full command drains full -> cut-off in battery_run_time_s: 8.4 V to 6.0 V in 60 s.
    assert volts[29] == pytest.approx(8.4 - 2.4 * 30 / 60, abs=0.01)
    assert speeds[29] / speeds[1] == pytest.approx(volts[29] / volts[1], rel=0.01)
    assert speeds[55] < 0.75 * speeds[1]
    assert ph.cut_off
    assert ph.battery_v == pytest.approx(6.0)
    assert abs(ph.v_mps) < 1e-6  # motors stopped well before t = 70 s


def test_rover_stops_at_a_wall_and_can_back_away() -> None:
    wall = Rect(3.0, 0.0, 0.2, 4.0)  # faces x = 2.9
    world = empty_world(wall)
    p = NOISELESS
    ph = SkidSteerPhysics(p, world, np.random.default_rng(0), Pose2D(0.0, 0.0, 0.0))
    max_x = 0.0
    for _ in range(round(6.0 * p.step_hz)):
        ph.step(1.0, 1.0)
        max_x = max(max_x, ph.x_m)
    assert max_x <= 2.9 - p.radius_m + 1e-9
    assert ph.x_m == pytest.approx(2.9 - p.radius_m, abs=0.01)
    assert ph.blocked and ph.collisions == 1
    assert ph.wheel_l_rad > 2 * (ph.x_m / p.wheel_radius_m)  # wheels slipped while pushing
    for _ in range(round(1.0 * p.step_hz)):
        ph.step(-0.5, -0.5)
    assert not ph.blocked
    assert ph.x_m < 2.9 - p.radius_m - 0.3


def test_track_slip_varies_with_the_configured_spread() -> None:
    p = replace(PhysicsParams(), track_slip_tau_s=0.2, yaw_noise_rad_per_sqrt_s=0.0, longitudinal_slip_std=0.0)
    ph = SkidSteerPhysics(p, None, np.random.default_rng(3), Pose2D(0.0, 0.0, 0.0))
    rates = []
    for k in range(round(200.0 * p.step_hz)):
        ph.step(-0.5, 0.5)
        if k > 200 and k % 20 == 0:
            rates.append(ph.w_rps)
    track = 2 * 0.5 * p.max_speed_mps / np.array(rates)
    rel = track / p.effective_track_m - 1.0
    assert float(np.mean(rel)) == pytest.approx(0.0, abs=0.005)
    assert float(np.std(rel)) == pytest.approx(p.track_slip_std, rel=0.15)


def test_yaw_disturbance_is_a_random_walk_of_the_configured_density() -> None:
    p = replace(PhysicsParams().noiseless(), yaw_noise_rad_per_sqrt_s=0.004, battery_run_time_s=math.inf)
    t = 20.0
    yaws = [drive(p, 1.0, 1.0, t, seed=s).yaw_rad for s in range(60)]
    # Heading std = density * sqrt(t) at full speed (the lag's first 0.1 s barely matters).
    assert float(np.std(yaws)) == pytest.approx(0.004 * math.sqrt(t), rel=0.25)


def test_same_seed_same_run_different_seed_different_run() -> None:
    def run(seed: int) -> list[SensorReading]:
        rover = SimRover(params=RoverParams(), seed=seed)
        rover.set_motors(0.6, 0.4)
        return rover.run_for(5.0)

    a, b, c = run(7), run(7), run(8)
    assert a == b
    assert a != c
