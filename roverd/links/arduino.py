"""The Arduino serial link: open, handshake, publish telemetry, send motor commands, reconnect.

One `ArduinoLink` owns the serial port. A session is: open the device (following the /dev/arduino symlink each
time, so a re-plugged board is found again), send a 0x00 (ends any partial frame the firmware holds) and
HELLO_REQUEST until HELLO arrives, check the protocol version, send CONFIG, then run a reader and a writer
until the port fails or falls silent. Then the disconnect is published and the link retries with backoff.

Safety: the writer sends MOTOR at a steady rate so that the firmware watchdog never trips while we are
healthy, but it only forwards a `drive/motor_cmd` younger than `MOTOR_CMD_STALE_S`; if the drive node stalls
or dies, zeros go out. At shutdown `stop_motors()` sends zero and waits (bounded) for the firmware to
acknowledge that exact frame's sequence number.

What a decoded frame becomes on the bus (the `arduino.invert_*` wiring fixes, resets, status events) is
`links.arduino_conversion.ArduinoConversion`'s, which the link feeds; the link keeps the port, the framing,
the handshake, the timeouts and the motor stream.

It carries out the sonar sweeps asked for on `sonar/sweep`, and publishes its health on `link/arduino`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from operator import attrgetter, itemgetter

from serial_asyncio_fast import open_serial_connection

from roverd.bus import Bus
from roverd.clock import MONOTONIC, Clock, note_received, note_sent
from roverd.config import ArduinoConfig
from roverd.links.arduino_conversion import ArduinoConversion, LinkDown, link_counters
from roverd.links.health import HealthPublisher
from roverd.links.silence import silence_limit
from roverd.messages import ArduinoHealth, MotorCmd, SweepCmd
from roverd.protocol import wire
from roverd.tasks import until_first_exits
from roverd.topics import LINK_ARDUINO, MOTOR_CMD, SONAR_SWEEP

log = logging.getLogger(__name__)

MOTOR_CMD_STALE_S = 0.2  # a drive command older than this is not forwarded: the drive node is not running
HEARTBEAT_PERIOD_S = 1.0

class ArduinoLink:
    """Owns the Arduino serial port and bridges it to the bus."""

    def __init__(self, bus: Bus, config: ArduinoConfig, port: str | None = None, clock: Clock = MONOTONIC) -> None:
        self.bus = bus
        self.clock = clock
        self.config = config
        self.port = port or config.port
        # The link's own counters (the fields of ArduinoHealth); readers get them on link/arduino.
        self.stats = link_counters(self.port)
        self._health = HealthPublisher(bus.get(LINK_ARDUINO), _health_flags, lambda h: h.t)
        self._conv = ArduinoConversion(bus, config, self.stats, self.port)
        self._unlisten_motor = bus.get(MOTOR_CMD).listen("arduino_link", self._on_motor_cmd)
        self._unlisten_sweep = bus.get(SONAR_SWEEP).listen("arduino_link", self._on_sweep)
        self._latest_cmd: MotorCmd | None = None
        self._last_motor_sent = -1e9
        self._ready = False  # handshake done: MOTOR frames may go out
        self._sweep = (config.sweep_min_deg, config.sweep_max_deg, config.sweep_step_deg)
        self._writer: asyncio.StreamWriter | None = None
        self._seq = 0
        self._stopping = False
        self._zero_seqs: set[int] = set()
        self._acked = asyncio.Event()
        self._heartbeat_sent: dict[int, float] = {}
        self._counters_mark: tuple[object, int, int] | None = None  # (decoder, lost frames, errors) passed on
        self.connected = asyncio.Event()
        self._offer_health(self.clock.now())

    # -- public --

    async def run(self) -> None:
        """Connect and serve forever, reconnecting with backoff (reconnect_min_s doubling to reconnect_max_s)."""
        delay = self.config.reconnect_min_s
        while True:
            started = self.clock.now()
            try:
                await self._session()
            except (OSError, LinkDown, asyncio.IncompleteReadError, ConnectionError) as exc:
                if self.stats["connected"]:
                    log.warning("event=arduino_disconnected port=%s reason=%r", self.port, exc)
                else:
                    log.debug("event=arduino_connect_failed port=%s reason=%r", self.port, exc)
            finally:
                await self._close()
                if self._conv.link_lost(self.clock.now()):
                    self.connected.clear()
            if self.clock.now() - started > 5.0:
                delay = self.config.reconnect_min_s  # the session was healthy for a while: retry quickly
            self.stats["reconnects"] += 1
            self._offer_health(self.clock.now())
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.config.reconnect_max_s)

    async def stop_motors(self) -> None:
        """Command zero and wait until the firmware acknowledges it (bounded by stop_ack_timeout_s)."""
        self._stopping = True
        if self._writer is None or not self.stats["connected"]:
            log.info("event=arduino_stop result=not_connected (the firmware watchdog stops the motors)")
            return
        self._acked.clear()
        self._send_motor(0.0, 0.0)
        try:
            async with asyncio.timeout(self.config.stop_ack_timeout_s):
                await self._acked.wait()
            log.info("event=arduino_stop result=acknowledged")
        except TimeoutError:
            log.warning("event=arduino_stop result=no_ack timeout_s=%.2f", self.config.stop_ack_timeout_s)

    def health(self, t: float) -> ArduinoHealth:
        """The link's health at laptop time t, s, as published on link/arduino."""
        return ArduinoHealth(t=t, **self.stats)

    def _offer_health(self, now: float) -> None:
        if self._health.wants(now, _stats_flags(self.stats)):
            self._health.offer(self.health(now))

    def _on_sweep(self, cmd: SweepCmd) -> None:
        self.set_sweep(cmd.min_deg, cmd.max_deg, cmd.step_deg)

    def set_sweep(self, min_deg: int, max_deg: int, step_deg: int) -> None:
        """Change the sonar sweep (e.g. narrow it to the forward cone while driving); kept across reconnects."""
        self._sweep = (min_deg, max_deg, step_deg)
        if self._ready:
            with contextlib.suppress(LinkDown):
                self._send(self._config_frame())

    def _config_frame(self) -> wire.Config:
        lo, hi, step = self._sweep
        c = self.config
        return wire.Config(sweep_min_deg=lo, sweep_max_deg=hi, step_deg=step, step_delay_ms=c.sweep_step_delay_ms,
                           encoder_rate_hz=c.encoder_rate_hz, motor_timeout_ms=c.motor_timeout_ms)

    async def close(self) -> None:
        """Close the port (safe to call twice)."""
        self._unlisten_motor()
        self._unlisten_sweep()
        await self._close()

    # -- session --

    async def _session(self) -> None:
        reader, writer = await open_serial_connection(url=self.port, baudrate=self.config.baud)
        self._writer = writer
        decoder = wire.FrameDecoder(accept=wire.DEVICE_TO_HOST)
        self._conv.new_session()
        await self._handshake(reader, decoder)
        self._send(self._config_frame())
        self._ready = True
        # Reader and writer end the session together: whichever fails first takes the other down.
        await until_first_exits(self._run_reader(reader, decoder), self._run_writer(),
                                names=("arduino_reader", "arduino_writer"))
        raise LinkDown("session ended")

    async def _handshake(self, reader: asyncio.StreamReader, decoder: wire.FrameDecoder) -> None:
        deadline = self.clock.now() + self.config.handshake_timeout_s
        while self._conv.hello is None:
            # The leading 0x00 ends whatever partial frame the firmware's receiver may hold.
            self._write(b"\x00" + wire.encode(wire.HelloRequest(), self._next_seq()))
            self._conv.hello_requested(self.clock.now())
            remaining = deadline - self.clock.now()
            if remaining <= 0:
                raise LinkDown(f"no HELLO within {self.config.handshake_timeout_s} s")
            try:
                async with asyncio.timeout(min(0.5, remaining)):
                    while self._conv.hello is None:
                        data = await reader.read(256)
                        if not data:
                            raise LinkDown("port closed during handshake")
                        note_received(len(data))
                        self._handle(decoder.feed(data), self.clock.now(), decoder, in_handshake=True)
            except TimeoutError:
                continue

    async def _run_reader(self, reader: asyncio.StreamReader, decoder: wire.FrameDecoder) -> None:
        # A read that has not returned stale_timeout_s after it began ends the session: one SilenceWatchdog
        # timer for the session instead of a timeout built and cancelled around each of ~60 reads a second.
        silence_s = self.config.stale_timeout_s
        try:
            async with silence_limit(silence_s, self.clock) as watchdog:
                while True:
                    watchdog.restart()
                    data = await reader.read(512)
                    if not data:
                        raise LinkDown("port closed")
                    note_received(len(data))
                    self._handle(decoder.feed(data), self.clock.now(), decoder, in_handshake=False)
        except TimeoutError:
            raise LinkDown(f"silent for {silence_s} s") from None

    def _handle(self, frames: list[wire.DecodedFrame], now: float, decoder: wire.FrameDecoder,
                in_handshake: bool) -> None:
        """Hand decoded frames to the conversion and act on what is the link's own; `now` is read once per
        received chunk."""
        # The decoder's counters move only on an error or a lost frame: passed on when those did (and once per
        # session, whose decoder counts from zero), not rebuilt by name for every chunk.
        mark = (decoder, decoder.lost_frames, sum(decoder.errors.values()))
        if mark != self._counters_mark:
            self._counters_mark = mark
            self._conv.on_counters(decoder.counters())
        for decoded in frames:
            frame = decoded.frame
            self._conv.on_frame(frame, now, in_handshake)
            if isinstance(frame, wire.Encoders):
                if frame.ack_seq in self._zero_seqs:
                    self._acked.set()
            elif isinstance(frame, wire.Hello):
                if self.stats["connected"]:
                    self.connected.set()
            elif isinstance(frame, wire.HeartbeatAck):
                sent = self._heartbeat_sent.pop(frame.echoed_seq, None)
                if sent is not None:
                    self.stats["rtt_ms"] = round((now - sent) * 1000, 2)
        self._offer_health(now)

    def _on_motor_cmd(self, cmd: MotorCmd) -> None:
        """A changed drive command goes out at once: teleop latency is one serial write, not a writer period.

        The same frame again waits for the writer, which repeats the latest command at motor_rate_hz: the drive
        node publishes every control period (50 Hz), and a rover standing still needs no 50 writes a second.
        """
        self._latest_cmd = cmd
        if self._ready and not self._stopping and self._writer is not None and not self._writer.is_closing():
            frame = self._motor_frame(cmd.left, cmd.right)
            if (frame.left_permille, frame.right_permille) != self.stats.get("last_motor"):
                self._send_motor_frame(frame)

    async def _run_writer(self) -> None:
        """Keep MOTOR frames flowing at motor_rate_hz when the drive node is silent, and HEARTBEAT at 1 Hz.

        A drive command older than MOTOR_CMD_STALE_S is not repeated: zeros go out instead.
        """
        period = 1.0 / self.config.motor_rate_hz
        next_tick = self.clock.now()
        next_heartbeat = next_tick
        while True:
            now = self.clock.now()
            if now - self._last_motor_sent >= 0.9 * period:
                cmd = self._latest_cmd
                if self._stopping or cmd is None or now - cmd.t > MOTOR_CMD_STALE_S:
                    self._send_motor(0.0, 0.0)
                else:
                    self._send_motor(cmd.left, cmd.right)
            if self.clock.now() >= next_heartbeat:
                seq = self._send(wire.Heartbeat())
                self._heartbeat_sent = {s: t for s, t in self._heartbeat_sent.items() if now - t < 5.0}
                self._heartbeat_sent[seq] = now
                next_heartbeat += HEARTBEAT_PERIOD_S
            next_tick += period
            delay = next_tick - self.clock.now()
            if delay < -period:  # we fell far behind (loop stalled): do not burst to catch up
                next_tick = self.clock.now()
                delay = 0.0
            await self.clock.sleep(max(delay, 0.0))

    # -- writing --

    def _motor_frame(self, left: float, right: float) -> wire.Motor:
        return wire.Motor.from_normalised(*self._conv.motor_out(left, right))

    def _send_motor(self, left: float, right: float) -> None:
        self._send_motor_frame(self._motor_frame(left, right))

    def _send_motor_frame(self, frame: wire.Motor) -> None:
        seq = self._send(frame)
        self._last_motor_sent = self.clock.now()
        if frame.left_permille == 0 and frame.right_permille == 0:
            if self._stopping:
                self._zero_seqs.add(seq)
        self.stats["last_motor"] = (frame.left_permille, frame.right_permille)

    def _next_seq(self) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        return seq

    def _send(self, frame: wire.Frame) -> int:
        seq = self._next_seq()
        self._write(wire.encode(frame, seq))
        return seq

    def _write(self, data: bytes) -> None:
        writer = self._writer
        if writer is None or writer.is_closing():
            raise LinkDown("port closed")
        writer.write(data)
        note_sent(len(data))

    async def _close(self) -> None:
        self._ready = False
        writer, self._writer = self._writer, None
        if writer is None:
            return
        writer.close()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(0.5):
                await writer.wait_closed()


# What a reader of link/arduino acts on, published at once when it changes: read from a message, or from the
# link's counters (the same names) before one is built.
_FLAG_FIELDS = ("connected", "resets", "reconnects", "firmware")
_health_flags = attrgetter(*_FLAG_FIELDS)
_stats_flags = itemgetter(*_FLAG_FIELDS)
