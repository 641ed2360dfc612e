"""Simulator scenarios: the thesis loop closes and stays in the lot; straight line and spin."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from roverd.sim.physics import PhysicsParams
from roverd.sim.rover import RoverParams
from roverd.sim.scenarios import SCENARIOS, feed_forward, field_loop, run_scenario, spin_in_place, straight_line
from roverd.sim.sensors import GpsReading, ImuReading, SonarReading
from roverd.sim.world import load_world

WORLD = load_world()
NOISELESS = RoverParams().noiseless()
NO_SAG = replace(NOISELESS, physics=replace(NOISELESS.physics, battery_run_time_s=math.inf))


def test_scenarios_are_registered_and_the_loop_lasts_5_5_minutes() -> None:
    assert set(SCENARIOS) == {"field_loop", "straight_20m", "spin"}
    loop = field_loop()
    assert loop.duration_s == pytest.approx(330.0)
    assert loop.request(-1.0) == (0.0, 0.0) and loop.request(331.0) == (0.0, 0.0)
    assert loop.request(0.5) == (0.0, 0.0)  # standing still at first, as the recording began


def test_feed_forward_inverts_the_nominal_kinematics_and_keeps_curvature_when_saturated() -> None:
    p = PhysicsParams()
    left, right = feed_forward(0.5, 0.8, p)
    v = (left + right) / 2 * p.max_speed_mps
    w = (right - left) * p.max_speed_mps / p.effective_track_m
    assert (v, w) == pytest.approx((0.5, 0.8))
    left, right = feed_forward(2.0, 1.0, p)
    assert max(abs(left), abs(right)) == pytest.approx(1.0)
    assert (right - left) / (right + left) * 2 / p.effective_track_m == pytest.approx(1.0 / 2.0)


def test_noiseless_loop_closes_exactly_without_battery_sag() -> None:
    run = run_scenario(field_loop(), WORLD, NO_SAG, keep_readings=False)
    # Opposite legs cancel and the four identical turns make 360 deg; only integration error remains.
    assert run.loop_closure_m < 0.05
    assert math.remainder(run.final.yaw_rad - run.start.yaw_rad, math.tau) == pytest.approx(0.0, abs=0.005)


def test_battery_sag_alone_opens_the_open_loop_drive_a_little() -> None:
    run = run_scenario(field_loop(), WORLD, NOISELESS, keep_readings=False)
    # ~0.05 V of sag over 5.5 min makes later legs and turns ~0.5 % short: the open-loop feed-forward
    # does not know the voltage (the daemon's PID would), so the loop misses by a few decimetres.
    assert 8.3 < run.final.battery_v < 8.39
    assert 0.1 < run.loop_closure_m < 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_loop_ends_near_the_start_inside_the_lot_without_collisions(seed: int) -> None:
    run = run_scenario(field_loop(), WORLD, RoverParams(), seed)
    # Open loop, the random track slip (2 %) mis-sizes each 90 deg turn by ~2 deg and the error carries
    # down 40 m legs: over seeds 0-29 the loop closes within 0.35-4.7 m (median 1.9 m); one seed in 30
    # (29) drifts into the island's parked cars, as an open-loop drive without a driver's eye can.
    assert run.loop_closure_m < 4.0
    assert run.final.collisions == 0
    assert all(WORLD.inside_bounds(x, y) for x, y in zip(run.x_m, run.y_m, strict=True))
    clearance = min(WORLD.clearance_m(x, y) for x, y in zip(run.x_m[::10], run.y_m[::10], strict=True))
    assert clearance > RoverParams().physics.radius_m
    span_x, span_y = np.ptp(run.x_m), np.ptp(run.y_m)
    assert 38 < span_x < 44 and 21 < span_y < 27  # a 40 m x 22 m rectangle
    kinds = {type(r) for r in run.readings}
    assert {ImuReading, GpsReading, SonarReading} <= kinds
    echoes = [r for r in run.readings if isinstance(r, SonarReading) and r.echo_us > 0]
    assert len(echoes) > 80  # the island's parked cars, 2.5 m to the left along the long legs


def test_straight_20m_scenario_travels_20_m() -> None:
    run = run_scenario(straight_line(), WORLD, NO_SAG, keep_readings=False)
    # The lag loses v tau when starting and gives it back when stopping.
    assert run.loop_closure_m == pytest.approx(20.0, abs=0.02)
    assert run.final.y_m == pytest.approx(run.start.y_m, abs=1e-6)


def test_spin_scenario_turns_in_place() -> None:
    sc = spin_in_place(turns=2.0, rate_rps=1.0)
    run = run_scenario(sc, WORLD, NO_SAG, keep_readings=False)
    assert run.loop_closure_m < 1e-6
    assert math.remainder(run.final.yaw_rad - run.start.yaw_rad, math.tau) == pytest.approx(0.0, abs=0.01)
    yaw = np.unwrap(run.yaw_rad)
    assert yaw[-1] - yaw[0] == pytest.approx(2 * math.tau, abs=0.05)
