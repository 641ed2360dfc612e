"""A simulated Arduino: the firmware's behaviour (firmware/src/main.c) on a SimRover, over a pseudo-terminal.

The host opens `SimArduino.path` (the pty slave, raw mode) exactly as it opens /dev/arduino and speaks the
wire protocol (docs/protocol.md): HELLO at boot and on HELLO_REQUEST, ENCODERS at the configured rate with
the last MOTOR seq, SONAR after every ping of the sweep, STATUS at 1 Hz with saturating counters and flags,
CONFIG answered by CONFIG_ACK (clamped like the firmware), HEARTBEAT by HEARTBEAT_ACK, and the motor
watchdog: neutral from boot until the first MOTOR, and again `motor_timeout_ms` after the last one.
Every device time (device_ms) is simulated time since the simulated boot.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import termios
import tty
from dataclasses import dataclass
from pathlib import Path

from roverd.clock import note_received, note_sent
from roverd.protocol import wire
from roverd.sim.realtime import RealTimeRunner
from roverd.sim.sensors import SensorReading, SonarReading, wrap_int32

FW_VERSION = (1, 0, 0)
BUILD_ID_SIM = 0x5153494D  # "MISQ" little-endian: marks the simulator in HELLO.build_id
TX_BUFFER_BYTES = 4096  # beyond this the host is not reading: frames are dropped and counted, as on the Uno
STATUS_PERIOD_S = 1.0
_RX_CRC_KINDS = (
    wire.ErrorKind.COBS,
    wire.ErrorKind.SHORT,
    wire.ErrorKind.CRC,
    wire.ErrorKind.VERSION,
    wire.ErrorKind.TYPE,
    wire.ErrorKind.LENGTH,
)


@dataclass(frozen=True, slots=True)
class PtyPair:
    """A pseudo-terminal: the device side (master, ours) and the slave path the host opens."""

    master: int
    slave: int
    path: str


def open_pty(link_path: Path | None = None) -> PtyPair:
    """Create a raw pty (like the Uno's USB serial); optionally point a symlink at it, as udev does."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    if link_path is not None:
        tmp = link_path.with_suffix(".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(path)
        tmp.replace(link_path)
    return PtyPair(master, slave, path)


def close_pty(pty: PtyPair) -> None:
    """Close both ends of a pty that no SimArduino adopted (errors ignored: it may be closed already)."""
    for fd in (pty.master, pty.slave):
        with contextlib.suppress(OSError):
            os.close(fd)


def _sat16(n: int) -> int:
    return min(n, 0xFFFF)


class SimArduino:
    """The firmware on a simulated rover behind a pty; attach to a RealTimeRunner, then `open()`."""

    def __init__(
        self,
        runner: RealTimeRunner,
        link_path: Path | None = None,
        build_id: int = BUILD_ID_SIM,
        fw_version: tuple[int, int, int] = FW_VERSION,
    ) -> None:
        self.runner = runner
        self.rover = runner.rover
        self.link_path = link_path  # optional symlink to the pty, like udev's /dev/arduino
        self.build_id = build_id
        self.fw_version = fw_version
        self.path = ""
        self._master: int | None = None
        self._slave: int | None = None
        self._tx = bytearray()
        self._writer_added = False
        self._remove_hook = runner.add_hook(self._on_step)
        self.rover.encoder_enabled = False  # the firmware's own encoder schedule below replaces the rover's
        self.frames_sent = 0
        self.frames_received = 0
        self._boot(wire.RESET_POWER_ON)

    # --- lifecycle -------------------------------------------------------------------------------------

    def open(self, pty: PtyPair | None = None) -> str:
        """Plug in: take (or create) the pty and boot the board; returns the slave path the host opens.

        Plugging in powers the Uno: it boots (power-on reset), sends HELLO and starts its telemetry.
        """
        if self._master is not None:
            return self.path
        pty = pty or open_pty(self.link_path)
        self._master, self._slave = pty.master, pty.slave  # keep the slave open: no hang-up when the host reopens
        self.path = pty.path
        asyncio.get_running_loop().add_reader(pty.master, self._on_readable)
        self._boot(wire.RESET_POWER_ON)
        return self.path

    def close(self) -> None:
        """Close the pty, as a pulled USB cable does; safe to call twice."""
        if self._master is not None:
            with contextlib.suppress(RuntimeError):  # no running loop any more: nothing to unregister
                loop = asyncio.get_running_loop()
                loop.remove_reader(self._master)
                if self._writer_added:
                    loop.remove_writer(self._master)
            self._writer_added = False
            os.close(self._master)
            self._master = None
        if self._slave is not None:
            os.close(self._slave)
            self._slave = None
        self._tx.clear()

    def detach(self) -> None:
        """Stop receiving steps from the runner (after close)."""
        self._remove_hook()

    def reset(self, cause: int = wire.RESET_EXTERNAL) -> None:
        """Reset the board (DTR, reset button, watchdog): counters, seq, config and clock restart; HELLO."""
        self._tx.clear()
        self._boot(cause)

    # --- state -----------------------------------------------------------------------------------------

    @property
    def device_ms(self) -> int:
        """millis() of the simulated board: simulated ms since its last boot (uint32)."""
        return round((self.rover.t_s - self._boot_t_s) * 1000.0) & 0xFFFFFFFF

    @property
    def watchdog_tripped(self) -> bool:
        """True while the outputs are neutral because no fresh MOTOR frame arrived."""
        return self._watchdog_tripped

    def counters(self) -> dict[str, int]:
        """The STATUS counters as the firmware would report them now."""
        crc = sum(self._decoder.errors[k] for k in _RX_CRC_KINDS)
        return {
            "rx_crc_errors": _sat16(crc),
            "rx_overflows": _sat16(self._decoder.errors[wire.ErrorKind.OVERFLOW]),
            "watchdog_stops": _sat16(self._watchdog_stops),
            "loop_overruns": _sat16(self._loop_overruns),
        }

    # --- internals -------------------------------------------------------------------------------------

    def _boot(self, cause: int) -> None:
        rover = self.rover
        self._boot_t_s = rover.t_s
        self._reset_cause = cause
        self._seq = 0
        self._ack_seq = 0
        self._watchdog_tripped = True  # neutral from boot until the first MOTOR
        self._watchdog_deadline_s = 0.0
        self.motor_arrival_s = -1.0  # simulated time of the last valid MOTOR (-1: none since boot)
        self.watchdog_stop_s = -1.0  # simulated time the watchdog last neutralised the motors
        self._watchdog_stops = 0
        self._loop_overruns = 0
        self._decoder = wire.FrameDecoder(accept=wire.HOST_TO_DEVICE)
        self._config = wire.DEFAULT_CONFIG
        self._enc_offset = rover.encoder_counts()  # the counters restart at zero with the board
        rover.set_motors(0.0, 0.0)
        p = self._config
        rover.restart_sweep(p.sweep_min_deg, p.sweep_max_deg, p.step_deg, p.step_delay_ms / 1000.0)
        self._enc_period_s = 1.0 / p.encoder_rate_hz
        self._next_status_s = rover.t_s + STATUS_PERIOD_S
        # As main(): HELLO, then the loop's first pass sends ENCODERS at once.
        self._send_hello(cause)
        self._next_enc_s = rover.t_s
        self._poll_encoders(rover.t_s)

    def preset_counts(self, counts: int) -> None:
        """Make both encoder counters read `counts` now, as if the board had been counting for weeks."""
        # The counters are the rover's counts minus the counts at boot: moving that baseline shifts both
        # without a step in the wheel angles.
        left, right = self.rover.encoder_counts()
        self._enc_offset = (left - counts, right - counts)

    def _counts(self) -> tuple[int, int]:
        left, right = self.rover.encoder_counts()
        return wrap_int32(left - self._enc_offset[0]), wrap_int32(right - self._enc_offset[1])

    def _on_step(self, t_s: float, readings: list[SensorReading]) -> None:
        if not self._watchdog_tripped and t_s >= self._watchdog_deadline_s - 1e-9:
            self._watchdog_tripped = True
            self._watchdog_stops += 1
            self.watchdog_stop_s = t_s
            self.rover.set_motors(0.0, 0.0)
        for r in readings:
            if isinstance(r, SonarReading):
                left, right = self._counts()
                self._send(wire.Sonar(self.device_ms, r.angle_deg, r.echo_us, left, right))
        self._poll_encoders(t_s)
        if t_s >= self._next_status_s - 1e-9:
            c = self.counters()
            flags = (wire.STATUS_FLAG_WATCHDOG if self._watchdog_tripped else 0) | (
                wire.STATUS_FLAG_SWEEP if self.rover.sonar.sweeping else 0
            )
            self._send(wire.Status(device_ms=self.device_ms, flags=flags, **c))
            self._next_status_s += STATUS_PERIOD_S

    def _poll_encoders(self, t_s: float) -> None:
        if t_s < self._next_enc_s - 1e-9:
            return
        left, right = self._counts()
        self._send(wire.Encoders(self.device_ms, left, right, self._ack_seq))
        self._next_enc_s += self._enc_period_s
        if t_s >= self._next_enc_s - 1e-9:  # a whole period missed: count it, do not burst
            self._loop_overruns += 1
            self._next_enc_s = t_s + self._enc_period_s

    def _on_readable(self) -> None:
        if self._master is None:
            return
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return  # EIO while nobody holds the slave: nothing to read
        note_received(len(data))
        for decoded in self._decoder.feed(data):
            self.frames_received += 1
            self._on_frame(decoded)

    def _on_frame(self, decoded: wire.DecodedFrame) -> None:
        frame = decoded.frame
        rover = self.rover
        if isinstance(frame, wire.Motor):
            # The deadline runs from the arrival of the frame (the firmware stamps the delimiter's arrival).
            rover.set_motors(_permille(frame.left_permille), _permille(frame.right_permille))
            self.motor_arrival_s = rover.t_s
            self._watchdog_deadline_s = rover.t_s + self._config.motor_timeout_ms / 1000.0
            self._ack_seq = decoded.seq
            self._watchdog_tripped = False
        elif isinstance(frame, wire.Config):
            cfg = wire.clamp_config(frame)
            self._config = cfg
            rover.configure_sweep(cfg.sweep_min_deg, cfg.sweep_max_deg, cfg.step_deg, cfg.step_delay_ms / 1000.0)
            self._enc_period_s = 1.0 / cfg.encoder_rate_hz
            self._send(wire.ConfigAck(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}))
            self._next_enc_s = rover.t_s  # the new rate starts now
            self._poll_encoders(rover.t_s)
        elif isinstance(frame, wire.Heartbeat):
            self._send(wire.HeartbeatAck(decoded.seq))
        elif isinstance(frame, wire.HelloRequest):
            self._send_hello(0)

    def _send_hello(self, cause: int) -> None:
        major, minor, patch = self.fw_version
        self._send(wire.Hello(wire.PROTOCOL_VERSION, major, minor, patch, self.build_id, cause))

    def _send(self, frame: wire.Frame) -> None:
        if self._master is None:
            return  # unplugged: the board runs on, nobody hears it
        data = wire.encode(frame, self._seq)
        if len(self._tx) + len(data) > TX_BUFFER_BYTES:
            self._loop_overruns += 1  # the TX ring is full: drop, never wait (seq not used, as the firmware)
            return
        self._seq = (self._seq + 1) & 0xFF
        self.frames_sent += 1
        self._tx += data
        self._flush()

    def _flush(self) -> None:
        if self._master is None or not self._tx:
            return
        try:
            n = os.write(self._master, self._tx)
        except BlockingIOError:
            n = 0
        except OSError:
            self._tx.clear()
            return
        del self._tx[:n]
        if n:
            note_sent(n)
        loop = asyncio.get_running_loop()
        if self._tx and not self._writer_added:
            loop.add_writer(self._master, self._flush)
            self._writer_added = True
        elif not self._tx and self._writer_added:
            loop.remove_writer(self._master)
            self._writer_added = False


def _permille(value: int) -> float:
    return max(-1000, min(1000, value)) / 1000.0
