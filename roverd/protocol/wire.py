"""The roverd Arduino wire protocol, version 1 (docs/protocol.md): frames, encode/decode, streaming decoder.

On the wire: COBS(header | seq | payload | crc16 little-endian) 0x00, header = version << 5 | type.
Pure: no I/O, no clock. firmware/src/protocol.h is generated from the definitions here (gen_header.py).
"""

from __future__ import annotations

import math
import struct
from binascii import crc_hqx
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields
from enum import IntEnum, StrEnum
from typing import ClassVar, NamedTuple

from roverd.protocol.cobs import CobsDecodeError, cobs_decode, cobs_encode

PROTOCOL_VERSION = 1
VERSION_SHIFT = 5  # header bits 7..5 carry the version, bits 4..0 the frame type
TYPE_MASK = 0x1F
HEADER_BYTES = 2  # header byte + seq
CRC_BYTES = 2
MIN_FRAME_BYTES = HEADER_BYTES + CRC_BYTES  # a decoded frame shorter than this is "short"
MAX_FRAME_BYTES = 64  # encoded bytes before the 0x00; longer is an overflow (no valid frame comes close)
CRC_INIT = 0xFFFF  # CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no xorout
CRC_POLY = 0x1021
DELIMITER = b"\x00"

# STATUS.flags bits
STATUS_FLAG_WATCHDOG = 0x01  # the motor watchdog tripped; outputs are neutral
STATUS_FLAG_SWEEP = 0x02  # the sonar sweep is running

# HELLO.reset_cause bits: the ATmega328P MCUSR at boot
RESET_POWER_ON = 0x01  # PORF
RESET_EXTERNAL = 0x02  # EXTRF: reset pin, i.e. DTR toggled by opening the port
RESET_BROWN_OUT = 0x04  # BORF
RESET_WATCHDOG = 0x08  # WDRF

# MOTOR: per mille of full speed; Sabertooth R/C pulse = 1500 us + command / 2
MOTOR_CMD_MAX_PERMILLE = 1000
PULSE_NEUTRAL_US = 1500
PULSE_MIN_US = 1000
PULSE_MAX_US = 2000


class FrameType(IntEnum):
    """Frame type: the low 5 bits of the header byte."""

    HELLO = 0x01
    ENCODERS = 0x02
    SONAR = 0x03
    STATUS = 0x04
    CONFIG_ACK = 0x05
    HEARTBEAT_ACK = 0x06
    MOTOR = 0x10
    CONFIG = 0x11
    HEARTBEAT = 0x12
    HELLO_REQUEST = 0x13


DEVICE_TO_HOST = frozenset(
    {
        FrameType.HELLO,
        FrameType.ENCODERS,
        FrameType.SONAR,
        FrameType.STATUS,
        FrameType.CONFIG_ACK,
        FrameType.HEARTBEAT_ACK,
    }
)
HOST_TO_DEVICE = frozenset(FrameType) - DEVICE_TO_HOST


# --- frames ------------------------------------------------------------------------------------------------
# Each frame class carries its type and its little-endian struct layout; field order is the wire order.


@dataclass(frozen=True, slots=True)
class Hello:
    """HELLO: sent after every reset and in answer to HELLO_REQUEST."""

    TYPE: ClassVar[FrameType] = FrameType.HELLO
    FORMAT: ClassVar[str] = "<BBBBIB"
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    build_id: int
    reset_cause: int


@dataclass(frozen=True, slots=True)
class Encoders:
    """ENCODERS: int32 tick totals since reset at device_ms; ack_seq = seq of the last valid MOTOR."""

    TYPE: ClassVar[FrameType] = FrameType.ENCODERS
    FORMAT: ClassVar[str] = "<IiiB"
    device_ms: int
    left_ticks: int
    right_ticks: int
    ack_seq: int


@dataclass(frozen=True, slots=True)
class Sonar:
    """SONAR: one sweep step; angle 0 = right, 90 = ahead; echo_us round trip, 0 = no echo."""

    TYPE: ClassVar[FrameType] = FrameType.SONAR
    FORMAT: ClassVar[str] = "<IBHii"
    device_ms: int
    angle_deg: int
    echo_us: int
    left_ticks: int
    right_ticks: int


@dataclass(frozen=True, slots=True)
class Status:
    """STATUS at 1 Hz: saturating counters since reset and STATUS_FLAG_* bits."""

    TYPE: ClassVar[FrameType] = FrameType.STATUS
    FORMAT: ClassVar[str] = "<IHHHHB"
    device_ms: int
    rx_crc_errors: int
    rx_overflows: int
    watchdog_stops: int
    loop_overruns: int
    flags: int


@dataclass(frozen=True, slots=True)
class _ConfigPayload:
    """The CONFIG / CONFIG_ACK payload."""

    FORMAT: ClassVar[str] = "<BBBHBH"
    sweep_min_deg: int
    sweep_max_deg: int
    step_deg: int
    step_delay_ms: int
    encoder_rate_hz: int
    motor_timeout_ms: int


@dataclass(frozen=True, slots=True)
class ConfigAck(_ConfigPayload):
    """CONFIG_ACK: the configuration as the firmware applied it (clamped to its limits)."""

    TYPE: ClassVar[FrameType] = FrameType.CONFIG_ACK


@dataclass(frozen=True, slots=True)
class HeartbeatAck:
    """HEARTBEAT_ACK: answers the HEARTBEAT whose seq it echoes."""

    TYPE: ClassVar[FrameType] = FrameType.HEARTBEAT_ACK
    FORMAT: ClassVar[str] = "<B"
    echoed_seq: int


@dataclass(frozen=True, slots=True)
class Motor:
    """MOTOR: left and right command in per mille of full speed (-1000..1000); feeds the motor watchdog."""

    TYPE: ClassVar[FrameType] = FrameType.MOTOR
    FORMAT: ClassVar[str] = "<hh"
    left_permille: int
    right_permille: int

    @classmethod
    def from_normalised(cls, left: float, right: float) -> Motor:
        """MOTOR from normalised commands in -1..1 (clamped)."""
        return cls(normalised_to_permille(left), normalised_to_permille(right))


@dataclass(frozen=True, slots=True)
class Config(_ConfigPayload):
    """CONFIG: sweep limits (deg), step (deg), step delay (ms), encoder rate (Hz), motor timeout (ms)."""

    TYPE: ClassVar[FrameType] = FrameType.CONFIG


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """HEARTBEAT: empty; answered by HEARTBEAT_ACK; does not feed the motor watchdog."""

    TYPE: ClassVar[FrameType] = FrameType.HEARTBEAT
    FORMAT: ClassVar[str] = "<"


@dataclass(frozen=True, slots=True)
class HelloRequest:
    """HELLO_REQUEST: empty; answered by HELLO."""

    TYPE: ClassVar[FrameType] = FrameType.HELLO_REQUEST
    FORMAT: ClassVar[str] = "<"


Frame = Hello | Encoders | Sonar | Status | ConfigAck | HeartbeatAck | Motor | Config | Heartbeat | HelloRequest
FRAME_CLASSES: tuple[type[Frame], ...] = (
    Hello,
    Encoders,
    Sonar,
    Status,
    ConfigAck,
    HeartbeatAck,
    Motor,
    Config,
    Heartbeat,
    HelloRequest,
)


class _Layout(NamedTuple):
    cls: Callable[..., Frame]
    codec: struct.Struct
    names: tuple[str, ...]


_LAYOUTS: dict[int, _Layout] = {
    int(c.TYPE): _Layout(c, struct.Struct(c.FORMAT), tuple(f.name for f in fields(c))) for c in FRAME_CLASSES
}
PAYLOAD_BYTES: dict[FrameType, int] = {FrameType(t): lay.codec.size for t, lay in _LAYOUTS.items()}


def field_offsets(cls: type[Frame]) -> list[tuple[str, int, str]]:
    """(field name, byte offset within the payload, struct code) for every field of a frame class."""
    out: list[tuple[str, int, str]] = []
    offset = 0
    for f, code in zip(fields(cls), cls.FORMAT[1:], strict=True):
        out.append((f.name, offset, code))
        offset += struct.calcsize("<" + code)
    return out


def wire_bytes(frame_type: FrameType) -> int:
    """Bytes on the wire for one frame of this type: header, payload, CRC, COBS overhead and delimiter."""
    body = HEADER_BYTES + PAYLOAD_BYTES[frame_type] + CRC_BYTES
    return body + 1 + len(DELIMITER)  # COBS adds exactly one byte below 254


# --- config limits -----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ConfigLimit:
    """Firmware limits and default of one CONFIG field (in the field's own unit)."""

    min: int
    max: int
    default: int


CONFIG_LIMITS: dict[str, ConfigLimit] = {
    "sweep_min_deg": ConfigLimit(0, 180, 0),
    "sweep_max_deg": ConfigLimit(0, 180, 180),
    "step_deg": ConfigLimit(1, 45, 1),
    "step_delay_ms": ConfigLimit(30, 1000, 100),  # the servo and the PING))) need 30 ms per step
    "encoder_rate_hz": ConfigLimit(1, 100, 50),
    "motor_timeout_ms": ConfigLimit(50, 2000, 250),
}
DEFAULT_CONFIG = Config(**{name: lim.default for name, lim in CONFIG_LIMITS.items()})


def clamp_config(config: Config) -> Config:
    """Clamp every field to the firmware limits; a sweep with min > max is swapped (as the firmware does)."""
    values = {name: min(max(getattr(config, name), lim.min), lim.max) for name, lim in CONFIG_LIMITS.items()}
    if values["sweep_min_deg"] > values["sweep_max_deg"]:
        values["sweep_min_deg"], values["sweep_max_deg"] = values["sweep_max_deg"], values["sweep_min_deg"]
    return Config(**values)


# --- motor values ------------------------------------------------------------------------------------------


def normalised_to_permille(value: float) -> int:
    """Normalised command -1..1 (clamped; NaN -> 0) to per mille -1000..1000, rounded to nearest."""
    if math.isnan(value):
        return 0
    clamped = min(max(value, -1.0), 1.0)
    return round(clamped * MOTOR_CMD_MAX_PERMILLE)


def permille_to_pulse_us(cmd_permille: int) -> float:
    """Per-mille command (clamped to +-1000) to the Sabertooth R/C pulse width in us: 1500 + cmd / 2."""
    clamped = min(max(cmd_permille, -MOTOR_CMD_MAX_PERMILLE), MOTOR_CMD_MAX_PERMILLE)
    return PULSE_NEUTRAL_US + clamped / 2


def pulse_us_to_permille(pulse_us: float) -> int:
    """R/C pulse width in us back to the per-mille command (rounded, clamped): 2 * (pulse - 1500)."""
    cmd = round(2 * (pulse_us - PULSE_NEUTRAL_US))
    return min(max(cmd, -MOTOR_CMD_MAX_PERMILLE), MOTOR_CMD_MAX_PERMILLE)


# --- errors ------------------------------------------------------------------------------------------------


class ErrorKind(StrEnum):
    """Why a received frame was dropped (one counter each in FrameDecoder)."""

    COBS = "cobs"
    SHORT = "short"
    CRC = "crc"
    VERSION = "version"
    TYPE = "type"
    LENGTH = "length"
    OVERFLOW = "overflow"


class WireError(ValueError):
    """A received frame is invalid; `kind` says why."""

    kind: ClassVar[ErrorKind]


class CobsError(WireError):
    """The COBS encoding is invalid."""

    kind = ErrorKind.COBS


class ShortFrameError(WireError):
    """The decoded frame is shorter than header + CRC (4 bytes)."""

    kind = ErrorKind.SHORT


class CrcError(WireError):
    """The CRC-16 does not match."""

    kind = ErrorKind.CRC


class VersionError(WireError):
    """The header's version bits are not PROTOCOL_VERSION."""

    kind = ErrorKind.VERSION


class UnknownTypeError(WireError):
    """The frame type is unknown (or not accepted by this receiver)."""

    kind = ErrorKind.TYPE


class LengthError(WireError):
    """The payload length is not the one the frame type defines."""

    kind = ErrorKind.LENGTH


class FrameOverflowError(WireError):
    """More than MAX_FRAME_BYTES encoded bytes before the 0x00 delimiter."""

    kind = ErrorKind.OVERFLOW


# --- encode / decode ---------------------------------------------------------------------------------------


class DecodedFrame(NamedTuple):
    """A valid frame and the sender's sequence number."""

    frame: Frame
    seq: int


def encode(frame: Frame, seq: int) -> bytes:
    """The full on-wire bytes of `frame` with sequence number `seq` (0..255), 0x00 delimiter included."""
    if not 0 <= seq <= 0xFF:
        raise ValueError(f"seq {seq} outside 0..255")
    layout = _LAYOUTS[int(frame.TYPE)]
    try:
        payload = layout.codec.pack(*(getattr(frame, name) for name in layout.names))
    except struct.error as exc:
        raise ValueError(f"{type(frame).__name__} field out of range: {exc}") from exc
    body = bytes(((PROTOCOL_VERSION << VERSION_SHIFT) | int(frame.TYPE), seq)) + payload
    body += crc_hqx(body, CRC_INIT).to_bytes(CRC_BYTES, "little")
    return cobs_encode(body) + DELIMITER


def _decode_body(raw: bytes, accept: frozenset[int] | None) -> DecodedFrame:
    """Decode COBS bytes without delimiter; raises the WireError subclass for the first check that fails."""
    if len(raw) > MAX_FRAME_BYTES:
        raise FrameOverflowError(f"{len(raw)} bytes before the delimiter (max {MAX_FRAME_BYTES})")
    if not raw:
        raise CobsError("empty frame")
    try:
        body = cobs_decode(raw)
    except CobsDecodeError as exc:
        raise CobsError(str(exc)) from exc
    if len(body) < MIN_FRAME_BYTES:
        raise ShortFrameError(f"{len(body)} bytes decoded (min {MIN_FRAME_BYTES})")
    crc_rx = int.from_bytes(body[-CRC_BYTES:], "little")
    crc_calc = crc_hqx(body[:-CRC_BYTES], CRC_INIT)
    if crc_rx != crc_calc:
        raise CrcError(f"crc {crc_rx:#06x} != {crc_calc:#06x}")
    header = body[0]
    version = header >> VERSION_SHIFT
    if version != PROTOCOL_VERSION:
        raise VersionError(f"version {version} (expected {PROTOCOL_VERSION})")
    frame_type = header & TYPE_MASK
    layout = _LAYOUTS.get(frame_type)
    if layout is None or (accept is not None and frame_type not in accept):
        raise UnknownTypeError(f"frame type {frame_type:#04x}")
    payload = body[HEADER_BYTES:-CRC_BYTES]
    if len(payload) != layout.codec.size:
        raise LengthError(f"type {frame_type:#04x}: payload {len(payload)} bytes, expected {layout.codec.size}")
    return DecodedFrame(layout.cls(*layout.codec.unpack(payload)), body[1])


def decode_frame(raw: bytes) -> DecodedFrame:
    """Decode one frame's on-wire bytes (trailing 0x00 optional) to (frame, seq); raises a WireError."""
    if raw.endswith(DELIMITER):
        raw = raw[:-1]
    return _decode_body(bytes(raw), None)


class FrameDecoder:
    """Streaming decoder: feed it any bytes; it returns the valid frames and counts every rejection.

    It never raises on input. After garbage it resynchronises at the next 0x00. Empty frames (0x00 0x00)
    are ignored, so a sender may send a 0x00 first to terminate whatever partial frame the receiver holds.
    """

    def __init__(self, accept: Iterable[FrameType] | None = None) -> None:
        """`accept`: the frame types this receiver expects (others count as type errors); None = all."""
        self._accept = None if accept is None else frozenset(int(t) for t in accept)
        self._buf = bytearray()
        self._discarding = False  # after an overflow: drop bytes until the next 0x00
        self._last_seq: int | None = None
        self.errors: dict[ErrorKind, int] = dict.fromkeys(ErrorKind, 0)
        self.frames_ok = 0
        self.seq_gaps = 0  # number of gaps in the sender's seq
        self.lost_frames = 0  # frames missing according to seq (sum of gap sizes)
        self.bytes_in = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[DecodedFrame]:
        """Consume received bytes; return the frames completed by them, in order."""
        chunk_all = bytes(data)
        self.bytes_in += len(chunk_all)
        out: list[DecodedFrame] = []
        start = 0
        while (end := chunk_all.find(0, start)) >= 0:
            self._end_frame(chunk_all[start:end], out)
            start = end + 1
        self._append(chunk_all[start:])
        return out

    def reset_seq(self) -> None:
        """Forget the last seq (e.g. after reconnecting) so the next frame does not count as a gap."""
        self._last_seq = None

    def counters(self) -> dict[str, int]:
        """All counters by name: frames_ok, seq_gaps, lost_frames, bytes_in and one per ErrorKind."""
        out = {"frames_ok": self.frames_ok, "seq_gaps": self.seq_gaps, "lost_frames": self.lost_frames}
        out["bytes_in"] = self.bytes_in
        out.update({f"err_{k.value}": v for k, v in self.errors.items()})
        return out

    def _append(self, part: bytes) -> None:
        if self._discarding or not part:
            return
        self._buf += part
        if len(self._buf) > MAX_FRAME_BYTES:
            # Count once and drop the rest up to the next delimiter rather than buffering without bound.
            self.errors[ErrorKind.OVERFLOW] += 1
            self._buf.clear()
            self._discarding = True

    def _end_frame(self, tail: bytes, out: list[DecodedFrame]) -> None:
        if self._discarding:
            self._discarding = False
            return
        if self._buf:
            raw = bytes(self._buf) + tail
            self._buf.clear()
        else:
            raw = tail
        if not raw:
            return
        try:
            decoded = _decode_body(raw, self._accept)
        except WireError as exc:
            self.errors[exc.kind] += 1
            return
        self.frames_ok += 1
        seq = decoded.seq
        # A HELLO follows a reset, where the device's seq restarts: not a gap.
        if self._last_seq is not None and decoded.frame.TYPE is not FrameType.HELLO:
            gap = (seq - self._last_seq - 1) & 0xFF
            if gap:
                self.seq_gaps += 1
                self.lost_frames += gap
        self._last_seq = seq
        out.append(decoded)
