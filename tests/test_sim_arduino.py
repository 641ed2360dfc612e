"""The simulated Arduino over a real pseudo-terminal, spoken to with roverd.protocol.wire like the firmware."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import termios
import time
import tty
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from roverd.bus import Bus
from roverd.config import ArduinoConfig
from roverd.links.arduino import ArduinoLink
from roverd.messages import MotorCmd
from roverd.protocol import wire
from roverd.sim.arduino import BUILD_ID_SIM, SimArduino
from roverd.sim.realtime import RealTimeRunner
from roverd.sim.rover import RoverParams, SimRover
from roverd.topics import ARDUINO_ENCODERS, ARDUINO_STATUS, MOTOR_CMD

SPEED = 5.0  # simulated seconds per wall second
WALL_TIMEOUT_S = 5.0


class Host:
    """The host side: the pty slave in raw mode, a FrameDecoder and our own seq."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd, termios.TCSANOW)
        self.decoder = wire.FrameDecoder(accept=wire.DEVICE_TO_HOST)
        self.queue: asyncio.Queue[wire.DecodedFrame] = asyncio.Queue()
        self.seq = 0
        asyncio.get_running_loop().add_reader(self.fd, self._on_readable)

    def _on_readable(self) -> None:
        with contextlib.suppress(BlockingIOError):
            for d in self.decoder.feed(os.read(self.fd, 4096)):
                self.queue.put_nowait(d)

    def send(self, frame: wire.Frame) -> int:
        seq = self.seq
        os.write(self.fd, wire.encode(frame, seq))
        self.seq = (seq + 1) & 0xFF
        return seq

    def send_raw(self, data: bytes) -> None:
        os.write(self.fd, data)

    async def next(self, kind: type[Any], pred: Callable[[Any], bool] = lambda f: True) -> tuple[Any, int]:
        """The next frame of a type (and matching pred); the others are dropped."""
        async with asyncio.timeout(WALL_TIMEOUT_S):
            while True:
                d = await self.queue.get()
                if isinstance(d.frame, kind) and pred(d.frame):
                    return d.frame, d.seq

    async def collect(self, kind: type[Any], n: int) -> list[Any]:
        return [(await self.next(kind))[0] for _ in range(n)]

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.fd)
        os.close(self.fd)


@dataclass
class Rig:
    rover: SimRover
    arduino: SimArduino
    host: Host


@pytest.fixture
def rover() -> SimRover:
    """Built outside the event loop: loading a world and its geodesy takes tens of ms."""
    return SimRover(params=RoverParams().noiseless(), seed=1)


@pytest.fixture
async def rig(rover: SimRover) -> AsyncIterator[Rig]:
    runner = RealTimeRunner(rover, speed=SPEED)
    arduino = SimArduino(runner)
    path = arduino.open()
    host = Host(path)
    task = asyncio.create_task(runner.run(), name="sim_runner")
    yield Rig(rover, arduino, host)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    host.close()
    arduino.close()
    arduino.close()  # safe twice


async def test_boot_hello_then_encoders_at_the_default_50_hz(rig: Rig) -> None:
    hello, seq = await rig.host.next(wire.Hello)
    assert seq == 0
    assert hello == wire.Hello(wire.PROTOCOL_VERSION, 1, 0, 0, BUILD_ID_SIM, wire.RESET_POWER_ON)
    frames = await rig.host.collect(wire.Encoders, 20)
    assert [b.device_ms - a.device_ms for a, b in zip(frames, frames[1:], strict=False)] == [20] * 19
    assert all(f.left_ticks == f.right_ticks == 0 and f.ack_seq == 0 for f in frames)
    assert rig.host.decoder.seq_gaps == 0 and sum(rig.host.decoder.errors.values()) == 0


async def test_hello_request_and_heartbeat_are_answered(rig: Rig) -> None:
    await rig.host.next(wire.Hello)
    rig.host.send(wire.HelloRequest())
    hello, _ = await rig.host.next(wire.Hello)
    assert hello.reset_cause == 0
    for _ in range(3):
        seq = rig.host.send(wire.Heartbeat())
        ack, _ = await rig.host.next(wire.HeartbeatAck)
        assert ack.echoed_seq == seq


async def long_watchdog(host: Host) -> None:
    """Stretch the motor timeout to its 2 s maximum so wall-clock jitter of a busy test machine cannot trip it."""
    host.send(wire.Config(0, 180, 1, 100, 50, 2000))
    ack, _ = await host.next(wire.ConfigAck)
    assert ack.motor_timeout_ms == 2000


async def test_motor_frames_drive_the_rover_and_are_acknowledged(rig: Rig) -> None:
    host = rig.host
    await long_watchdog(host)
    seqs = []
    for _ in range(30):  # 20 Hz for 1.5 s of simulated time
        seqs.append(host.send(wire.Motor(600, 600)))
        await asyncio.sleep(0.05 / SPEED)
    frames = [(await host.next(wire.Encoders, lambda f: f.ack_seq == seqs[15]))[0]]
    while frames[-1].ack_seq != seqs[-1]:
        frames.append((await host.next(wire.Encoders))[0])
    first, last = frames[0], frames[-1]
    assert rig.rover.motors == (0.6, 0.6)
    # 0.6 x 200 RPM x 200 counts/rev = 400 counts/s once the motor lag has settled.
    rate = (last.left_ticks - first.left_ticks) / (last.device_ms - first.device_ms) * 1000
    assert rate == pytest.approx(400.0, rel=0.03)
    assert all(f.left_ticks == f.right_ticks for f in frames)
    stop = host.send(wire.Motor(0, 0))
    a, _ = await host.next(wire.Encoders, lambda f: f.ack_seq == stop and f.device_ms > last.device_ms + 600)
    b, _ = await host.next(wire.Encoders)
    assert a.left_ticks == b.left_ticks  # stopped
    # Counts agree with the distance travelled: 200 counts per 0.1207 m x pi, within a count.
    truth = rig.rover.truth()
    travelled = abs(truth.x_m - rig.rover.world.start.x_m)
    assert a.left_ticks * math.pi * 0.1207 / 200 == pytest.approx(travelled, abs=0.002)


async def test_watchdog_neutralises_the_motors_after_the_timeout_and_heartbeats_do_not_feed_it(rig: Rig) -> None:
    host = rig.host
    first, _ = await host.next(wire.Status)
    assert first.flags & wire.STATUS_FLAG_WATCHDOG and first.watchdog_stops == 0  # neutral from boot
    assert first.flags & wire.STATUS_FLAG_SWEEP
    host.send(wire.Heartbeat())  # seq 0, so the MOTOR's seq cannot be confused with "no MOTOR yet" (0)
    seq = host.send(wire.Motor(800, -800))
    await host.next(wire.Encoders, lambda f: f.ack_seq == seq)
    assert rig.arduino.motor_arrival_s > 0
    async with asyncio.timeout(WALL_TIMEOUT_S):
        while not rig.arduino.watchdog_tripped:
            host.send(wire.Heartbeat())
            await asyncio.sleep(0.02 / SPEED)
    assert rig.rover.motors == (0.0, 0.0)
    # In simulated time: neutral 250 ms after the MOTOR arrived, at the next 5 ms physics step.
    stopped_after_s = rig.arduino.watchdog_stop_s - rig.arduino.motor_arrival_s
    assert 0.25 - 1e-9 <= stopped_after_s <= 0.255 + 1e-9
    status, _ = await host.next(wire.Status)
    assert status.flags & wire.STATUS_FLAG_WATCHDOG and status.watchdog_stops == 1
    assert host.decoder.counters()["err_crc"] == 0


async def test_config_is_clamped_acknowledged_and_applied(rig: Rig) -> None:
    host = rig.host
    await host.next(wire.Hello)
    host.send(wire.Config(170, 10, 0, 5, 200, 10))
    ack, _ = await host.next(wire.ConfigAck)
    assert ack == wire.ConfigAck(10, 170, 1, 30, 100, 50)
    enc = await host.collect(wire.Encoders, 12)
    assert {b.device_ms - a.device_ms for a, b in zip(enc[2:], enc[3:], strict=False)} == {10}
    sonar = (await host.collect(wire.Sonar, 10))[2:]
    # Like the firmware, the servo pings once more where it stood (0..2 deg), then restarts at the new min.
    assert all(10 <= s.angle_deg <= 170 for s in sonar)
    gaps = [b.device_ms - a.device_ms for a, b in zip(sonar[1:], sonar[2:], strict=False)]
    # 30 ms step delay plus the ping (0.75 ms + up to 18.5 ms), rounded up to the 5 ms physics step.
    assert all(30 <= g <= 55 for g in gaps)
    steps = [b.angle_deg - a.angle_deg for a, b in zip(sonar[1:], sonar[2:], strict=False)]
    assert set(steps) <= {1, -1}


async def test_sonar_frames_follow_the_firmware_sweep(rig: Rig) -> None:
    sonar = await rig.host.collect(wire.Sonar, 6)
    assert [s.angle_deg for s in sonar] == [0, 1, 2, 3, 4, 5]
    gaps = [b.device_ms - a.device_ms for a, b in zip(sonar, sonar[1:], strict=False)]
    assert all(100 <= g <= 125 for g in gaps)
    assert sonar[0].device_ms >= 100  # the first ping is one step delay after boot
    for s in sonar:
        assert s.echo_us == 0 or 115 <= s.echo_us <= 17_600  # 2 cm .. 3 m at 20 C


async def test_corrupt_and_overlong_frames_are_counted_in_status(rig: Rig) -> None:
    host = rig.host
    await host.next(wire.Hello)
    bad = bytearray(wire.encode(wire.Motor(1000, 1000), 7))
    bad[3] ^= 0x01 if bad[3] != 0x01 else 0x02
    host.send_raw(bytes(bad))
    host.send_raw(b"\x55" * 100 + b"\x00")
    status, _ = await host.next(wire.Status, lambda s: s.rx_crc_errors > 0)
    assert status.rx_crc_errors == 1 and status.rx_overflows == 1
    assert rig.rover.motors == (0.0, 0.0)  # the corrupt MOTOR moved nothing


async def test_reset_restarts_the_board(rig: Rig) -> None:
    host = rig.host
    await long_watchdog(host)
    for _ in range(10):
        host.send(wire.Motor(500, 500))
        await asyncio.sleep(0.05 / SPEED)
    await host.next(wire.Encoders, lambda f: f.left_ticks > 100)
    rig.arduino.reset()
    assert rig.rover.motors == (0.0, 0.0)  # outputs neutral through the reset
    hello, seq = await host.next(wire.Hello)
    assert hello.reset_cause == wire.RESET_EXTERNAL and seq == 0
    enc, _ = await host.next(wire.Encoders)
    assert enc.device_ms < 10 and enc.left_ticks == 0 and enc.ack_seq == 0  # counters restart at zero
    host.send(wire.HelloRequest())
    await host.next(wire.Hello)
    assert rig.arduino.counters()["watchdog_stops"] == 0


async def test_unplugging_closes_the_port(rig: Rig) -> None:
    await rig.host.next(wire.Hello)
    asyncio.get_running_loop().remove_reader(rig.host.fd)
    rig.arduino.close()
    # Linux reports a hung-up pty as EIO once the frames still queued are read; the link sees a pulled cable.
    with pytest.raises(OSError):  # noqa: PT012 - the queued bytes must be read first
        for _ in range(1000):
            with contextlib.suppress(BlockingIOError):
                if not os.read(rig.host.fd, 4096):
                    raise OSError("EOF")
    asyncio.get_running_loop().add_reader(rig.host.fd, lambda: None)  # the fixture's close() removes it


# ArduinoLink opens its port with a synchronous open + termios setup that can exceed the 50 ms limit on a
# loaded machine; that is the link's code (tests/test_arduino_link.py covers it), not the simulator's.
@pytest.mark.allow_blocking
async def test_the_daemons_arduino_link_accepts_the_simulator(tmp_path: Path, rover: SimRover) -> None:
    runner = RealTimeRunner(rover, speed=2.0)
    arduino = SimArduino(runner, link_path=tmp_path / "arduino")
    arduino.open()
    bus = Bus()
    status = bus.get(ARDUINO_STATUS).subscribe("t", policy="all")
    enc = bus.get(ARDUINO_ENCODERS).subscribe("t", policy="all")
    link = ArduinoLink(bus, ArduinoConfig(port=str(tmp_path / "arduino")))
    tasks = [asyncio.create_task(runner.run()), asyncio.create_task(link.run())]
    try:
        async with asyncio.timeout(WALL_TIMEOUT_S):
            async for msg in status:
                if msg.event == "hello":
                    break
        assert msg.connected and msg.firmware_version == "1.0.0" and msg.build_id == BUILD_ID_SIM
        motor = bus.get(MOTOR_CMD)
        async with asyncio.timeout(WALL_TIMEOUT_S):
            async for e in enc:
                motor.publish(MotorCmd(t=time.monotonic(), left=0.4, right=0.4))
                if e.left_ticks > 100:
                    break
        assert rover.truth().v_mps > 0.3
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await link.close()
        arduino.close()
