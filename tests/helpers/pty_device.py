"""A minimal protocol peer on the master side of a real pseudo-terminal, for link tests.

It answers HELLO_REQUEST with HELLO, streams ENCODERS at 50 Hz (acknowledging the last MOTOR seq), records
every frame it receives, and can be unplugged (master closed) or reset (HELLO again, counts back to zero).
The full behaviour of the firmware is tested in HIL (tests/test_hil.py) and by the simulated Arduino.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import termios
import tty
from pathlib import Path

from roverd.protocol import wire


class PtyDevice:
    def __init__(self, link_path: Path, rate_hz: float = 50.0) -> None:
        self.link_path = link_path
        self.rate_hz = rate_hz
        self.received: list[wire.DecodedFrame] = []
        self.left = 0
        self.right = 0
        self.device_ms = 0
        self.streaming = True
        self._seq = 0
        self._ack = 0
        self._master: int | None = None
        self._slave: int | None = None
        self._decoder = wire.FrameDecoder(accept=wire.HOST_TO_DEVICE)
        self._task: asyncio.Task[None] | None = None

    def plug(self) -> None:
        """Create a fresh pty and point the symlink at it (like udev does for a re-plugged board)."""
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.link_path.with_suffix(".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.link_path)
        self._decoder = wire.FrameDecoder(accept=wire.HOST_TO_DEVICE)
        loop = asyncio.get_running_loop()
        loop.add_reader(master, self._on_readable)
        self._task = asyncio.create_task(self._stream(), name="pty_device_stream")

    async def unplug(self) -> None:
        """Close the pty as a pulled cable would."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._master is not None:
            asyncio.get_running_loop().remove_reader(self._master)
            os.close(self._master)
            self._master = None
        if self._slave is not None:
            os.close(self._slave)
            self._slave = None

    def reset(self) -> None:
        """Behave like a board reset: counts and clock restart, HELLO is sent unsolicited."""
        self.left = self.right = 0
        self.device_ms = 0
        self._seq = 0
        self._send(wire.Hello(1, 0, 1, 0, 1234, 0x02))

    def motors(self) -> list[wire.Motor]:
        return [d.frame for d in self.received if isinstance(d.frame, wire.Motor)]

    def _send(self, frame: wire.Frame) -> None:
        if self._master is None:
            return
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, wire.encode(frame, self._seq))
        self._seq = (self._seq + 1) & 0xFF

    def _on_readable(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return
        for decoded in self._decoder.feed(data):
            self.received.append(decoded)
            frame = decoded.frame
            if isinstance(frame, wire.HelloRequest):
                self._send(wire.Hello(1, 0, 1, 0, 1234, 0x01))
            elif isinstance(frame, wire.Motor):
                self._ack = decoded.seq
            elif isinstance(frame, wire.Config):
                self._send(wire.ConfigAck(*(getattr(frame, f.name) for f in dataclasses.fields(frame))))
            elif isinstance(frame, wire.Heartbeat):
                self._send(wire.HeartbeatAck(decoded.seq))

    async def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        while True:
            await asyncio.sleep(period)
            self.device_ms += int(period * 1000)
            if self.streaming:
                self._send(wire.Encoders(self.device_ms, self.left, self.right, self._ack))
