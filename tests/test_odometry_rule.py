"""One rebase-on-reset rule: the live node, a replayed recording and calibration's counter give the same odometry.

A drive with a firmware reset (counts restart at zero), a reconnect of a board that kept counting and a reset
whose event was missed is published on a real bus while the odometry node runs as its asyncio task, recorded
through the recorder the daemon uses and read back as `roverd replay` reads it.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

from roverd.bus import Bus
from roverd.calibrate import Probe
from roverd.clock import VirtualClock
from roverd.core.odometry import OdometryParams
from roverd.messages import ArduinoStatus, EncoderTicks, WheelOdom
from roverd.nodes.odometry import OdometryNode, RawOdometry, to_message
from roverd.record.reader import read_log
from roverd.record.writer import McapLogWriter
from roverd.replay import RAW_TOPICS
from roverd.topics import ALL, ARDUINO_ENCODERS, ARDUINO_STATUS, ODOM_WHEEL

DT = 0.02
TICKS_PER_STEP = (6, 8)  # ~0.57 m/s left, ~0.76 m/s right at 527.4 ticks/m: a gentle left arc


def _script() -> list[tuple[str, Any]]:
    """(topic, message) in publish order: counts that restart at 0 twice, with and without a status event."""
    out: list[tuple[str, Any]] = [("arduino/status", ArduinoStatus(t=0.0, event="hello", connected=True))]
    left = right = 0
    t = 0.0
    for i in range(1, 601):
        t = i * DT
        if i == 150:  # the firmware resets: counts restart at 0, its event arrives after the first new sample
            left, right = 0, 0
        if i == 165:  # it resets again so soon that the drop (~100 ticks) looks like motion: only the event tells
            left, right = 0, 0
            out.append(("arduino/status", ArduinoStatus(t=t, event="reset", connected=True)))
        if i == 300:  # the link drops and comes back; the board kept counting
            out.append(("arduino/status", ArduinoStatus(t=t, event="disconnected", connected=False)))
            out.append(("arduino/status", ArduinoStatus(t=t, event="hello", connected=True)))
        if i == 450:  # a reset whose event was lost: only the count jump tells
            left, right = 0, 0
        left += TICKS_PER_STEP[0]
        right += TICKS_PER_STEP[1]
        out.append(("arduino/encoders", EncoderTicks(t=t, device_ms=round(t * 1000), left_ticks=left,
                                                     right_ticks=right)))
        if i == 151:
            out.append(("arduino/status", ArduinoStatus(t=t, event="reset", connected=True)))
    return out


async def _live(script: list[tuple[str, Any]], record: Path) -> tuple[list[WheelOdom], Probe]:
    """Publish the script on a bus with the odometry node's task running; record it as the daemon does."""
    bus = Bus()
    node = OdometryNode(bus, OdometryParams())
    probe = Probe(bus)
    writer = McapLogWriter(record, topics=ALL, clock=VirtualClock())
    for spec in ALL:
        bus.topic(spec.name, spec.msg_type).listen("recorder", lambda m, n=spec.name: writer.write(n, m))
    out: list[WheelOdom] = []
    bus.get(ODOM_WHEEL).listen("test", out.append)
    task = asyncio.create_task(node.run())
    topics = {"arduino/encoders": bus.get(ARDUINO_ENCODERS), "arduino/status": bus.get(ARDUINO_STATUS)}
    for i, (topic, msg) in enumerate(script):
        topics[topic].publish(msg)
        if i % 50 == 25:  # the task runs now and then: samples are still queued when each status arrives
            await asyncio.sleep(0)
    node.pump()  # what the task has not taken yet
    task.cancel()
    node.close()
    probe.close()
    writer.close()
    return out, probe


def _replayed(record: Path) -> list[WheelOdom]:
    """The odometry `roverd replay` computes from the recording (its reader, its topics, the shared rule)."""
    raw = RawOdometry(OdometryParams())
    out = []
    for topic, msg in read_log(record, RAW_TOPICS):
        if topic == "arduino/encoders":
            out.append(to_message(raw.on_encoders(msg)))
        elif topic == "arduino/status":
            raw.on_status(msg)
    return out


def test_a_reset_mid_recording_replays_the_live_pose(tmp_path: Path) -> None:
    script = _script()
    live, probe = asyncio.run(_live(script, tmp_path / "reset.mcap"))
    replayed = _replayed(tmp_path / "reset.mcap")
    assert len(live) == len(replayed) == 600
    assert live == replayed  # bit for bit: every pose, twist and covariance

    # No jump at any reset: the first sample is the baseline, then 599 steps of (6, 8) ticks, every one counted
    # once (a reset taken as motion would add a whole count, ~900 ticks, or take away ~100).
    n_left = 599 * TICKS_PER_STEP[0]
    n_right = 599 * TICKS_PER_STEP[1]
    assert (probe.left_ticks, probe.right_ticks) == (n_left, n_right)
    assert probe.encoder_samples == 600
    # The same arc as an uninterrupted drive, to float rounding.
    ref = RawOdometry(OdometryParams())
    last = None
    for i in range(1, 601):
        last = ref.on_encoders(EncoderTicks(t=i * DT, device_ms=0, left_ticks=i * 6, right_ticks=i * 8))
    assert last is not None
    end = live[-1]
    assert math.hypot(end.x_m - last.x_m, end.y_m - last.y_m) < 1e-9
    assert abs(end.yaw_rad - last.yaw_rad) < 1e-9
    # and it was moving at the end at the commanded 7 ticks per step: 0.664 m/s.
    assert abs(end.vx_mps - 0.5 * sum(TICKS_PER_STEP) / 527.4 / DT) < 1e-9


def test_status_without_a_new_baseline_leaves_the_counts() -> None:
    raw = RawOdometry(OdometryParams())
    raw.on_encoders(EncoderTicks(t=0.0, device_ms=0, left_ticks=5000, right_ticks=5000))
    assert raw.on_status(ArduinoStatus(t=0.01, event="stats", connected=True)) is False
    # 10 ticks on from 5000: counted as 10, not as a restart from 0 (which would read 5010).
    r = raw.on_encoders(EncoderTicks(t=0.02, device_ms=20, left_ticks=5010, right_ticks=5010))
    assert (r.left_ticks_total, r.rebased) == (10, False)
    assert raw.on_status(ArduinoStatus(t=0.03, event="reset", connected=True)) is True
    r = raw.on_encoders(EncoderTicks(t=0.04, device_ms=0, left_ticks=12, right_ticks=12))
    assert (r.left_ticks_total, r.rebased) == (22, True)
