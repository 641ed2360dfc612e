"""Arduino wire protocol: byte format, round trips, a decoder that never raises and counts every reject."""

from __future__ import annotations

import math
import struct
from binascii import crc_hqx

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.protocol import wire
from roverd.protocol.cobs import CobsDecodeError, cobs_decode, cobs_encode

_RANGES = {
    "B": (0, 0xFF),
    "b": (-0x80, 0x7F),
    "H": (0, 0xFFFF),
    "h": (-0x8000, 0x7FFF),
    "I": (0, 0xFFFFFFFF),
    "i": (-(2**31), 2**31 - 1),
}


def frames_of(cls: type[wire.Frame]) -> st.SearchStrategy[wire.Frame]:
    """Any valid frame of this class: every field over its full integer range."""
    return st.builds(cls, *(st.integers(*_RANGES[code]) for _, _, code in wire.field_offsets(cls)))


any_frame = st.one_of([frames_of(c) for c in wire.FRAME_CLASSES])
seqs = st.integers(0, 255)


def raw_body(header: int, seq: int, payload: bytes) -> bytes:
    """A frame with a correct CRC but arbitrary header and payload, COBS-encoded with its delimiter."""
    body = bytes((header, seq)) + payload
    return cobs_encode(body + crc_hqx(body, 0xFFFF).to_bytes(2, "little")) + b"\x00"


# --- byte format ------------------------------------------------------------------------------------------


def test_crc_is_ccitt_false() -> None:
    # The CRC-16/CCITT-FALSE check value from the CRC catalogue: pins the variant the firmware must use.
    assert crc_hqx(b"123456789", wire.CRC_INIT) == 0x29B1


def test_encoder_frame_is_19_bytes_on_the_wire() -> None:
    data = wire.encode(wire.Encoders(device_ms=2**32 - 1, left_ticks=-(2**31), right_ticks=2**31 - 1, ack_seq=9), 3)
    assert len(data) == 19
    assert wire.wire_bytes(wire.FrameType.ENCODERS) == 19
    assert data.count(0) == 1
    assert data.endswith(b"\x00")


@pytest.mark.parametrize(
    ("frame_type", "wire_len"),
    [
        (wire.FrameType.HELLO, 15),
        (wire.FrameType.SONAR, 21),
        (wire.FrameType.STATUS, 19),
        (wire.FrameType.MOTOR, 10),
        (wire.FrameType.CONFIG, 14),
        (wire.FrameType.HEARTBEAT, 6),
    ],
)
def test_wire_sizes_match_the_link_budget(frame_type: wire.FrameType, wire_len: int) -> None:
    assert wire.wire_bytes(frame_type) == wire_len


def test_golden_encoder_frame() -> None:
    # Hand-checked: header 0x22 (v1, type 2), seq 7, 1 / -2 / 3 / 4 little-endian, CRC 0x07A2 little-endian.
    data = wire.encode(wire.Encoders(1, -2, 3, 4), 7)
    assert data.hex() == "04220701010106feffffff0301010404a20700"
    assert cobs_decode(data[:-1]) == bytes.fromhex("220701000000feffffff0300000004a207")


def test_header_carries_version_and_type() -> None:
    body = cobs_decode(wire.encode(wire.Motor(-1000, 1000), 200)[:-1])
    assert body[0] == (1 << 5) | 0x10
    assert body[1] == 200
    assert struct.unpack("<hh", body[2:6]) == (-1000, 1000)


def test_encode_rejects_out_of_range() -> None:
    with pytest.raises(ValueError, match="seq"):
        wire.encode(wire.Heartbeat(), 256)
    with pytest.raises(ValueError, match="out of range"):
        wire.encode(wire.Sonar(0, 181 + 100, 0, 0, 0), 0)  # angle_deg is a u8


# --- COBS -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("plain", "encoded"),
    [
        ("00", "0101"),
        ("0000", "010101"),
        ("11220033", "0311220233"),
        ("11223344", "0511223344"),
        ("11000000", "0211010101"),
        (bytes(range(1, 255)).hex(), "ff" + bytes(range(1, 255)).hex()),
        (bytes(range(0, 255)).hex(), "01ff" + bytes(range(1, 255)).hex()),
        (bytes(range(2, 256)).hex() + "00", "ff" + bytes(range(2, 256)).hex() + "0101"),
    ],
)
def test_cobs_reference_vectors(plain: str, encoded: str) -> None:
    assert cobs_encode(bytes.fromhex(plain)).hex() == encoded
    assert cobs_decode(bytes.fromhex(encoded)).hex() == plain


@given(st.binary(max_size=700))
def test_cobs_round_trip_and_no_zeros(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data
    if len(data) < 254:
        assert len(enc) == len(data) + 1


@pytest.mark.parametrize("bad", ["", "00", "0511", "031100"])
def test_cobs_rejects_invalid(bad: str) -> None:
    if bad == "":
        assert cobs_decode(b"") == b""  # empty is the decoder's business (ignored), not COBS's
        return
    with pytest.raises(CobsDecodeError):
        cobs_decode(bytes.fromhex(bad))


# --- round trips ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", wire.FRAME_CLASSES, ids=lambda c: c.__name__)
@settings(max_examples=60)
@given(data=st.data(), seq=seqs)
def test_round_trip_every_type(cls: type[wire.Frame], data: st.DataObject, seq: int) -> None:
    frame = data.draw(frames_of(cls))
    encoded = wire.encode(frame, seq)
    assert wire.decode_frame(encoded) == (frame, seq)
    assert wire.decode_frame(encoded[:-1]) == (frame, seq)
    dec = wire.FrameDecoder()
    assert dec.feed(encoded) == [wire.DecodedFrame(frame, seq)]
    assert dec.frames_ok == 1
    assert sum(dec.errors.values()) == 0


def test_config_and_config_ack_are_distinct() -> None:
    values = (10, 170, 5, 60, 20, 500)
    got = wire.decode_frame(wire.encode(wire.ConfigAck(*values), 1)).frame
    assert isinstance(got, wire.ConfigAck)
    assert got != wire.Config(*values)  # type: ignore[comparison-overlap]


# --- streaming decoder ------------------------------------------------------------------------------------


@settings(max_examples=300)
@given(st.lists(st.binary(max_size=120), max_size=12))
def test_decoder_never_raises(chunks: list[bytes]) -> None:
    dec = wire.FrameDecoder()
    for chunk in chunks:
        for decoded in dec.feed(chunk):
            assert isinstance(decoded.frame, wire.FRAME_CLASSES)
    assert all(v >= 0 for v in dec.counters().values())


@settings(max_examples=200)
@given(
    st.lists(st.tuples(any_frame, seqs, st.binary(max_size=90)), min_size=1, max_size=8),
    st.integers(1, 40),
)
def test_valid_frames_survive_garbage_between_them(items: list[tuple[wire.Frame, int, bytes]], chunk_len: int) -> None:
    # Garbage ends at a 0x00 (the next frame's leading delimiter), after which the receiver must resync.
    stream = b"".join(garbage + b"\x00" + wire.encode(frame, seq) for frame, seq, garbage in items)
    dec = wire.FrameDecoder()
    got: list[wire.DecodedFrame] = []
    for i in range(0, len(stream), chunk_len):
        got += dec.feed(stream[i : i + chunk_len])
    expected = [wire.DecodedFrame(frame, seq) for frame, seq, _ in items]
    # Every sent frame arrives, in order; random garbage may (at ~2^-16 odds) add a frame of its own.
    it = iter(got)
    assert all(any(g == e for g in it) for e in expected)


@settings(max_examples=100)
@given(st.lists(st.tuples(any_frame, seqs), min_size=1, max_size=10))
def test_byte_at_a_time_equals_all_at_once(items: list[tuple[wire.Frame, int]]) -> None:
    stream = b"".join(wire.encode(f, s) for f, s in items)
    one, two = wire.FrameDecoder(), wire.FrameDecoder()
    whole = one.feed(stream)
    split = [d for i in range(len(stream)) for d in two.feed(stream[i : i + 1])]
    assert whole == split == [wire.DecodedFrame(f, s) for f, s in items]


def _good() -> bytes:
    return wire.encode(wire.Encoders(1000, 5, -5, 1), 0)


def _flip_crc() -> bytes:
    body = bytearray(cobs_decode(_good()[:-1]))
    body[5] ^= 0x01
    return cobs_encode(bytes(body)) + b"\x00"


_BAD_FRAMES = {
    wire.ErrorKind.COBS: (bytes.fromhex("05112233") + b"\x00", wire.CobsError),
    wire.ErrorKind.SHORT: (cobs_encode(b"\x22\x01\x02") + b"\x00", wire.ShortFrameError),
    wire.ErrorKind.CRC: (_flip_crc(), wire.CrcError),
    wire.ErrorKind.VERSION: (raw_body((2 << 5) | 0x02, 0, bytes(13)), wire.VersionError),
    wire.ErrorKind.TYPE: (raw_body((1 << 5) | 0x1F, 0, b""), wire.UnknownTypeError),
    wire.ErrorKind.LENGTH: (raw_body((1 << 5) | 0x02, 0, bytes(12)), wire.LengthError),
    wire.ErrorKind.OVERFLOW: (b"\x01" * 65 + b"\x00", wire.FrameOverflowError),
}


@pytest.mark.parametrize("kind", list(wire.ErrorKind), ids=str)
def test_each_rejection_is_counted(kind: wire.ErrorKind) -> None:
    bad, error = _BAD_FRAMES[kind]
    with pytest.raises(error) as info:
        wire.decode_frame(bad)
    assert info.value.kind is kind
    dec = wire.FrameDecoder()
    # The bad frame is dropped, the good frames either side of it still arrive.
    got = dec.feed(_good() + bad + _good())
    assert len(got) == 2
    assert dec.errors == {k: int(k is kind) for k in wire.ErrorKind}
    assert dec.counters()[f"err_{kind.value}"] == 1


def test_overflow_across_feeds_counted_once_then_resyncs() -> None:
    dec = wire.FrameDecoder()
    for _ in range(10):
        assert dec.feed(b"\x05" * 40) == []  # 400 bytes without a delimiter
    assert dec.errors[wire.ErrorKind.OVERFLOW] == 1
    assert dec.feed(b"\x00" + _good()) == [wire.DecodedFrame(wire.Encoders(1000, 5, -5, 1), 0)]
    assert sum(dec.errors.values()) == 1


def test_frame_of_exactly_max_length_is_not_an_overflow() -> None:
    dec = wire.FrameDecoder()
    dec.feed(b"\x01" * 64 + b"\x00")
    assert dec.errors[wire.ErrorKind.OVERFLOW] == 0
    assert dec.errors[wire.ErrorKind.CRC] == 1  # 64 code bytes decode to 63 zeros: valid COBS, bad CRC


def test_empty_frames_are_ignored() -> None:
    dec = wire.FrameDecoder()
    assert len(dec.feed(b"\x00\x00" + _good() + b"\x00")) == 1
    assert sum(dec.errors.values()) == 0


def test_accept_filter_counts_wrong_direction_as_type_error() -> None:
    dec = wire.FrameDecoder(accept=wire.DEVICE_TO_HOST)
    assert dec.feed(wire.encode(wire.Motor(0, 0), 0) + _good()) == [wire.DecodedFrame(wire.Encoders(1000, 5, -5, 1), 0)]
    assert dec.errors[wire.ErrorKind.TYPE] == 1


def test_seq_gaps_count_lost_frames() -> None:
    dec = wire.FrameDecoder()
    hb = wire.Heartbeat()
    for seq in (250, 251, 252, 255, 0, 1, 3):  # lost 253, 254 then 2; 255 -> 0 wraps without a gap
        dec.feed(wire.encode(hb, seq))
    assert (dec.frames_ok, dec.seq_gaps, dec.lost_frames) == (7, 2, 3)
    # A HELLO follows a device reset: its seq restarts, which is not a loss.
    dec.feed(wire.encode(wire.Hello(1, 0, 1, 0, 123, wire.RESET_EXTERNAL), 0))
    dec.feed(wire.encode(hb, 1))
    assert (dec.seq_gaps, dec.lost_frames) == (2, 3)
    dec.reset_seq()
    dec.feed(wire.encode(hb, 77))
    assert (dec.seq_gaps, dec.lost_frames) == (2, 3)


def test_corrupted_frame_counts_as_crc_error_and_lost_frame() -> None:
    dec = wire.FrameDecoder()
    frames = [wire.encode(wire.Encoders(i, i, -i, 0), i) for i in range(5)]
    frames[2] = frames[2][:-2] + bytes([frames[2][-2] ^ 0x10]) + frames[2][-1:]  # a CRC byte, not a code byte
    got = dec.feed(b"".join(frames))
    assert [d.seq for d in got] == [0, 1, 3, 4]
    assert dec.errors[wire.ErrorKind.CRC] == 1
    assert (dec.seq_gaps, dec.lost_frames) == (1, 1)


# --- config and motor helpers -----------------------------------------------------------------------------


def test_default_config_matches_the_spec() -> None:
    assert wire.DEFAULT_CONFIG == wire.Config(0, 180, 1, 100, 50, 250)
    assert wire.clamp_config(wire.DEFAULT_CONFIG) == wire.DEFAULT_CONFIG


def test_clamp_config() -> None:
    assert wire.clamp_config(wire.Config(200, 250, 0, 5, 0, 10)) == wire.Config(180, 180, 1, 30, 1, 50)
    assert wire.clamp_config(wire.Config(0, 0, 90, 5000, 255, 60000)) == wire.Config(0, 0, 45, 1000, 100, 2000)
    assert wire.clamp_config(wire.Config(120, 60, 2, 40, 10, 300)) == wire.Config(60, 120, 2, 40, 10, 300)


@given(
    st.builds(
        wire.Config,
        *(st.integers(0, 255) for _ in range(3)),
        st.integers(0, 65535),
        st.integers(0, 255),
        st.integers(0, 65535),
    )
)
def test_clamped_config_is_within_limits(config: wire.Config) -> None:
    out = wire.clamp_config(config)
    for name, lim in wire.CONFIG_LIMITS.items():
        assert lim.min <= getattr(out, name) <= lim.max
    assert out.sweep_min_deg <= out.sweep_max_deg
    assert wire.clamp_config(out) == out


@pytest.mark.parametrize(
    ("normalised", "permille", "pulse_us"),
    [
        (-1.0, -1000, 1000.0),
        (-0.5, -500, 1250.0),
        (0.0, 0, 1500.0),
        (0.0015, 2, 1501.0),
        (1.0, 1000, 2000.0),
        (1.7, 1000, 2000.0),
        (-3.0, -1000, 1000.0),
        (math.nan, 0, 1500.0),
    ],
)
def test_motor_conversions(normalised: float, permille: int, pulse_us: float) -> None:
    assert wire.normalised_to_permille(normalised) == permille
    assert wire.permille_to_pulse_us(permille) == pytest.approx(pulse_us, abs=1e-9)
    assert wire.pulse_us_to_permille(pulse_us) == permille


def test_pulse_clamps_out_of_range_commands() -> None:
    assert wire.permille_to_pulse_us(1500) == 2000.0
    assert wire.permille_to_pulse_us(-32768) == 1000.0
    assert wire.permille_to_pulse_us(-1) == 1499.5
    assert wire.Motor.from_normalised(0.25, -0.25) == wire.Motor(250, -250)
