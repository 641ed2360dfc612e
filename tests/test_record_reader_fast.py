"""The fast MCAP reader and the fast JSON decode give exactly what the mcap library and the general codec give."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import struct
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from roverd import topics
from roverd.messages import (
    ArduinoStatus,
    EncoderTicks,
    FusedState,
    GpsFix,
    ImuSample,
    SimTruth,
    SonarRange,
    SonarScan,
)
from roverd.record import reader, schema
from roverd.record.fast_scan import FastFileScan, fast_chunk_start_times
from roverd.record.reader import ReadReport, read_log, read_raw
from roverd.record.rosbag import BAG_ODOM, BagOdometry
from roverd.record.scan import MCAP_MAGIC, chunk_start_times
from roverd.record.writer import McapLogWriter, WriterSettings

MESSAGE_TYPES = sorted({spec.msg_type for spec in topics.ALL} | {BagOdometry}, key=lambda tp: tp.__name__)
RAW = ("arduino/encoders", "phone/imu", "phone/gps", "sim/truth", "bag/odom", "arduino/status")
_DIAG3 = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.02)


@pytest.fixture(autouse=True)
def _quiet_reader() -> Iterator[None]:
    logger = logging.getLogger("roverd.record.reader")
    level = logger.level
    logger.setLevel(logging.ERROR)  # recovery warnings on every cut file are expected here
    yield
    logger.setLevel(level)


def read_both(path: Any, wanted: Any = None) -> tuple[tuple[str, ReadReport], tuple[str, ReadReport]]:
    """(messages as repr, report) of the fast reader and of the reference; repr tells -0.0, NaN, 1 from 1.0."""
    fast_rep, ref_rep = ReadReport(), ReadReport()
    fast = repr(list(read_log(path, wanted, report=fast_rep, types={BAG_ODOM.name: BagOdometry})))
    ref = repr(list(read_log(path, wanted, report=ref_rep, types={BAG_ODOM.name: BagOdometry}, fast=False)))
    return (fast, fast_rep), (ref, ref_rep)


def assert_same_read(path: Any, wanted: Any = None) -> tuple[str, ReadReport]:
    fast, ref = read_both(path, wanted)
    assert fast[1] == ref[1]
    assert fast[0] == ref[0]
    return fast


def drive(n: int) -> Iterator[tuple[str, Any]]:
    """A replay-like mix with every awkward value: NaN/inf, None Optionals, nested tuples, Literals."""
    for i in range(n):
        t = 10.0 + i / 200.0
        yield "arduino/encoders", EncoderTicks(t=t, device_ms=5 * i, left_ticks=7 * i, right_ticks=-3 * i)
        yield (
            "phone/imu",
            ImuSample(
                t=t + 1e-4,
                orientation_xyzw=(0.0, 0.0, math.sin(i * 1e-3), math.cos(i * 1e-3)) if i % 7 else None,
                orientation_cov=_DIAG3 if i % 11 else (math.nan,) * 9,
                angular_velocity_rps=(0.001, -0.002, 0.2 * i),
                angular_velocity_cov=_DIAG3,
                linear_accel_mps2=(0.1, -0.0, 9.81),
                linear_accel_cov=_DIAG3,
                device_t_s=t - 0.01 if i % 5 else math.nan,
            ),
        )
        if i % 10 == 0:
            yield (
                "sim/truth",
                SimTruth(
                    t,
                    0.01 * i,
                    -0.02 * i,
                    0.3,
                    0.5,
                    0.1,
                    27.3 if i % 20 else None,
                    -82.5,
                    8.4,
                    (("collisions", float(i)), ("blocked", math.inf if i % 30 == 0 else 0.0)),
                ),
            )
            yield "sonar/range", SonarRange(t, i % 180, 0.3, math.inf if i % 20 == 0 else 1.2)
            yield "sonar/scan", SonarScan(t, ((0.1, 1.0, 0.2), (0.2, math.inf, 0.3)))
            yield (
                "fusion/local",
                FusedState(
                    t, "odom", "ekf", 0.01 * i, 0.0, 0.0, 0.1, 0.5, 0.0, 0.2, ((0.02, 0.001), (0.001, 0.03)), 0.01
                ),
            )
            yield (
                "bag/odom",
                BagOdometry(
                    t,
                    "odom",
                    "base_link",
                    (1.0, 2.0, 0.0),
                    (0.0, 0.0, 0.0, 1.0),
                    (0.1,) * 36,
                    (0.5, 0.0, 0.0),
                    (0.0, 0.0, 0.1),
                    (0.2,) * 36,
                ),
            )
        if i % 50 == 0:
            yield "phone/gps", GpsFix(t, 27.38 + i * 1e-7, -82.55, -24.4, 3.4, _DIAG3, utc_s=1.49e9 + i)
            yield "arduino/status", ArduinoStatus(t, "status", True, firmware_version="1.2 \u00e9")


def write_log(path: Path, n: int = 400, **settings_kw: Any) -> Path:
    settings = WriterSettings(chunk_size_bytes=4096, **settings_kw)
    with McapLogWriter(path, settings, topics=topics.ALL) as writer:
        for topic, msg in drive(n):
            writer.write(topic, msg)
    return path


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(tmp_path_factory.mktemp("fast") / "drive.mcap")


# --- reading ------------------------------------------------------------------------------------------------


def test_a_roverd_file_reads_the_same_all_topics_and_raw_topics(written: Path) -> None:
    messages, report = assert_same_read(written)
    assert report.messages == 400 * 2 + 40 * 5 + 8 * 2 and not report.truncated and not report.recovered
    assert report.metadata and report.metadata[0]["file_index"] == "0"
    _, raw_report = assert_same_read(written, RAW)
    assert raw_report.messages == 400 * 2 + 40 * 2 + 8 * 2
    assert "nan" in messages and "inf" in messages  # the awkward values did go through


def test_read_raw_is_unchanged(written: Path) -> None:
    fast = list(read_raw(written, ReadReport()))
    ref = list(read_raw(written, ReadReport(), fast=False))
    assert fast == ref and len(fast) == 1016


def test_the_fast_parser_reads_a_whole_file_itself_and_leaves_only_the_footer(written: Path) -> None:
    # Equality with the reference would hold trivially if the fast parser handed everything over: it must not.
    with open(written, "rb") as fp:
        starts = fast_chunk_start_times(fp)
        assert starts == chunk_start_times(fp) and starts and len(starts) > 1
        scan = FastFileScan(fp, written, ReadReport(), starts, None)
        parsed = scan.fast()
        batches: list[Any] = []
        while True:
            try:
                batches.append(next(parsed))
            except StopIteration as stop:
                resume = stop.value
                break
    footer_offset = written.stat().st_size - 8 - (9 + 20)  # the closing magic, the footer record
    assert resume == footer_offset
    assert sum(len(b) for b in batches) + len(scan.pending) == 1016


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_lz4_and_uncompressed_files_read_the_same(tmp_path: Path, compression: Any) -> None:
    path = write_log(tmp_path / f"{compression}.mcap", 150, compression=compression)
    _, report = assert_same_read(path, RAW)
    assert report.messages == 150 * 2 + 15 * 2 + 3 * 2


def _mcap_library_file(path: Path, chunked: bool, compression: CompressionType = CompressionType.ZSTD) -> Path:
    """A file written by the mcap Writer directly: unchunked, or with messages on an unknown channel and encoding."""
    with open(path, "wb") as fp:
        w = Writer(fp, use_chunking=chunked, compression=compression, chunk_size=2000)
        w.start()
        c = schema.codec(EncoderTicks)
        sid = w.register_schema(c.name, "jsonschema", c.schema_bytes)
        enc = w.register_channel("arduino/encoders", "json", sid)
        odd = w.register_channel("phone/imu", "cbor", sid)  # an encoding read_log skips
        nameless = w.register_channel("x/unknown", "json", 0)
        for i in range(300):
            t = 1.0 + (i % 37) * 0.01 + i * 0.001  # not monotonic: the sort must agree too
            data = schema.encode(EncoderTicks(t, i, i, -i))
            w.add_message(enc, log_time=round(t * 1e9), data=data, publish_time=0, sequence=i)
            if i % 3 == 0:
                w.add_message(odd, log_time=round(t * 1e9), data=data, publish_time=0)
                w.add_message(nameless, log_time=round(t * 1e9) + 1, data=b"{}", publish_time=0)
            if i % 50 == 0:
                w.add_message(enc, log_time=round(t * 1e9), data=b'{"t":"bad"}', publish_time=0)
        w.finish()  # type: ignore[no-untyped-call]
    return path


@pytest.mark.parametrize("chunked", [True, False])
def test_mcap_writer_files_chunked_or_not_read_the_same(tmp_path: Path, chunked: bool) -> None:
    path = _mcap_library_file(tmp_path / "lib.mcap", chunked)
    _, report = assert_same_read(path)
    assert report.messages == 300 and report.skipped == {"phone/imu": 100, "x/unknown": 100, "arduino/encoders": 6}
    assert_same_read(path, ["arduino/encoders", "x/unknown"])


def _cut_points(size: int) -> list[int]:
    step = max(1, size // 97)
    return sorted({*range(0, size, step), *range(max(0, size - 300), size), 1, 7, 8, 9, 30, 100})


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of every top-level record from the leading magic to the footer."""
    out, off = [], 8
    while off + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, off)
        out.append((opcode, off, off + 9 + length))
        off += 9 + length
    return out


def _record_cuts(data: bytes) -> list[int]:
    """Offsets that end a file at every kind of place in every kind of record.

    Each record kind (header, schema, channel, chunk, message index, metadata, data end, the summary's chunk
    indexes, statistics, metadata index, summary offsets, footer) is cut at its first and last instance (for
    schemas and channels: one in the data section, one in the summary): at its start (a clean boundary), inside
    the opcode+length head, right after it, mid-content and one byte short. The magic at both ends is cut
    inside and at its edge.
    """
    records = _records(data)
    cuts = {0, 1, 7, 8, len(data) - 8, len(data) - 4, len(data) - 1}
    for opcode in {op for op, _, _ in records}:
        kind = [(start, end) for op, start, end in records if op == opcode]
        for start, end in {kind[0], kind[-1]}:
            cuts |= {start, start + 1, start + 9, (start + 9 + end) // 2, end - 1}
    return sorted(c for c in cuts if 0 <= c < len(data))


def test_truncated_at_many_offsets_reads_the_same(written: Path, tmp_path: Path) -> None:
    data = written.read_bytes()
    records = _records(data)
    assert {op for op, _, _ in records} == {0x01, 0x02, 0x03, 0x04, 0x06, 0x07, 0x08, 0x0B, 0x0C, 0x0D, 0x0E, 0x0F}
    assert records[-1][0] == 0x02 and records[-1][2] == len(data) - 8  # the walk reached the footer
    cut = tmp_path / "cut.mcap"
    truncated = []
    cuts = _record_cuts(data)
    for n in cuts:
        cut.write_bytes(data[:n])
        _, report = assert_same_read(cut, RAW)
        truncated.append(bool(report.truncated))
    assert sum(truncated) > 0.9 * len(cuts)  # nearly every cut ends in damage, which both readers report alike


def test_truncated_unchunked_file_reads_the_same(tmp_path: Path) -> None:
    data = _mcap_library_file(tmp_path / "lib.mcap", chunked=False).read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in _cut_points(len(data))[::3]:
        cut.write_bytes(data[:n])
        assert_same_read(cut)


def test_rotated_series_reads_the_same(tmp_path: Path) -> None:
    base = tmp_path / "series.mcap"
    write_log(base, 600, rotate_s=0.7)
    assert len(reader.log_files(base)) >= 3
    _, report = assert_same_read(base, RAW)
    assert report.messages == 600 * 2 + 60 * 2 + 12 * 2
    files = reader.log_files(base)
    files[-1].write_bytes(files[-1].read_bytes()[:-5000])  # the last file's writer was killed
    _, report = assert_same_read(base, RAW)
    assert report.recovered == [files[-1]]


def _chunk_offsets(data: bytes) -> list[int]:
    """Start offsets of the top-level Chunk records (walking records from the magic)."""
    out, off = [], 8
    while off + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, off)
        if opcode == 0x06:
            out.append(off)
        if opcode == 0x02:
            break
        off += 9 + length
    return out


def test_unknown_compression_and_crc_mismatch_read_as_the_library_reads_them(written: Path, tmp_path: Path) -> None:
    data = bytearray(written.read_bytes())
    chunks = _chunk_offsets(bytes(data))
    assert len(chunks) > 10
    bad = tmp_path / "bad.mcap"
    crc = bytearray(data)
    crc[chunks[3] + 9 + 24] ^= 0xFF  # the uncompressed CRC (the library does not check it: neither may we)
    bad.write_bytes(crc)
    _, report = assert_same_read(bad, RAW)
    assert report.messages == 896 and not report.truncated
    unknown = bytearray(data)
    at = chunks[5] + 9 + 32
    assert unknown[at : at + 4] == b"zstd"
    unknown[at : at + 4] = b"zstx"  # the library then takes the compressed bytes as records
    bad.write_bytes(unknown)
    assert_same_read(bad, RAW)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_any_corrupted_byte_reads_the_same(written: Path, tmp_path: Path, data: st.DataObject) -> None:
    raw = bytearray(written.read_bytes())
    for _ in range(data.draw(st.integers(1, 3))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(raw)
    assert_same_read(path, data.draw(st.sampled_from([None, RAW])))


def test_uncompressed_corruption_inside_chunks_reads_the_same(tmp_path: Path) -> None:
    """Uncompressed chunks expose their inner records to damage: lengths, channel ids, opcodes."""
    path = write_log(tmp_path / "plain.mcap", 60, compression="none")
    raw = path.read_bytes()
    start = _chunk_offsets(raw)[1] + 9 + 32 + 8  # past the chunk head: the first inner records
    bad = tmp_path / "bad.mcap"
    for delta in range(0, 400, 3):
        for value in (0x00, 0x05, 0xFF):
            b = bytearray(raw)
            b[start + delta] = value
            bad.write_bytes(b)
            assert_same_read(bad, RAW)


# --- decoding -----------------------------------------------------------------------------------------------


def _strategy(tp: Any) -> st.SearchStrategy[Any]:
    if tp is float:
        return st.floats() | st.sampled_from([0.0, -0.0, 1e300, 5e-324])
    if tp is int:
        return st.integers(min_value=-(2**70), max_value=2**70)
    if tp is bool:
        return st.booleans()
    if tp is str:
        return st.text(max_size=6)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return st.sampled_from(args)
    if origin in (typing.Union, __import__("types").UnionType):
        return st.one_of(*[st.none() if a is type(None) else _strategy(a) for a in args])
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(_strategy(args[0]), max_size=4).map(tuple)
        return st.tuples(*[_strategy(a) for a in args])
    raise TypeError(tp)


def _messages(msg_type: type) -> st.SearchStrategy[Any]:
    hints = typing.get_type_hints(msg_type)
    return st.builds(msg_type, **{f.name: _strategy(hints[f.name]) for f in dataclasses.fields(msg_type)})


def outcome(msg_type: type, data: bytes, general: bool) -> str:
    c = schema.codec(msg_type)
    try:
        return repr(c.decode_general(data) if general else c.decode(data))
    except ValueError:
        return "ValueError"


_JUNK = [
    "null",
    "1",
    "-0",
    "1.0",
    "1e400",
    "true",
    '"x"',
    "[]",
    "{}",
    '"\\u005fnonfinite"',
    '"\u00e9"',
    "NaN",
    '{"/t":"NaN"}',
    "[1,2,3]",
    "99999999999999999999999",
    ",",
    ":",
    '"_0"',
    '"_nonfinite"',
]


@pytest.mark.parametrize("msg_type", MESSAGE_TYPES, ids=lambda tp: tp.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_fast_decode_equals_the_general_path(msg_type: type, data: st.DataObject) -> None:
    encoded = schema.encode(data.draw(_messages(msg_type)))
    assert outcome(msg_type, encoded, False) == outcome(msg_type, encoded, True) != "ValueError"
    # Mutations: a value or key replaced, or a fragment spliced in, anywhere.
    text = encoded.decode()
    at = data.draw(st.integers(0, len(text)))
    end = data.draw(st.integers(at, min(len(text), at + 12)))
    junk = data.draw(st.sampled_from(_JUNK) | st.text(alphabet='{}[]",:0123456789.e-_tnul', max_size=6))
    mutated = (text[:at] + junk + text[end:]).encode()
    assert outcome(msg_type, mutated, False) == outcome(msg_type, mutated, True)


@pytest.mark.parametrize(
    ("msg_type", "text"),
    [
        (ImuSample, '{"t":1.0,"orientation_xyzw":null}'),  # msgspec would take null for the Optional
        (ImuSample, '{"t":1.0,"\\u005fnonfinite":{"/orientation_xyzw":[1.0,2.0,3.0,"NaN"]}}'),  # escaped key
        (ImuSample, '{"t":1.0,"_nonfinite":{"/device_t_s":"-Infinity"}}'),
        (EncoderTicks, '{"t":1.0,"device_ms":1,"left_ticks":2,"right_ticks":3,"zz":"\xff"}'),  # bad UTF-8
        (EncoderTicks, '{"t":-0,"device_ms":1,"left_ticks":2,"right_ticks":3}'),
        (EncoderTicks, '{"t":1e400,"device_ms":1,"left_ticks":2,"right_ticks":3}'),
        (EncoderTicks, '{"t":1.0,"device_ms":1.0,"left_ticks":2,"right_ticks":3}'),
        (EncoderTicks, '{"t":"x","t":2.0,"device_ms":1,"left_ticks":2,"right_ticks":3}'),  # last key wins
        (EncoderTicks, '{"t":1.0,"device_ms":1,"left_ticks":2,"right_ticks":3,"z":' + "[" * 3000 + "]" * 3000 + "}"),
        (SimTruth, '{"t":1.0,"x_m":0.0,"y_m":0.0,"yaw_rad":0.0,"extra":[{"_0":"a","_1":1}],"lat_deg":null}'),
        (SimTruth, '{"t":1.0,"x_m":0.0,"y_m":0.0,"yaw_rad":0.0,"extra":[{"_0":"a"}]}'),
        (SonarScan, '{"t":1.0,"points":[{"_0":1.0,"_2":2.0}]}'),  # _1 gone without _nonfinite
        (
            FusedState,
            '{"t":1,"frame":"map","config":"c","x_m":0,"y_m":0,"z_m":0,"yaw_rad":0,"vx_mps":0,'
            '"vy_mps":0,"vyaw_rps":0,"cov_xy":[1,2,3,4],"var_yaw":0}',
        ),
        (ArduinoStatus, '{"t":1.0,"event":"nope","connected":true}'),
        (SonarRange, '{"t":1.0,"angle_deg":true,"bearing_rad":0.1,"range_m":1.0}'),
    ],
)
def test_fast_decode_edge_cases_equal_the_general_path(msg_type: type, text: str) -> None:
    data = text.encode("utf-8", "surrogateescape") if "\xff" not in text else text.encode("latin-1")
    assert outcome(msg_type, data, False) == outcome(msg_type, data, True)


def test_fast_decode_is_taken_for_the_replayed_types() -> None:
    for tp in (EncoderTicks, ImuSample, GpsFix, SimTruth, ArduinoStatus, BagOdometry):
        assert schema.codec(tp)._fast, tp
    imu = schema.encode(ImuSample(t=1.0, angular_velocity_rps=(0.1, 0.2, 0.3)))
    assert schema.codec(ImuSample).decode(imu) == ImuSample(t=1.0, angular_velocity_rps=(0.1, 0.2, 0.3))
    assert json.loads(imu)["t"] == 1.0


def test_the_readers_magic_is_the_mcap_librarys() -> None:
    assert MCAP_MAGIC == MCAP0_MAGIC
