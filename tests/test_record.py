"""Recording: JSON codec and schemas of every message, MCAP writer, rotation, recovery after kill -9."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
import types
import typing
from pathlib import Path
from typing import Any, Literal

import jsonschema
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Footer
from mcap.stream_reader import StreamReader

from roverd import topics
from roverd.bus import Bus
from roverd.config import parse
from roverd.messages import EncoderTicks, FusedState, ImuSample, SonarRange, SonarScan
from roverd.record import schema
from roverd.record.reader import ReadReport, log_files, read_log, read_metadata
from roverd.record.rosbag import BagOdometry
from roverd.record.writer import McapLogWriter, Recorder, WriterSettings, log_time_ns, numbered_path
from tests.helpers.mcap_check import check_with_mcap_library, strict_json

ROOT = Path(__file__).resolve().parent.parent
MESSAGE_TYPES = sorted({spec.msg_type for spec in topics.ALL} | {BagOdometry}, key=lambda tp: tp.__name__)


# --- strategies built from the dataclass annotations -------------------------------------------------------


def _strategy(tp: Any, finite: bool) -> st.SearchStrategy[Any]:
    if tp is float:
        return st.floats(allow_nan=not finite, allow_infinity=not finite)
    if tp is int:
        return st.integers(min_value=-(2**63), max_value=2**63 - 1)
    if tp is bool:
        return st.booleans()
    if tp is str:
        return st.text(max_size=12)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return st.sampled_from(args)
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*[st.none() if a is type(None) else _strategy(a, finite) for a in args])
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(_strategy(args[0], finite), max_size=5).map(tuple)
        return st.tuples(*[_strategy(a, finite) for a in args])
    raise TypeError(tp)


def messages(msg_type: type, finite: bool) -> st.SearchStrategy[Any]:
    """Every field drawn from its annotation (defaults included), floats finite or not."""
    hints = typing.get_type_hints(msg_type)
    fields = {f.name: _strategy(hints[f.name], finite) for f in dataclasses.fields(msg_type)}
    return st.builds(msg_type, **fields)


def same(a: Any, b: Any) -> bool:
    """Equality where NaN equals NaN and types must match (float stays float, tuple stays tuple)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if dataclasses.is_dataclass(a):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return bool(a == b)


def _validator(msg_type: type) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(schema.message_schema(msg_type))


# --- codec and schema ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("msg_type", MESSAGE_TYPES, ids=lambda tp: tp.__name__)
def test_schema_is_valid_json_schema_and_foxglove_compatible(msg_type: type) -> None:
    doc = schema.message_schema(msg_type)
    jsonschema.Draft202012Validator.check_schema(doc)
    assert doc["title"] == f"{msg_type.__module__}.{msg_type.__name__}"
    assert set(doc["properties"]) == {f.name for f in dataclasses.fields(msg_type)} | {schema.NONFINITE_KEY}

    # Foxglove's JSON Schema parser: every property has one type; arrays hold scalars or objects; no oneOf.
    def check(obj: dict[str, Any], where: str) -> None:
        assert obj["type"] == "object", where
        for name, prop in obj["properties"].items():
            assert "oneOf" not in prop, f"{where}.{name}"
            assert prop.get("type") in {"boolean", "string", "number", "integer", "object", "array"}, f"{where}.{name}"
            if prop["type"] == "object":
                check(prop, f"{where}.{name}")
            if prop["type"] == "array":
                item_type = prop["items"].get("type")
                assert item_type in {"boolean", "string", "number", "integer", "object"}, f"{where}.{name}[]"
                if item_type == "object":
                    check(prop["items"], f"{where}.{name}[]")

    check(doc, msg_type.__name__)


@pytest.mark.parametrize("msg_type", MESSAGE_TYPES, ids=lambda tp: tp.__name__)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_round_trip_finite_is_exact_and_valid(msg_type: type, data: st.DataObject) -> None:
    msg = data.draw(messages(msg_type, finite=True))
    encoded = schema.encode(msg)
    obj = strict_json(encoded)
    assert schema.NONFINITE_KEY not in obj
    _validator(msg_type).validate(obj)
    back: Any = schema.decode_as(msg_type, encoded)
    assert back == msg
    assert same(back, msg)


@pytest.mark.parametrize("msg_type", MESSAGE_TYPES, ids=lambda tp: tp.__name__)
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_round_trip_with_nan_and_inf_is_valid_json(msg_type: type, data: st.DataObject) -> None:
    msg = data.draw(messages(msg_type, finite=False))
    encoded = schema.encode(msg)
    obj = strict_json(encoded)  # JSON has no NaN/Infinity tokens: they must not appear
    _validator(msg_type).validate(obj)
    assert same(schema.decode_as(msg_type, encoded), msg)


def test_nonfinite_values_are_listed_by_pointer_and_left_out() -> None:
    scan = SonarScan(t=1.0, points=((0.1, math.inf, 2.0), (0.2, 1.5, 2.1)))
    obj = strict_json(schema.encode(scan))
    assert obj["points"][0] == {"_0": 0.1, "_2": 2.0}  # Foxglove plots a gap where the range was inf
    assert obj[schema.NONFINITE_KEY] == {"/points/0/_1": "Infinity"}
    imu = ImuSample(t=2.0, orientation_cov=(math.nan,) + (0.0,) * 8)
    obj = strict_json(schema.encode(imu))
    assert "orientation_xyzw" not in obj  # None is left out
    assert obj[schema.NONFINITE_KEY]["/orientation_cov"][0] == "NaN"
    assert obj[schema.NONFINITE_KEY]["/device_t_s"] == "NaN"
    fused = FusedState(3.0, "map", "gps", 1.0, 2.0, 0.0, 0.5, 0.1, 0.0, 0.0, ((1.0, 0.2), (0.2, 2.0)), 0.01)
    obj = strict_json(schema.encode(fused))
    assert obj["cov_xy"] == [1.0, 0.2, 0.2, 2.0]  # Mat2 flattened row-major
    assert schema.decode("fusion/global", schema.encode(fused)) == fused


def test_schema_rejects_a_message_that_lost_a_float() -> None:
    obj = strict_json(schema.encode(SonarRange(t=1.0, angle_deg=10, bearing_rad=0.17, range_m=1.2)))
    del obj["range_m"]
    with pytest.raises(jsonschema.ValidationError):
        _validator(SonarRange).validate(obj)
    with pytest.raises(ValueError, match="range_m"):
        schema.decode_as(SonarRange, json.dumps(obj))


def test_decode_takes_defaults_for_fields_missing_from_older_files() -> None:
    old = json.dumps({"t": 1.0, "device_ms": 5, "left_ticks": 1, "right_ticks": 2}).encode()
    assert schema.decode("arduino/encoders", old) == EncoderTicks(1.0, 5, 1, 2, ack_seq=0)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_decode_of_arbitrary_bytes_raises_only_value_error(data: bytes) -> None:
    for spec in topics.ALL:
        try:
            msg = schema.decode(spec.name, data)
        except ValueError:
            continue
        assert isinstance(msg, spec.msg_type)


def test_decode_checks_types_and_literals() -> None:
    good = strict_json(schema.encode(FusedState(1.0, "odom", "a", 0, 0, 0, 0, 0, 0, 0, ((1, 0), (0, 1)), 1)))
    for key, bad in [("frame", "world"), ("x_m", "1.0"), ("cov_xy", [1.0, 0.0, 0.0]), ("config", 3)]:
        with pytest.raises(ValueError):
            schema.decode_as(FusedState, json.dumps({**good, key: bad}))
    with pytest.raises(ValueError, match="unknown topic"):
        schema.decode("no/such", b"{}")


# --- writer, reader, rotation ---------------------------------------------------------------------------------


def _stream(n: int, t0: float = 100.0, rate_hz: float = 200.0) -> list[tuple[str, Any]]:
    """A mixed recording: encoders and IMU at rate_hz, sonar (inf ranges) and fused state at rate/10."""
    out: list[tuple[str, Any]] = []
    for i in range(n):
        t = t0 + i / rate_hz
        out.append(("arduino/encoders", EncoderTicks(t=t, device_ms=i, left_ticks=3 * i, right_ticks=-2 * i)))
        out.append(("phone/imu", ImuSample(t=t, angular_velocity_rps=(0.0, 0.0, 0.01 * i), linear_accel_mps2=None)))
        if i % 10 == 0:
            rng = math.inf if i % 20 == 0 else 1.5
            out.append(("sonar/range", SonarRange(t=t, angle_deg=i % 180, bearing_rad=0.1, range_m=rng)))
            cov = ((0.1, 0.0), (0.0, 0.1))
            out.append(
                ("fusion/local", FusedState(t, "odom", "wheel+imu", float(i), 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, cov, 0.01))
            )
    return out


def _write(path: Path, stream: list[tuple[str, Any]], settings: WriterSettings | None = None) -> McapLogWriter:
    w = McapLogWriter(path, settings, topics=topics.ALL, config_toml='[arduino]\nport = "/dev/arduino"\n')
    for topic, msg in stream:
        w.write(topic, msg)
    w.close()
    w.close()  # safe twice
    return w


def _check_with_mcap_library(path: Path) -> int:
    """Read with the mcap library alone; validate each message against the schema stored in the file."""
    return sum(check_with_mcap_library(path).values())


def test_written_file_is_read_by_mcap_library_and_validates(tmp_path: Path) -> None:
    stream = _stream(1000)
    path = tmp_path / "drive.mcap"
    w = _write(path, stream)
    assert w.paths == [path] and w.messages == len(stream)
    assert _check_with_mcap_library(path) == len(stream)
    with open(path, "rb") as fp:
        summary = make_reader(fp).get_summary()
    assert summary is not None
    assert {c.topic for c in summary.channels.values()} == {spec.name for spec in topics.ALL}
    assert len(summary.chunk_indexes) > 3  # small chunks, not one big one
    report = ReadReport()
    back = list(read_log(path, report=report))
    assert len(back) == len(stream) and report.recovered == [] and report.truncated == {}
    assert all(same(a[1], b[1]) and a[0] == b[0] for a, b in zip(back, stream, strict=True))
    assert report.duration_s == pytest.approx(999 / 200.0)


def test_a_batch_written_with_its_publication_readings_is_the_same_file(tmp_path: Path) -> None:
    # The headless recorder keeps messages with the clock's reading at publication and writes them in batches:
    # the writer must then close its chunks where it would have writing each one as it came.
    from roverd.clock import VirtualClock

    stream = _stream(1500)
    settings = WriterSettings(chunk_size_bytes=1 << 20, flush_interval_s=0.5)  # chunks close on the clock

    def record(path: Path, batched: bool) -> bytes:
        clock = VirtualClock(start_s=stream[0][1].t)
        w = McapLogWriter(path, settings, topics=topics.ALL, clock=clock, wall_clock=lambda: 1.8e9)
        kept = []
        for topic, msg in stream:
            clock.advance_to(msg.t)
            if batched:
                kept.append((topic, msg, clock.now()))
            else:
                w.write(topic, msg)
        clock.advance_to(clock.now() + 10.0)  # the batch is written long after
        for topic, msg, now in kept:
            w.write(topic, msg, now)
        w.close()
        return path.read_bytes()

    live, batched = record(tmp_path / "live.mcap", False), record(tmp_path / "batched.mcap", True)
    with open(tmp_path / "live.mcap", "rb") as fp:
        summary = make_reader(fp).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 10  # 7.5 s of messages, a chunk per 0.5 s
    assert batched == live


def test_metadata_holds_wall_clock_anchor_and_config(tmp_path: Path) -> None:
    before_wall, before_mono = time.time(), time.monotonic()
    _write(tmp_path / "a.mcap", _stream(10))
    meta = read_metadata(tmp_path / "a.mcap")
    assert float(meta["wall_time_unix_s"]) == pytest.approx(before_wall, abs=5.0)
    assert float(meta["monotonic_s"]) == pytest.approx(before_mono, abs=5.0)
    assert meta["config_toml"].startswith("[arduino]") and meta["roverd_version"]


def test_log_time_is_message_t_in_ns(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    _write(path, [("arduino/encoders", EncoderTicks(t=12.345678901, device_ms=1, left_ticks=0, right_ticks=0))])
    with open(path, "rb") as fp:
        [(_, _, message)] = list(make_reader(fp).iter_messages())
    assert message.log_time == 12_345_678_901
    assert log_time_ns(-1.0) == 0 and log_time_ns(math.nan) == 0


def test_rotation_by_size(tmp_path: Path) -> None:
    stream = _stream(4000)
    base = tmp_path / "big.mcap"
    w = _write(base, stream, WriterSettings(rotate_mb=0.04, chunk_size_bytes=8 * 1024))
    assert len(w.paths) >= 3
    assert w.paths[:2] == [numbered_path(base, 0), numbered_path(base, 1)]
    assert log_files(base) == w.paths
    for p in w.paths[:-1]:
        with open(p, "rb") as fp:
            footer = [r for r in StreamReader(fp).records if isinstance(r, Footer)][0]
        # The data section passes the limit by at most one chunk; then come the summary and index.
        assert 0.04e6 <= footer.summary_start < 0.04e6 + 8 * 1024 + 512
    assert sum(_check_with_mcap_library(p) for p in w.paths) == len(stream)
    back = list(read_log(base))
    assert len(back) == len(stream)
    ts = [m.t for _, m in back]
    assert ts == sorted(ts)


def test_rotation_by_time(tmp_path: Path) -> None:
    stream = _stream(2000, t0=50.0, rate_hz=200.0)  # 10 s of messages
    base = tmp_path / "timed.mcap"
    w = _write(base, stream, WriterSettings(rotate_s=2.0))
    assert len(w.paths) == 5
    for p in w.paths:
        ts = [m.t for _, m in read_log(p)]
        assert max(ts) - min(ts) < 2.0
        _check_with_mcap_library(p)
    assert len(list(read_log([str(p) for p in w.paths]))) == len(stream)


def test_truncated_file_gives_a_prefix_of_complete_messages(tmp_path: Path) -> None:
    stream = _stream(2000)
    full = tmp_path / "full.mcap"
    _write(full, stream, WriterSettings(chunk_size_bytes=4 * 1024))
    data = full.read_bytes()
    last = -1
    for frac in (0.05, 0.2, 0.37, 0.5, 0.81, 0.99):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        report = ReadReport()
        back = list(read_log(cut, report=report))
        assert report.recovered == [cut]
        assert len(back) >= last  # more file, never fewer messages
        last = len(back)
        expected = sorted(stream, key=lambda item: item[1].t)[: len(back)]
        assert all(same(a[1], b[1]) for a, b in zip(back, expected, strict=True))
    assert last > 0.9 * len(stream)


def test_unfinished_file_recovers_everything_flushed(tmp_path: Path) -> None:
    path = tmp_path / "open.mcap"
    w = McapLogWriter(path, topics=topics.ALL)
    stream = _stream(500)
    for topic, msg in stream:
        w.write(topic, msg)
    w.flush()
    snapshot = path.read_bytes()  # what a kill -9 now would leave: no summary, no footer
    w.close()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(snapshot)
    report = ReadReport()
    assert len(list(read_log(cut, report=report))) == len(stream)
    assert report.recovered == [cut] and report.metadata[0]["roverd_version"]


# --- recorder on the bus ---------------------------------------------------------------------------------------


async def test_recorder_start_stop_toggle_and_close(tmp_path: Path) -> None:
    bus = Bus()
    rec = Recorder(bus, topics.ALL, poll_s=0.01)
    task = asyncio.create_task(rec.run())
    enc = bus.get(topics.ARDUINO_ENCODERS)
    enc.publish(EncoderTicks(t=1.0, device_ms=0, left_ticks=0, right_ticks=0))  # not recording: not kept
    first = rec.start(tmp_path / "one.mcap")
    for i in range(50):
        enc.publish(EncoderTicks(t=2.0 + i * 0.02, device_ms=i, left_ticks=i, right_ticks=i))
        if i % 10 == 0:
            await asyncio.sleep(0.02)
    await asyncio.sleep(0.05)
    assert rec.status().recording and rec.status().messages > 0
    files = rec.stop()
    assert files == [first] and not rec.recording
    enc.publish(EncoderTicks(t=5.0, device_ms=99, left_ticks=0, right_ticks=0))  # between recordings
    rec.start(tmp_path / "two.mcap")
    enc.publish(EncoderTicks(t=6.0, device_ms=100, left_ticks=0, right_ticks=0))
    rec.close()
    rec.close()  # safe twice
    await asyncio.wait_for(task, 2.0)
    one = [m.device_ms for _, m in read_log(first)]
    two = [m.device_ms for _, m in read_log(tmp_path / "two.mcap")]
    assert one == list(range(50)) and two == [100]
    status = rec.status()
    assert status.dropped == 0 and status.encode_errors == 0 and status.error is None
    assert enc.subscriber_stats() == []  # unsubscribed


async def test_recorder_writes_a_burst_in_slices_without_blocking_the_loop(tmp_path: Path) -> None:
    bus = Bus()
    rec = Recorder(bus, [topics.ARDUINO_ENCODERS, topics.PHONE_IMU], poll_s=0.01, max_batch=500)
    rec.start(tmp_path / "burst.mcap")
    enc, imu = bus.get(topics.ARDUINO_ENCODERS), bus.get(topics.PHONE_IMU)
    for i in range(6000):  # a stalled loop's worth of messages queued before the recorder runs
        enc.publish(EncoderTicks(t=10.0 + i * 0.005, device_ms=i, left_ticks=i, right_ticks=i))
        imu.publish(ImuSample(t=10.0 + i * 0.005, angular_velocity_rps=(0.0, 0.0, 0.1)))
        if i % 500 == 0:
            await asyncio.sleep(0)  # the test itself must not hold the loop either
    task = asyncio.create_task(rec.run())
    for _ in range(200):
        await asyncio.sleep(0.01)
        if rec.status().messages == 12000:
            break
    rec.close()
    await asyncio.wait_for(task, 2.0)
    back = await asyncio.to_thread(lambda: list(read_log(tmp_path / "burst.mcap")))
    assert len(back) == 12000 and rec.status().dropped == 0
    ts = [m.t for _, m in back]
    assert ts == sorted(ts)


def test_a_slice_ends_at_its_time_budget_and_the_rest_is_written_next_in_order(tmp_path: Path) -> None:
    # a budget already spent: each slice writes one clock check's worth (31 messages) and keeps the rest
    bus = Bus()
    rec = Recorder(bus, [topics.ARDUINO_ENCODERS])
    rec.start(tmp_path / "slices.mcap")
    enc = bus.get(topics.ARDUINO_ENCODERS)
    for i in range(200):
        enc.publish(EncoderTicks(t=1.0 + i * 0.01, device_ms=i, left_ticks=i, right_ticks=i))
    slices = []
    while rec.status().messages < 200:
        slices.append(rec.pump(max_s=0.0))
    rec.close()
    assert slices[0] == 31 and sum(slices) == 200 and all(0 < n <= 31 for n in slices)
    back = [m.device_ms for _, m in read_log(tmp_path / "slices.mcap")]
    assert back == list(range(200))


async def test_recorder_stops_cleanly_when_the_disk_fails(tmp_path: Path) -> None:
    bus = Bus()
    rec = Recorder(bus, [topics.ARDUINO_ENCODERS])
    rec.start(tmp_path / "x.mcap")
    writer = rec._writer
    assert writer is not None

    def broken(topic: str, msg: object) -> None:
        raise OSError(28, "No space left on device")

    writer.write = broken  # type: ignore[method-assign]
    bus.get(topics.ARDUINO_ENCODERS).publish(EncoderTicks(t=1.0, device_ms=0, left_ticks=0, right_ticks=0))
    rec.pump()
    error = rec.status().error
    assert not rec.recording and error is not None and "No space" in error
    rec.close()


_FULL_DISK = r"""
import dataclasses, json, resource, signal, sys
from roverd import topics
from roverd.bus import Bus
from roverd.config import parse
from roverd.messages import EncoderTicks
from roverd.record.writer import Recorder, WriterSettings

signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # past the limit a write then fails with EFBIG, as on a full disk
bus = Bus()
rec = Recorder(bus, [topics.ARDUINO_ENCODERS], WriterSettings(chunk_size_bytes=4096, compression="none"))
rec.start(sys.argv[1])
soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), hard))
enc = bus.get(topics.ARDUINO_ENCODERS)
for i in range(20000):
    enc.publish(EncoderTicks(t=1.0 + i * 0.01, device_ms=i, left_ticks=i, right_ticks=-i))
    if i % 100 == 0:
        rec.pump()
    if not rec.recording:
        break
print(json.dumps(dataclasses.asdict(rec.status())))
"""


def test_after_the_disk_fills_the_status_reports_the_bytes_written(tmp_path: Path) -> None:
    path, limit = tmp_path / "full.mcap", 60_000
    proc = subprocess.run([sys.executable, "-c", _FULL_DISK, str(path), str(limit)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    status = json.loads(proc.stdout)
    assert not status["recording"] and status["error"] and "too large" in status["error"].lower()
    assert status["files"] == [str(path)]
    assert status["bytes"] == path.stat().st_size and status["bytes"] >= limit - 4096  # not 0
    back = list(read_log(path))  # what reached the disk is a recoverable recording
    assert 0 < len(back) <= status["messages"]


def test_reusing_a_name_never_truncates_the_earlier_recording(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    _write(path, _stream(50))
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        McapLogWriter(path, topics=topics.ALL)
    rec = Recorder(Bus(), [topics.ARDUINO_ENCODERS])
    with pytest.raises(FileExistsError):
        rec.start(path)
    assert path.read_bytes() == before and "exists" in (rec.status().error or "")
    # The daemon's default names (a timestamp) take a free variant instead.
    assert rec.start(path, unique=True) == tmp_path / "drive-1.mcap"
    rec.stop()
    assert rec.start(path, unique=True) == tmp_path / "drive-2.mcap"
    rec.close()
    assert path.read_bytes() == before and len(list(read_log(path))) == len(_stream(50))


def test_a_symlink_planted_in_the_recording_directory_is_never_followed(tmp_path: Path) -> None:
    outside, rec_dir = tmp_path / "outside", tmp_path / "recordings"
    outside.mkdir()
    rec_dir.mkdir()
    victim = outside / "victim"
    victim.write_bytes(b"precious")
    (rec_dir / "drive.mcap").symlink_to(victim)
    (rec_dir / "new.mcap").symlink_to(outside / "created")  # dangling: following it would create the file
    for name in ("drive.mcap", "new.mcap"):
        with pytest.raises(FileExistsError):
            McapLogWriter(rec_dir / name, topics=topics.ALL)
    # A link waiting for the next file of a rotated recording: the recording stops there.
    (rec_dir / "rot_0001.mcap").symlink_to(outside / "rotated")
    w = McapLogWriter(rec_dir / "rot.mcap", WriterSettings(rotate_mb=0.01, chunk_size_bytes=2048))
    def write_all() -> None:
        for topic, msg in _stream(2000):
            w.write(topic, msg)

    with pytest.raises(FileExistsError):
        write_all()
    w.close()
    assert victim.read_bytes() == b"precious"
    assert sorted(p.name for p in outside.iterdir()) == ["victim"]
    assert w.paths == [rec_dir / "rot_0000.mcap"] and read_log(w.paths[0])


async def test_the_api_refuses_a_used_name_with_409_and_never_reuses_a_default_one(tmp_path: Path) -> None:
    from tests.helpers.api_rig import make_rig

    token = "record-token"
    auth = {"Authorization": f"Bearer {token}"}
    existing = tmp_path / "drive1.mcap"
    existing.write_bytes(b"an earlier recording")
    cfg = parse({"api": {"token": token}, "record": {"directory": str(tmp_path)}})
    async for rig in make_rig(token, cfg):
        rig.runtime.recorder = Recorder(rig.bus, list(topics.ALL))
        c = rig.client
        resp = await c.post("/api/record", json={"recording": True, "name": "drive1.mcap"}, headers=auth)
        assert resp.status == 409 and (await resp.json())["error"] == "recording_exists"
        assert existing.read_bytes() == b"an earlier recording"
        first = await (await c.post("/api/record", json={"recording": True}, headers=auth)).json()
        second = await (await c.post("/api/record", json={"recording": True}, headers=auth)).json()
        await c.post("/api/record", json={"recording": False}, headers=auth)
        rig.runtime.recorder.close()
    assert first["path"] != second["path"]
    assert all(read_metadata(Path(doc["path"]))["roverd_version"] for doc in (first, second))


def test_run_with_record_naming_an_existing_file_exits_2_and_keeps_it(tmp_path: Path) -> None:
    existing = tmp_path / "drive.mcap"
    existing.write_bytes(b"an earlier recording")
    proc = subprocess.run([sys.executable, "-m", "roverd", "run", "--sim", "--port", "0", "--record", str(existing)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "exists" in proc.stderr and "Traceback" not in proc.stderr
    assert existing.read_bytes() == b"an earlier recording"


_KILLED_WRITER = r"""
import asyncio, sys, time
from roverd import topics
from roverd.bus import Bus
from roverd.config import parse
from roverd.messages import EncoderTicks, ImuSample
from roverd.record.writer import Recorder

async def main():
    bus = Bus()
    rec = Recorder(bus, topics.ALL)
    rec.start(sys.argv[1])
    enc, imu = bus.get(topics.ARDUINO_ENCODERS), bus.get(topics.PHONE_IMU)
    async with asyncio.TaskGroup() as tg:
        tg.create_task(rec.run())
        i = 0
        start = time.monotonic()
        while True:
            t = time.monotonic()
            enc.publish(EncoderTicks(t=t, device_ms=i, left_ticks=i, right_ticks=-i))
            imu.publish(ImuSample(t=t, angular_velocity_rps=(0.0, 0.0, 0.1)))
            if i == 0:
                print("ready", flush=True)
            i += 1
            await asyncio.sleep(max(0.0, start + i / 200.0 - time.monotonic()))

asyncio.run(main())
"""


def test_kill_9_while_recording_loses_at_most_about_a_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        time.sleep(2.5)
        kill_t = time.monotonic()  # CLOCK_MONOTONIC is shared by every process on the machine
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    report = ReadReport()
    back = list(read_log(path, report=report))
    assert report.recovered == [path]
    seqs = [m.device_ms for topic, m in back if topic == "arduino/encoders"]
    assert seqs == list(range(len(seqs)))  # every message up to the loss, none missing in between
    last_t = max(m.t for _, m in back)
    assert kill_t - last_t < 1.2  # lost at most about a second (flush 0.5 s + poll 0.1 s + slack)
    assert len(seqs) > 200  # it really recorded for a while
    imu = [m for topic, m in back if topic == "phone/imu"]
    assert abs(len(imu) - len(seqs)) <= 2
