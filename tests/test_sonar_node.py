"""The sonar node: conversion, odom placement, scans, obstacle hold with hysteresis, sweep narrowing."""

from __future__ import annotations

import math

import pytest

from roverd.bus import Bus
from roverd.config import Config
from roverd.messages import SonarEcho, WheelOdom
from roverd.nodes.safety import Safety
from roverd.nodes.sonar import SonarNode
from roverd.topics import ODOM_WHEEL, SONAR_SCAN


def echo_for(range_m: float, temperature_c: float = 20.0) -> int:
    return round(2 * range_m / (331.5 + 0.6 * temperature_c) * 1e6)


def make(speed: float = 0.0) -> tuple[Bus, SonarNode, Safety, list[tuple[int, int, int]]]:
    bus = Bus()
    safety = Safety(bus)
    sweeps: list[tuple[int, int, int]] = []
    node = SonarNode(bus, Config(), safety, set_sweep=lambda a, b, c: sweeps.append((a, b, c)))
    bus.get(ODOM_WHEEL).publish(WheelOdom(t=0, x_m=1.0, y_m=2.0, yaw_rad=math.pi / 2, vx_mps=speed, vyaw_rps=0,
                                          var_vx=1e-3, var_vyaw=1e-3))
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
    assert stop == pytest.approx(0.3 + 0.5 * 0.4 + 0.25 / 3.0)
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


def test_stale_cone_readings_expire() -> None:
    _, node, safety, _ = make(speed=0.5)
    ping(node, 1.0, 90, 0.2)
    assert safety.obstacle_hold
    node.update_hold(1.0 + node.fresh_s + 0.1, 0.5)
    assert not safety.obstacle_hold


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
