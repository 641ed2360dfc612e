"""Every fact of the state document lives on a topic: a recording of those topics gives the same document.

The real Arduino link over a pseudo-terminal, the safety, drive and sonar nodes and the recorder on one bus.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from roverd import topics
from roverd.api.state import build_state
from roverd.bus import Bus
from roverd.config import Config, parse
from roverd.links.arduino import ArduinoLink
from roverd.links.health import HealthPublisher, phone_flags, phone_health
from roverd.messages import CmdVel, SonarEcho, SweepCmd, WheelOdom
from roverd.nodes.drive import DriveNode
from roverd.nodes.safety import Safety
from roverd.nodes.sonar import SonarNode
from roverd.protocol import wire
from roverd.record.reader import read_log
from roverd.record.writer import Recorder
from roverd.runtime import Runtime
from tests.helpers.pty_device import PtyDevice

pytestmark = pytest.mark.timeout(30)

# The parts of the state document that are facts about the rover (not the time it was built at).
FACTS = ("mode", "drive", "safety", "links", "wheels", "sonar", "gps", "map", "fusion")


@dataclass
class Rover:
    bus: Bus
    config: Config
    runtime: Runtime
    device: PtyDevice
    link: ArduinoLink
    safety: Safety
    drive: DriveNode
    sonar: SonarNode
    recorder: Recorder
    path: Path


@pytest.fixture
async def rover(tmp_path: Path) -> AsyncIterator[Rover]:
    cfg = parse({"arduino": {"port": str(tmp_path / "arduino")}})
    bus = Bus()
    rt = Runtime(config=cfg, bus=bus)
    recorder = Recorder(bus, topics.ALL, poll_s=0.01)
    path = recorder.start(tmp_path / "run.mcap")
    rec_task = asyncio.create_task(recorder.run(), name="recorder")
    device = PtyDevice(tmp_path / "arduino")
    device.plug()
    link = ArduinoLink(bus, cfg.arduino)
    link_task = asyncio.create_task(link.run(), name="arduino_link")
    safety = Safety(bus)
    rt.safety = safety
    rover = Rover(bus, cfg, rt, device, link, safety, DriveNode(bus, cfg, safety, rt), SonarNode(bus, cfg, safety),
                  recorder, path)
    try:
        async with asyncio.timeout(5):
            await link.connected.wait()
        yield rover
    finally:
        for task in (link_task, rec_task):
            task.cancel()
        await asyncio.gather(link_task, rec_task, return_exceptions=True)
        await link.close()
        await device.unplug()
        rover.drive.close()
        rover.sonar.close()
        recorder.close()


def odom(bus: Bus, t: float, speed_mps: float) -> None:
    bus.get(topics.ODOM_WHEEL).publish(WheelOdom(t=t, x_m=0.0, y_m=0.0, yaw_rad=0.0, vx_mps=speed_mps, vyaw_rps=0.0,
                                                 var_vx=1e-3, var_vyaw=1e-3, left_mps=speed_mps,
                                                 right_mps=speed_mps))


def ping(rover: Rover, t: float, angle_deg: int, range_m: float) -> None:
    echo_us = int(round(2 * range_m / 343.2 * 1e6))
    rover.sonar.on_ping(SonarEcho(t=t, device_ms=int(t * 1000), angle_deg=angle_deg, echo_us=echo_us))


def replayed_state(path: Path, config: Config) -> dict[str, Any]:
    """The state document built from nothing but the recording's messages, published in log order."""
    bus = Bus()
    for topic, msg in read_log(path):
        bus.topic(topic, type(msg)).publish(msg)
    return build_state(bus, Runtime(config=config, bus=bus))


async def test_a_sweep_the_sonar_node_asks_for_reaches_the_arduino_and_the_recording(rover: Rover) -> None:
    now = time.monotonic()
    odom(rover.bus, now, 0.5)  # driving forward: the sweep narrows to the cone ahead
    ping(rover, now, 90, 2.5)
    narrow = rover.bus.get(topics.SONAR_SWEEP).last
    assert narrow is not None and (narrow.min_deg, narrow.max_deg, narrow.step_deg) == (70, 110, 4)
    for _ in range(200):  # the CONFIG frame crosses the pty: up to 2 s
        configs = [d.frame for d in rover.device.received if isinstance(d.frame, wire.Config)]
        if configs and configs[-1].sweep_min_deg == 70:  # (the start-up CONFIG may still be on its way)
            break
        await asyncio.sleep(0.01)
    assert configs, "no CONFIG frame reached the Arduino"
    config = configs[-1]
    assert (config.sweep_min_deg, config.sweep_max_deg, config.step_deg) == (70, 110, 4)
    odom(rover.bus, now + 0.1, 0.0)  # stopped: the full sweep again
    ping(rover, now + 0.1, 90, 2.5)
    rover.recorder.stop()
    sweeps = [m for topic, m in read_log(rover.path) if topic == "sonar/sweep"]
    assert sweeps == [SweepCmd(t=now, min_deg=70, max_deg=110, step_deg=4),
                      SweepCmd(t=now + 0.1, min_deg=0, max_deg=180, step_deg=1)]


async def test_the_state_built_from_a_recording_equals_the_live_one(rover: Rover) -> None:
    bus = rover.bus
    t0 = time.monotonic()
    odom(bus, t0, 0.3)
    bus.get(topics.CMD_VEL).publish(CmdVel(t=t0, linear_mps=0.3, angular_rps=0.1, source="ws"))
    ping(rover, t0, 90, 0.3)  # an obstacle close ahead: forward motion held
    rover.drive.step(t0 + 0.01)
    await asyncio.sleep(0.6)  # the link's health goes out twice a second
    rover.drive.step(time.monotonic())
    live = build_state(bus, rover.runtime)
    assert live["mode"] == "idle"  # the ws command is 0.6 s old: past the 0.5 s deadman
    assert live["drive"]["holds"] == ["obstacle", "deadman", "odom_stale"]
    assert live["drive"]["limits"]["max_forward_mps"] == 0.0 and live["safety"]["obstacle_hold"] is True
    assert live["links"]["arduino"]["connected"] is True and live["links"]["arduino"]["frames"] > 10
    rover.recorder.stop()
    replayed = replayed_state(rover.path, rover.config)
    for key in FACTS:
        assert replayed[key] == live[key], key


async def test_the_recorded_mode_follows_teleop_the_deadman_and_the_estop(rover: Rover) -> None:
    bus = rover.bus
    t0 = time.monotonic()
    odom(bus, t0, 0.0)
    bus.get(topics.CMD_VEL).publish(CmdVel(t=t0, linear_mps=0.2, angular_rps=0.0, source="api"))
    rover.drive.step(time.monotonic())
    teleop = build_state(bus, rover.runtime)
    assert teleop["mode"] == "teleop" and teleop["drive"]["source"] == "api"
    assert teleop["drive"]["request"] == {"linear_mps": 0.2, "angular_rps": 0.0}
    assert math.isclose(teleop["drive"]["limits"]["max_linear_mps"], rover.config.drive.max_linear_mps)
    rover.safety.engage_estop("test")
    assert build_state(bus, rover.runtime)["mode"] == "estop"  # latched at once, before the next drive period
    rover.drive.step(time.monotonic())
    rover.safety.release_estop("test")
    rover.drive.step(time.monotonic())  # released since the last period: still stopped in this one
    held = build_state(bus, rover.runtime)
    # the mode follows the latch (released: idle, as the rover is); the drive block says it still holds
    assert held["mode"] == "idle" and "estop" in held["drive"]["holds"]
    rover.drive.step(time.monotonic())
    after = build_state(bus, rover.runtime)
    # The command given before the release never resumes: the drive node selects nothing.
    assert after["mode"] == "idle" and after["drive"]["source"] == "none"
    rover.recorder.stop()
    modes = [(m.mode, m.source) for topic, m in read_log(rover.path) if topic == "drive/status"]
    # The period after the release drops the old command (source none) and is still stopped.
    assert modes == [("teleop", "api"), ("estop", "api"), ("estop", "none"), ("idle", "none")]


def test_link_health_goes_out_at_once_on_a_flag_change_and_otherwise_twice_a_second() -> None:
    bus = Bus()
    sent = []
    bus.get(topics.LINK_PHONE).listen("test", sent.append)
    health = HealthPublisher(bus.get(topics.LINK_PHONE), phone_flags, lambda h: h.t)
    stats: dict[str, Any] = {"connected": False, "configured": True, "imu_samples": 0,
                             "streams": {"ws://phone:8080": False}}
    for k in range(80):  # 5 s of exports every 1/16 s (exact in binary), counters moving
        t = k / 16
        stats["imu_samples"] = 10 * k
        if k == 26:  # the stream comes up at 1.625 s, between two periodic messages
            stats.update(connected=True, streams={"ws://phone:8080": True})
        health.offer(phone_health(t, stats))
    # The first, every 0.5 s, the connection at once, then every 0.5 s from it.
    assert [m.t for m in sent] == [0.0, 0.5, 1.0, 1.5, 1.625, 2.125, 2.625, 3.125, 3.625, 4.125, 4.625]
    assert [m.connected for m in sent] == [False] * 4 + [True] * 7
    assert sent[-1].streams == (("ws://phone:8080", True),) and sent[-1].imu_samples == 740


def test_health_built_only_when_wanted_goes_out_as_when_built_at_every_offer() -> None:
    """A link asks `wants` with the flags of its counters and builds the message only then: the same messages
    at the same times as offering one at every export, and no message built that is not sent."""
    from roverd.links.health import phone_stats_flags

    runs: list[list[Any]] = []
    built = 0
    for lazy in (False, True):
        bus = Bus()
        sent: list[Any] = []
        bus.get(topics.LINK_PHONE).listen("test", sent.append)
        health = HealthPublisher(bus.get(topics.LINK_PHONE), phone_flags, lambda h: h.t)
        stats: dict[str, Any] = {"connected": False, "configured": True, "imu_samples": 0,
                                 "streams": {"ws://phone:8080": False}}
        for k in range(80):
            t = k / 16
            stats["imu_samples"] = 10 * k
            if k == 26:
                stats.update(connected=True, streams={"ws://phone:8080": True})
            if k == 40:
                stats.update(clock_locked=True, problem="no gyroscope: the yaw rate comes from the rotation vector")
            if k == 55:
                stats.update(orientation_source="rotation_vector", problem=None)
            if not lazy:
                health.offer(phone_health(t, stats))
            elif health.wants(t, phone_stats_flags(stats)):
                built += 1
                assert health.offer(phone_health(t, stats))
        runs.append(sent)
    assert [repr(m) for m in runs[0]] == [repr(m) for m in runs[1]] and built == len(runs[1])  # repr: NaN fields
    assert [m.t for m in runs[1]] == [0.0, 0.5, 1.0, 1.5, 1.625, 2.125, 2.5, 3.0, 3.4375, 3.9375, 4.4375, 4.9375]
    for stats in ({}, {"problem": 3, "orientation_source": b"x", "streams": {1: 1}, "clock_locked": 1},
                  {"connected": True, "configured": 0, "streams": {"a": True, "b": False}, "problem": "p"}):
        assert phone_stats_flags(stats) == phone_flags(phone_health(1.0, stats))


def test_the_document_shows_the_newest_scan_and_each_document_its_own_list() -> None:
    """The scan's points are rounded once per scan message: a new scan shows at once (even one equal in
    content), and a document's list can be changed without touching the next document's."""
    from roverd.messages import SonarScan

    bus = Bus()
    rt = Runtime(config=Config(), bus=bus)
    scan = bus.get(topics.SONAR_SCAN)
    scan.publish(SonarScan(t=1.0, points=((0.1234567, 1.0000049, 1.0), (0.2, math.inf, 1.0), (0.3, 2.5, 1.0))))
    first = build_state(bus, rt)["sonar"]["scan"]
    assert first == [[0.1235, 1.0], [0.3, 2.5]]  # rounded to 4 digits; a ping with no echo (inf) left out
    first.clear()
    assert build_state(bus, rt)["sonar"]["scan"] == [[0.1235, 1.0], [0.3, 2.5]]
    scan.publish(SonarScan(t=2.0, points=((-0.5, 0.75, 2.0),)))
    assert build_state(bus, rt)["sonar"]["scan"] == [[-0.5, 0.75]]
    scan.publish(SonarScan(t=3.0, points=()))
    assert build_state(bus, rt)["sonar"]["scan"] == []
