"""The Arduino's decoded frames -> `arduino/encoders`, `arduino/sonar` and `arduino/status`; no serial port.

`ArduinoConversion` is everything the Arduino link does with a frame once it is decoded: it applies the
`arduino.invert_*` wiring fixes (an encoder's counts on the way in, a motor's command on the way out), tells a
board's reset from the answer to a HELLO_REQUEST and from a device clock that jumps back, publishes the
telemetry and the link's status events (hello, reset, status, disconnected) and keeps the link's counters.
`links.arduino.ArduinoLink` feeds it from its serial port and decides when a session ends (port errors,
silence); a headless scenario (`sim/headless.py`) feeds it the simulated board's frames directly, so both
convert with the same code. Receipt times are arguments: it reads no clock itself.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

from roverd.bus import Bus
from roverd.config import ArduinoConfig
from roverd.messages import ArduinoHealth, ArduinoStatus, EncoderTicks, SonarEcho
from roverd.protocol import wire
from roverd.topics import ARDUINO_ENCODERS, ARDUINO_SONAR, ARDUINO_STATUS

log = logging.getLogger(__name__)

# device_ms going backwards by more than this (without a HELLO) also means the board was reset.
RESET_BACKSTEP_MS = 1000
# A HELLO this soon after our HELLO_REQUEST is its answer, not a reboot (the boot HELLO may come first).
HELLO_ANSWER_WINDOW_S = 1.0


def int32(n: int) -> int:
    """n wrapped to a signed 32-bit integer, as the firmware's counters wrap."""
    return (n + 2**31) % 2**32 - 2**31


def link_counters(port: str) -> dict[str, Any]:
    """A link's counters at start: the fields of ArduinoHealth but t, not connected."""
    stats = {f.name: f.default for f in dataclasses.fields(ArduinoHealth) if f.name not in ("t", "connected", "port")}
    stats.update(connected=False, port=port)
    return stats


class LinkDown(Exception):
    """The session ended: port error, silence, or a protocol mismatch."""


class ArduinoConversion:
    """One board's decoded frames -> EncoderTicks, SonarEcho and ArduinoStatus on the bus, counted in `stats`."""

    def __init__(self, bus: Bus, config: ArduinoConfig, stats: dict[str, Any] | None = None,
                 port: str = "") -> None:
        """`stats`: the link's counters (`link_counters`), updated in place; new ones if None. `port` names
        the board in log lines."""
        self.stats = stats if stats is not None else link_counters(port)
        self.port = port
        self.hello: wire.Hello | None = None  # the session's HELLO; None until the handshake is answered
        self.motor_signs = config.motor_signs()
        self.encoder_signs = config.encoder_signs()
        self._encoders = bus.get(ARDUINO_ENCODERS)
        self._sonar = bus.get(ARDUINO_SONAR)
        self._status = bus.get(ARDUINO_STATUS)
        self._last_device_ms: int | None = None
        self._last_hello_request = -1e9

    # -- the session --

    def new_session(self) -> None:
        """A new session starts (the port was opened): no HELLO yet, no device clock to compare with."""
        self.hello = None
        self._last_device_ms = None

    def hello_requested(self, now: float) -> None:
        """A HELLO_REQUEST went out at laptop time `now` (s): a HELLO soon after is its answer."""
        self._last_hello_request = now

    def link_lost(self, now: float) -> bool:
        """The session ended at `now` (s): publish the disconnect if it was connected; True if it was."""
        if not self.stats["connected"]:
            return False
        self.stats["connected"] = False
        self._status.publish(ArduinoStatus(t=now, event="disconnected", connected=False))
        return True

    # -- frames in, messages out --

    def on_counters(self, counters: dict[str, int]) -> None:
        """The frame decoder's counters (wire.FrameDecoder.counters) into the link's."""
        self.stats["crc_errors"] = counters["err_crc"]
        self.stats["decode_errors"] = sum(v for k, v in counters.items() if k.startswith("err_"))
        self.stats["lost_frames"] = counters["lost_frames"]

    def on_frame(self, frame: wire.Frame, now: float, in_handshake: bool) -> None:
        """Convert one decoded frame received at laptop time `now` (s); `in_handshake`: before the session's
        first HELLO was answered. Raises LinkDown if the firmware speaks another protocol version. A
        HEARTBEAT_ACK is counted only: the round trip is the sender's to measure."""
        self.stats["frames"] += 1
        if isinstance(frame, wire.Encoders):
            self._check_backstep(frame.device_ms, now)
            left, right = self.counts(frame.left_ticks, frame.right_ticks)
            self._encoders.publish(EncoderTicks(t=now, device_ms=frame.device_ms, left_ticks=left,
                                                right_ticks=right, ack_seq=frame.ack_seq))
        elif isinstance(frame, wire.Sonar):
            self._check_backstep(frame.device_ms, now)
            left, right = self.counts(frame.left_ticks, frame.right_ticks)
            self._sonar.publish(SonarEcho(t=now, device_ms=frame.device_ms, angle_deg=frame.angle_deg,
                                          echo_us=frame.echo_us, left_ticks=left, right_ticks=right))
        elif isinstance(frame, wire.Hello):
            self._on_hello(frame, now, in_handshake)
        elif isinstance(frame, wire.Status):
            self._check_backstep(frame.device_ms, now)
            self._on_status(frame, now)
        elif isinstance(frame, wire.ConfigAck):
            log.info("event=arduino_config_ack %s",
                     " ".join(f"{f.name}={getattr(frame, f.name)}" for f in dataclasses.fields(frame)))

    # -- the wiring fixes --

    def counts(self, left: int, right: int) -> tuple[int, int]:
        """The firmware's int32 counts with the configured encoder inversions (an inverted count wraps too)."""
        sl, sr = self.encoder_signs
        return (left if sl > 0 else int32(-left)), (right if sr > 0 else int32(-right))

    def motor_out(self, left: float, right: float) -> tuple[float, float]:
        """A drive command (forward positive) as the board's motors take it, with the configured inversions."""
        sl, sr = self.motor_signs
        return sl * left, sr * right

    # -- frame kinds --

    def _on_hello(self, hello: wire.Hello, now: float, in_handshake: bool) -> None:
        if hello.protocol_version != wire.PROTOCOL_VERSION:
            raise LinkDown(f"firmware speaks protocol {hello.protocol_version}, roverd {wire.PROTOCOL_VERSION}")
        version = f"{hello.fw_major}.{hello.fw_minor}.{hello.fw_patch}"
        first = self.hello is None
        self.hello = hello
        self._last_device_ms = None
        self.stats.update(firmware=version, build_id=hello.build_id, reset_cause=hello.reset_cause)
        answering = now - self._last_hello_request < HELLO_ANSWER_WINDOW_S
        if not first and answering:
            # The board's boot HELLO came first; this one answers a HELLO_REQUEST of the handshake.
            return
        if first and in_handshake:
            self.stats["connected"] = True
            log.info("event=arduino_connected port=%s firmware=%s reset_cause=%#x", self.port, version,
                     hello.reset_cause)
            event: str = "hello"
        else:
            # An unsolicited HELLO mid-session: the board reset (brown-out, watchdog, DTR). Counts restart at 0.
            self.stats["resets"] += 1
            log.warning("event=arduino_reset reset_cause=%#x", hello.reset_cause)
            event = "reset"
        self._status.publish(ArduinoStatus(
            t=now, event=event, connected=True, protocol_version=hello.protocol_version,  # type: ignore[arg-type]
            firmware_version=version, build_id=hello.build_id, reset_cause=hello.reset_cause,
        ))

    def _check_backstep(self, device_ms: int, now: float) -> None:
        last = self._last_device_ms
        self._last_device_ms = device_ms
        if last is not None and device_ms + RESET_BACKSTEP_MS < last:
            self.stats["resets"] += 1
            log.warning("event=arduino_reset reason=clock_backwards from_ms=%d to_ms=%d", last, device_ms)
            self._status.publish(ArduinoStatus(t=now, event="reset", connected=True))

    def _on_status(self, status: wire.Status, now: float) -> None:
        tripped = bool(status.flags & wire.STATUS_FLAG_WATCHDOG)
        self.stats.update(rx_crc_errors=status.rx_crc_errors, watchdog_stops=status.watchdog_stops,
                          rx_overflows=status.rx_overflows, loop_overruns=status.loop_overruns,
                          watchdog_tripped=tripped)
        hello = self.hello
        self._status.publish(ArduinoStatus(
            t=now, event="status", connected=True,
            protocol_version=hello.protocol_version if hello else 0,
            firmware_version=self.stats["firmware"], build_id=hello.build_id if hello else 0,
            reset_cause=hello.reset_cause if hello else 0, rx_crc_errors=status.rx_crc_errors,
            rx_overflows=status.rx_overflows, watchdog_stops=status.watchdog_stops,
            loop_overruns=status.loop_overruns, watchdog_tripped=tripped,
        ))
