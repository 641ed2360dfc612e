"""The sonar node: conversion, odom placement, scans, obstacle hold with memory and hysteresis, sweep narrowing."""

from __future__ import annotations

import math

import pytest

from roverd.bus import Bus
from roverd.config import Config
from roverd.messages import SonarEcho, WheelOdom
from roverd.nodes.safety import Safety
from roverd.nodes.sonar import SonarNode
from roverd.topics import ODOM_WHEEL, SONAR_SCAN, SONAR_SWEEP


def echo_for(range_m: float, temperature_c: float = 20.0) -> int:
    return round(2 * range_m / (331.5 + 0.6 * temperature_c) * 1e6)


def odom(bus: Bus, speed: float = 0.0, x: float = 1.0, y: float = 2.0, yaw: float = math.pi / 2) -> None:
    bus.get(ODOM_WHEEL).publish(WheelOdom(t=0, x_m=x, y_m=y, yaw_rad=yaw, vx_mps=speed, vyaw_rps=0,
                                          var_vx=1e-3, var_vyaw=1e-3))


def make(speed: float = 0.0) -> tuple[Bus, SonarNode, Safety, list[tuple[int, int, int]]]:
    bus = Bus()
    safety = Safety(bus)
    sweeps: list[tuple[int, int, int]] = []
    node = SonarNode(bus, Config(), safety)
    bus.get(SONAR_SWEEP).listen("test", lambda c: sweeps.append((c.min_deg, c.max_deg, c.step_deg)))
    odom(bus, speed)
    return bus, node, safety, sweeps


def ping(node: SonarNode, t: float, angle: int, range_m: float | None) -> None:
    node.on_ping(SonarEcho(t=t, device_ms=int(t * 1000), angle_deg=angle,
                           echo_us=0 if range_m is None else echo_for(range_m)))


def test_range_bearing_and_odom_point() -> None:
    _, node, _, _ = make()
    msg = node.on_ping(SonarEcho(t=1.0, device_ms=1000, angle_deg=90, echo_us=echo_for(1.5)))
    assert msg.range_m == pytest.approx(1.5, abs=1e-3) and msg.bearing_rad == pytest.approx(0.0)
    # Rover at (1, 2) facing +y; sensor 0.12 m ahead of the centre: the echo is at (1, 2 + 0.12 + 1.5).
    assert msg.odom_xy_m == pytest.approx((1.0, 3.62), abs=2e-3)
    none = node.on_ping(SonarEcho(t=1.1, device_ms=1100, angle_deg=91, echo_us=0))
    assert none.range_m == math.inf and none.odom_xy_m is None


def test_obstacle_in_cone_holds_until_clear_with_hysteresis() -> None:
    _, node, safety, _ = make(speed=0.5)
    stop = node.stop_distance(0.5)
    assert stop == pytest.approx(0.4 + 0.5 * 0.4 + 0.25 / 3.0)
    ping(node, 1.0, 95, stop - 0.05)
    assert safety.obstacle_hold
    ping(node, 1.1, 95, stop + 0.02)  # inside the hysteresis band: still held
    assert safety.obstacle_hold
    ping(node, 1.2, 95, stop + 0.2)
    assert not safety.obstacle_hold


def test_obstacle_outside_the_cone_does_not_hold() -> None:
    _, node, safety, _ = make(speed=0.5)
    ping(node, 1.0, 30, 0.1)  # 60 deg to the right
    assert not safety.obstacle_hold


def test_the_hold_remembers_while_the_sweep_looks_away() -> None:
    # A car's narrow end straight ahead is seen only by the looks that point at it.
    _, node, safety, _ = make(speed=0.5)
    ping(node, 1.0, 90, 0.5)
    assert safety.obstacle_hold
    for i, angle in enumerate(range(86, 0, -4)):  # the sweep turns away and finds nothing there
        ping(node, 1.1 + 0.1 * i, angle, None)
    node.update_hold(20.0, 0.0)
    assert safety.obstacle_hold
    ping(node, 20.1, 90, None)  # looked again: gone
    assert not safety.obstacle_hold


def test_standing_still_does_not_release_the_hold() -> None:
    bus, node, safety, _ = make(speed=0.5)
    ping(node, 1.0, 90, node.stop_distance(0.5) - 0.1)
    assert safety.obstacle_hold
    odom(bus, speed=0.0)  # stopped: the stop distance for speed 0 is only d0
    ping(node, 1.1, 90, node.stop_distance(0.5) - 0.1)
    assert node.stop_distance(0.5) - 0.1 > node.stop_distance(0.0) + 0.05
    assert safety.obstacle_hold
    ping(node, 1.2, 90, node.stop_distance(0.5) + 0.1)  # reversed clear of where it engaged
    assert not safety.obstacle_hold


def test_turning_away_releases_and_turning_back_holds_again() -> None:
    bus, node, safety, _ = make(speed=0.0)
    ping(node, 1.0, 90, 0.3)
    assert safety.obstacle_hold
    odom(bus, yaw=math.pi / 2 - math.radians(45))  # turned right in place: the echo is 45 deg to the left
    node.update_hold(1.5, 0.0)
    assert not safety.obstacle_hold
    odom(bus)
    node.update_hold(2.0, 0.0)
    assert safety.obstacle_hold


def test_kept_echoes_move_with_the_rover() -> None:
    bus, node, safety, _ = make(speed=0.0)
    ping(node, 1.0, 90, 1.0)  # 1 m ahead, clear of the stop distance
    assert not safety.obstacle_hold
    odom(bus, y=2.7)  # drove 0.7 m north (forward): 0.3 m left
    node.update_hold(2.0, 0.0)
    assert safety.obstacle_hold
    assert node.memory.nearest_in_cone(node.pose(), node.half_angle) == pytest.approx(0.3, abs=3e-3)


def test_kept_echoes_expire() -> None:
    _, node, safety, _ = make(speed=0.5)
    ping(node, 1.0, 90, 0.2)
    assert safety.obstacle_hold
    node.update_hold(1.0 + node.config.sonar.memory_timeout_s + 0.1, 0.5)
    assert not safety.obstacle_hold


def test_a_ping_speaks_for_half_a_sweep_step() -> None:
    _, node, _, sweeps = make(speed=0.5)
    assert node.look_half_angle_rad() == pytest.approx(math.radians(0.6))  # full sweep, 1 deg steps
    ping(node, 1.0, 90, None)
    assert sweeps[-1][2] == 4
    assert node.look_half_angle_rad() == pytest.approx(math.radians(2.1))  # narrowed, 4 deg steps


def test_sweep_narrows_when_driving_forward_and_widens_when_stopped() -> None:
    _, node, _, sweeps = make(speed=0.5)
    ping(node, 1.0, 90, None)
    assert sweeps[-1] == (70, 110, 4)
    node.update_hold(1.1, 0.0)
    assert sweeps[-1] == (0, 180, 1)


def test_a_sweep_reversal_publishes_a_scan() -> None:
    bus, node, _, _ = make()
    scans = bus.get(SONAR_SCAN).subscribe("t")
    for i, angle in enumerate([10, 11, 12, 13, 12]):
        ping(node, 1.0 + i * 0.1, angle, 1.0)
    [scan] = scans.drain()
    assert len(scan.points) == 4
