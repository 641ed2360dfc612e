"""The Arduino link over a real pseudo-terminal: handshake, telemetry, motor forwarding, unplug, reset, stop."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest

from roverd.bus import Bus
from roverd.config import ArduinoConfig
from roverd.links.arduino import ArduinoLink
from roverd.messages import ArduinoStatus, MotorCmd
from roverd.protocol import wire
from roverd.topics import ARDUINO_ENCODERS, ARDUINO_STATUS, MOTOR_CMD
from tests.helpers.pty_device import PtyDevice


@asynccontextmanager
async def running_link(tmp_path: Path, **config: Any) -> AsyncIterator[tuple[Bus, PtyDevice, ArduinoLink]]:
    """An ArduinoLink (ArduinoConfig with `config`) running against a device on a real pty."""
    bus = Bus()
    device = PtyDevice(tmp_path / "arduino")
    device.plug()
    link = ArduinoLink(bus, ArduinoConfig(port=str(tmp_path / "arduino"), **config))
    task = asyncio.create_task(link.run(), name="arduino_link")
    try:
        yield bus, device, link
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await link.close()
        await device.unplug()


@pytest.fixture
async def rig(tmp_path: Path):  # type: ignore[no-untyped-def]
    async with running_link(tmp_path) as parts:
        yield parts


async def wait_status(sub, event: str, timeout_s: float = 3.0) -> tuple[ArduinoStatus, float]:  # type: ignore[no-untyped-def]
    async with asyncio.timeout(timeout_s):
        async for msg in sub:
            if msg.event == event:
                return msg, time.monotonic()
    raise AssertionError("unreachable")


async def test_handshake_then_encoders_published(rig) -> None:  # type: ignore[no-untyped-def]
    bus, device, link = rig
    status = bus.get(ARDUINO_STATUS).subscribe("t", policy="all")
    enc = bus.get(ARDUINO_ENCODERS).subscribe("t", policy="all")
    hello, _ = await wait_status(status, "hello")
    assert hello.connected and hello.firmware_version == "0.1.0" and hello.reset_cause == 0x01
    device.left, device.right = 1234, -56
    async with asyncio.timeout(2):
        async for msg in enc:
            if msg.left_ticks == 1234:
                break
    assert msg.right_ticks == -56
    assert link.stats["connected"] and link.stats["frames"] > 0
    # The link configured the firmware from the config.
    configs = [d.frame for d in device.received if isinstance(d.frame, wire.Config)]
    assert configs and configs[0].encoder_rate_hz == 50 and configs[0].motor_timeout_ms == 250


async def test_fresh_motor_commands_are_forwarded_stale_ones_become_zero(rig) -> None:  # type: ignore[no-untyped-def]
    bus, device, link = rig
    await asyncio.wait_for(link.connected.wait(), 3)
    motor = bus.get(MOTOR_CMD)
    for _ in range(10):
        motor.publish(MotorCmd(t=time.monotonic(), left=0.5, right=-0.25))
        await asyncio.sleep(0.02)
    assert any(m.left_permille == 500 and m.right_permille == -250 for m in device.motors())
    # The drive node stops publishing: within the staleness limit plus a period, zeros go out.
    await asyncio.sleep(0.4)
    assert device.motors()[-1] == wire.Motor(0, 0)


async def test_a_changed_command_goes_out_at_once_the_same_one_at_the_motor_rate(tmp_path: Path) -> None:
    async with running_link(tmp_path, motor_rate_hz=5.0) as (bus, device, link):
        await asyncio.wait_for(link.connected.wait(), 3)
        motor = bus.get(MOTOR_CMD)

        async def publish(values: list[float]) -> tuple[int, float]:
            """Publish the values at the drive node's 50 Hz; the MOTOR frames the device got meanwhile."""
            before, t0 = len(device.motors()), time.monotonic()
            for v in values:
                motor.publish(MotorCmd(t=time.monotonic(), left=v, right=v))
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.05)  # the last write reaches the device
            return len(device.motors()) - before, time.monotonic() - t0

        # every command differs from the one before: each is written when it is published
        changing = [0.1 * (1 + i % 5) for i in range(40)]
        frames, _ = await publish(changing)
        assert frames >= len(changing)
        assert device.motors()[-1] == wire.Motor(500, 500)
        # the same command 50 times a second: the firmware hears it at motor_rate_hz (its watchdog fed)
        frames, seconds = await publish([0.3] * 50)
        assert device.motors()[-1] == wire.Motor(300, 300)
        assert 1 <= frames <= 1 + seconds * 5.0 + 1


async def test_unplug_reported_within_half_a_second_and_replug_reconnects(rig) -> None:  # type: ignore[no-untyped-def]
    bus, device, link = rig
    status = bus.get(ARDUINO_STATUS).subscribe("t", policy="all")
    await wait_status(status, "hello")
    pulled = time.monotonic()
    await device.unplug()
    _, seen = await wait_status(status, "disconnected", 2.0)
    assert seen - pulled < 0.5, f"disconnect reported after {seen - pulled:.3f} s"
    assert not link.stats["connected"]
    device.plug()  # a new pty behind the same symlink
    await wait_status(status, "hello", 5.0)
    assert link.stats["connected"]


async def test_silent_device_is_a_disconnect(rig) -> None:  # type: ignore[no-untyped-def]
    bus, device, link = rig
    status = bus.get(ARDUINO_STATUS).subscribe("t", policy="all")
    await wait_status(status, "hello")
    device.streaming = False
    stalled = time.monotonic()
    _, seen = await wait_status(status, "disconnected", 2.0)
    assert seen - stalled < 0.5


async def test_firmware_reset_mid_run_is_published(rig) -> None:  # type: ignore[no-untyped-def]
    bus, device, link = rig
    status = bus.get(ARDUINO_STATUS).subscribe("t", policy="all")
    await wait_status(status, "hello")
    device.left = 5000
    await asyncio.sleep(1.1)  # past the window in which a HELLO is taken as the answer to our HELLO_REQUEST
    device.reset()
    reset, _ = await wait_status(status, "reset")
    assert reset.reset_cause == 0x02 and link.stats["resets"] == 1


async def test_stop_motors_waits_for_the_acknowledgement(rig) -> None:  # type: ignore[no-untyped-def]
    bus, device, link = rig
    await asyncio.wait_for(link.connected.wait(), 3)
    bus.get(MOTOR_CMD).publish(MotorCmd(t=time.monotonic(), left=0.8, right=0.8))
    await asyncio.sleep(0.1)
    started = time.monotonic()
    await link.stop_motors()
    took = time.monotonic() - started
    assert took < 0.3  # acknowledged by the next ENCODERS frame, not the timeout
    zero_seqs = [d.seq for d in device.received if d.frame == wire.Motor(0, 0)]
    assert zero_seqs
    # After the stop, a fresh non-zero command is not forwarded any more.
    bus.get(MOTOR_CMD).publish(MotorCmd(t=time.monotonic(), left=0.8, right=0.8))
    await asyncio.sleep(0.15)
    assert device.motors()[-1] == wire.Motor(0, 0)


async def test_hello_answering_our_request_is_not_a_reset(rig) -> None:  # type: ignore[no-untyped-def]
    bus, device, link = rig
    await asyncio.wait_for(link.connected.wait(), 3)
    device._send(wire.Hello(1, 0, 1, 0, 1234, 0x01))  # a second HELLO right after the handshake
    await asyncio.sleep(0.2)
    assert link.stats["resets"] == 0


async def test_wrong_protocol_version_is_refused(tmp_path: Path) -> None:
    bus = Bus()
    device = PtyDevice(tmp_path / "arduino")
    device.plug()
    original = device._send

    def send_v2_hello(frame: wire.Frame) -> None:
        if isinstance(frame, wire.Hello):
            frame = wire.Hello(2, 9, 9, 9, 1, 0)
        original(frame)

    device._send = send_v2_hello  # type: ignore[method-assign]
    link = ArduinoLink(bus, ArduinoConfig(port=str(tmp_path / "arduino")))
    task = asyncio.create_task(link.run())
    await asyncio.sleep(0.8)
    assert not link.stats["connected"]
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    await link.close()
    await device.unplug()


@pytest.mark.parametrize("rate_hz", [50.0, 5.0])
async def test_link_down_comes_the_stale_timeout_after_the_last_byte(tmp_path: Path, rate_hz: float) -> None:
    """Frames 1/rate_hz apart (under stale_timeout_s) keep the link up; once the board falls silent, the
    disconnect is published stale_timeout_s after the last byte it sent, not before and at most 0.1 s after."""
    bus = Bus()
    device = PtyDevice(tmp_path / "arduino", rate_hz=rate_hz)
    sent_at: list[float] = []
    send = device._send

    def stamped_send(frame: wire.Frame) -> None:
        send(frame)
        sent_at.append(time.monotonic())

    device._send = stamped_send  # type: ignore[method-assign]
    events: list[tuple[str, float]] = []
    down = asyncio.Event()

    def on_status(m: ArduinoStatus) -> None:
        events.append((m.event, time.monotonic()))
        if m.event == "disconnected":
            down.set()

    bus.get(ARDUINO_STATUS).listen("t", on_status)
    device.plug()
    config = ArduinoConfig(port=str(tmp_path / "arduino"))
    link = ArduinoLink(bus, config)
    task = asyncio.create_task(link.run(), name="arduino_link")
    try:
        await asyncio.wait_for(link.connected.wait(), 3)
        await asyncio.sleep(1.2)  # 6 to 60 gaps of 1/rate_hz, each under the 0.3 s silence
        assert [e for e, _ in events] == ["hello"] and link.stats["connected"]
        device.streaming = False
        await asyncio.wait_for(down.wait(), 2.0)
        down_t = next(t for e, t in events if e == "disconnected")
        after_last_byte = down_t - max(t for t in sent_at if t < down_t)
        assert config.stale_timeout_s <= after_last_byte < config.stale_timeout_s + 0.1
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await link.close()
        await device.unplug()


async def test_corrupt_and_lost_frames_are_counted_as_they_happen(rig) -> None:  # type: ignore[no-untyped-def]
    """A frame with a bad CRC and a gap in the board's sequence numbers show in the link's counters within the
    chunk that carried them, and good frames after them leave the counts as they are."""
    bus, device, link = rig
    await asyncio.wait_for(link.connected.wait(), 3)
    await asyncio.sleep(0.1)
    assert (link.stats["crc_errors"], link.stats["decode_errors"], link.stats["lost_frames"]) == (0, 0, 0)
    good = bytearray(wire.encode(wire.Encoders(1, 2, 3, 0), 7))
    good[-2] ^= 0x55  # corrupt the last byte before the delimiter
    os.write(device._master, bytes(good))
    await asyncio.sleep(0.1)
    assert link.stats["crc_errors"] == 1 and link.stats["decode_errors"] == 1
    device._seq = (device._seq + 5) & 0xFF  # the board's next frames skip 5 sequence numbers
    await asyncio.sleep(0.1)
    assert link.stats["lost_frames"] == 5
    await asyncio.sleep(0.2)  # ten more good frames
    assert (link.stats["crc_errors"], link.stats["decode_errors"], link.stats["lost_frames"]) == (1, 1, 5)
