"""`roverd replay` on real data: robot_localization's Jackal bag, through the CLI contract."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import random
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from roverd import topics
from roverd.config import Config, load
from roverd.messages import EncoderTicks
from roverd.record import rosbag
from roverd.record.writer import McapLogWriter, WriterSettings
from roverd.replay import replay
from tests.daemon import ROOT

BAG = ROOT.parent / "shared" / "data" / "rosbag" / "jackal-odom-imu-61s.bag"
JACKAL = ROOT / "etc" / "jackal-bag.toml"


@pytest.fixture(scope="module")
def jackal_json(tmp_path_factory: pytest.TempPathFactory) -> dict:  # type: ignore[type-arg]
    out = tmp_path_factory.mktemp("replay") / "jackal.json"
    proc = subprocess.run([sys.executable, "-m", "roverd", "replay", str(BAG), "--config", str(JACKAL),
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "odom+imu" in proc.stdout and "loop x" in proc.stdout  # the Table 6.1-like table
    return json.loads(out.read_text())


def test_jackal_json_follows_the_contract(jackal_json: dict) -> None:  # type: ignore[type-arg]
    assert jackal_json["log"].endswith("jackal-odom-imu-61s.bag")
    assert jackal_json["duration_s"] == pytest.approx(61.2, abs=0.1)
    for name in ("odom", "odom+imu", "odom+imu 2d"):
        entry = jackal_json["fusion"][name]
        assert set(entry["final"]) >= {"x", "y", "z", "yaw"}
        assert len(entry["final_cov_xy"]) == 2 and all(len(r) == 2 for r in entry["final_cov_xy"])
        assert entry["path_length_m"] > 0 and entry["loop_closure_m"] >= 0
        # robot_localization's names for the sensors; the bag's 3,060 odometry messages, one twist each
        assert entry["sensors"]["odom0"] == {"fused": 3060, "rejected": 0}
    for name in ("odom+imu", "odom+imu 2d"):
        imu = jackal_json["fusion"][name]["sensors"]["imu0"]
        assert set(imu) == {"fused", "rejected"} and imu["fused"] + imu["rejected"] >= 3000


# robot_localization's published answer for this bag (test/test_ekf_localization_node_bag2.test): the last
# /odometry/filtered position, compared by 3D distance (its tolerance: 0.1383 m).
RL_FINAL_XYZ = (1.0206, 3.4292, 0.7419)
# Its node parameters for the bag (the same file), as etc/jackal-bag.toml's "odom+imu" must express them.
RL_PROCESS_NOISE = [0.03, 0.03, 0.4, 0.03, 0.03, 0.06, 0.025, 0.025, 0.05, 0.002, 0.002, 0.004, 0.01, 0.01, 0.01]


def _rl_distance(final: dict) -> float:  # type: ignore[type-arg]
    return math.dist((final["x"], final["y"], final["z"]), RL_FINAL_XYZ)


def test_jackal_config_is_robot_localizations_test() -> None:
    cfg = load(JACKAL, env={}).fusion.configs["odom+imu"]
    assert (cfg.frequency_hz, cfg.sensor_timeout_s, cfg.two_d_mode, cfg.world_frame) == (50.0, 0.1, False, "odom")
    assert cfg.process_noise_covariance == RL_PROCESS_NOISE
    assert cfg.initial_estimate_covariance == [1e-9] * 15
    # r_l's defaults for what the test file leaves unset
    assert not (cfg.smooth_lagged_data or cfg.predict_to_current_time or cfg.dynamic_process_noise_covariance)
    assert not cfg.stop_when_wheels_silent
    odom, imu = cfg.sensors["odom0"], cfg.sensors["imu0"]
    assert [i for i, on in enumerate(odom.config) if on] == [6, 7, 8, 11]  # vx vy vz vyaw
    assert [i for i, on in enumerate(imu.config) if on] == [3, 4, 5, 9, 10, 11, 12, 13, 14]
    assert imu.remove_gravitational_acceleration
    for s in (odom, imu):
        assert not (s.differential or s.relative)
        assert s.pose_rejection_threshold is s.twist_rejection_threshold is None
        assert s.linear_acceleration_rejection_threshold is None


def test_jackal_3d_ends_where_robot_localization_does(jackal_json: dict) -> None:  # type: ignore[type-arg]
    # robot_localization's own test passes within 0.1383 m; ours is held to half of that.
    full = jackal_json["fusion"]["odom+imu"]
    assert _rl_distance(full["final"]) < 0.07
    # the robot climbed 0.74 m: the 3D state follows it
    assert full["final"]["z"] == pytest.approx(RL_FINAL_XYZ[2], abs=0.07)


def test_jackal_3d_compiled_equals_the_numpy_filter() -> None:
    # replay's compiled 15-state filter against the numpy reference on the whole bag: the same answer
    cfg = load(JACKAL, env={})
    fast = replay(str(BAG), cfg, ["odom+imu"], jobs=1).tracks["odom+imu"]
    ref = replay(str(BAG), cfg, ["odom+imu"], jobs=1, compiled=False).tracks["odom+imu"]
    assert len(fast.states) == len(ref.states) > 3000
    a, b = fast.final, ref.final
    assert math.dist((a.x_m, a.y_m, a.z_m), (b.x_m, b.y_m, b.z_m)) < 1e-6
    assert a.yaw_rad == pytest.approx(b.yaw_rad, abs=1e-9)


def test_jackal_imu_fixes_the_skid_steer_heading(jackal_json: dict) -> None:  # type: ignore[type-arg]
    full, flat, odom = (jackal_json["fusion"][n] for n in ("odom+imu", "odom+imu 2d", "odom"))
    # The odometry's path length is right; its heading is not (skid steering over-reports turning 7x).
    assert flat["path_length_m"] == pytest.approx(84.2, rel=0.01)
    assert odom["path_length_m"] == pytest.approx(84.2, rel=0.01)
    # Final yaw equals the IMU's own last orientation (-1.1466 rad; tests/test_ekf.py reads it from the bag).
    for entry in (full, flat):
        assert entry["final"]["yaw"] == pytest.approx(-1.1466, abs=0.02)
    # Without the IMU the heading drifts: the end is metres from robot_localization's, with it centimetres.
    assert _rl_distance(odom["final"]) > 10.0
    assert odom["loop_closure_m"] > 5 * flat["loop_closure_m"]
    # two_d_mode flattens a drive that climbed 0.74 m: its horizontal end is within 0.25 m of r_l's 3D answer
    # (the flat path is a little longer), farther than the 3D filter's.
    flat_xy = math.dist((flat["final"]["x"], flat["final"]["y"]), RL_FINAL_XYZ[:2])
    full_xy = math.dist((full["final"]["x"], full["final"]["y"]), RL_FINAL_XYZ[:2])
    assert flat["final"]["z"] == 0.0
    assert full_xy < flat_xy < 0.25


def test_jackal_gpx_has_a_time_on_every_point_even_without_utc(tmp_path: Path) -> None:
    # No GPS in this bag: a datum places its tracks. It was recorded on simulated time (stamps and record
    # times start at 47.58 s, not at a Unix time), so no UTC is known: the times are the stamps as they are.
    import xml.etree.ElementTree as ET
    from datetime import datetime

    from roverd.replay import write_gpx

    cfg = load(JACKAL, env={}, overrides={"fusion.navsat.datum": [42.2936, -71.2630, 0.0]})
    result = replay(str(BAG), cfg, ["odom+imu 2d"], jobs=1)
    assert result.utc_source == "none"
    out = tmp_path / "jackal.gpx"
    write_gpx(result, cfg, str(out))
    ns = {"g": "http://www.topografix.com/GPX/1/1"}
    [trk] = ET.parse(out).getroot().findall("g:trk", ns)
    assert trk.findtext("g:name", namespaces=ns) == "odom+imu 2d"
    times = [p.findtext("g:time", namespaces=ns) or "" for p in trk.findall("g:trkseg/g:trkpt", ns)]
    assert times and all(t.endswith("Z") for t in times) and times[0].startswith("1970-01-01T00:00:47.")
    first = datetime.fromisoformat(times[0].replace("Z", "+00:00")).timestamp()
    assert first == pytest.approx(result.tracks["odom+imu 2d"].states[0].t, abs=1e-3)
    assert datetime.fromisoformat(times[-1].replace("Z", "+00:00")).timestamp() - first == pytest.approx(61.2, abs=0.2)


def test_replay_is_deterministic() -> None:
    cfg = load(JACKAL, env={})
    a = replay(str(BAG), cfg, ["odom+imu 2d"]).to_json()
    b = replay(str(BAG), cfg, ["odom+imu 2d"]).to_json()
    assert a == b


def test_unknown_configuration_and_missing_log_exit_2(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "roverd", "replay", str(BAG), "--fusion", "nope"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "nope" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "roverd", "replay", str(tmp_path / "x.mcap")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2


@pytest.mark.parametrize("content", [b"", b"hello, not a log\n", b"\x89MCAQ0\r\n" + bytes(64)])
def test_a_file_that_is_not_a_recording_is_refused_clearly(tmp_path: Path, content: bytes) -> None:
    log = tmp_path / "drive.mcap"
    log.write_bytes(content)
    proc = subprocess.run([sys.executable, "-m", "roverd", "replay", str(log)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "not an MCAP recording or a ROS bag" in proc.stderr
    assert proc.stdout == ""  # no table of empty estimates


# --- bad inputs: one line and exit 2; a damaged log replays what came before the damage, and says so ---------


def _replay_main(log: Path, cfg: Any, monkeypatch: pytest.MonkeyPatch,
                 capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    import gc

    from roverd import replay as replay_mod

    monkeypatch.setattr(gc, "freeze", lambda: None)  # main() freezes the collector for its own process only
    args = argparse.Namespace(log=str(log), fusion=None, json=None, gpx=None, geojson=None, plot=None)
    out = io.StringIO()
    code = replay_mod.main(args, cfg, out=out)
    return code, out.getvalue(), capsys.readouterr().err


def _flipped(data: bytes, at: float, n: int = 50) -> bytes:
    out = bytearray(data)
    start = int(len(out) * at)
    for i in range(start, start + n):
        out[i] ^= 0xFF
    return bytes(out)


def _small_recording(path: Path) -> int:
    from roverd import topics
    from roverd.messages import EncoderTicks, ImuSample
    from roverd.record.writer import McapLogWriter, WriterSettings

    with McapLogWriter(path, WriterSettings(chunk_size_bytes=4096), topics=topics.ALL) as writer:
        for i in range(3000):
            writer.write("arduino/encoders", EncoderTicks(t=1.0 + i * 0.01, device_ms=i, left_ticks=5 * i,
                                                          right_ticks=5 * i))
            writer.write("phone/imu", ImuSample(t=1.0 + i * 0.01, angular_velocity_rps=(0.0, 0.0, 0.0)))
    return 6000


def _bad_input(kind: str, tmp_path: Path) -> Path:
    if kind == "garbage bag":
        (tmp_path / "x.bag").write_bytes(bytes(range(256)) * 40)
        return tmp_path / "x.bag"
    if kind == "truncated bag":  # a ROS1 bag's index is at its end
        (tmp_path / "x.bag").write_bytes(BAG.read_bytes()[:100_000])
        return tmp_path / "x.bag"
    if kind == "bag damaged in its first chunk":
        (tmp_path / "x.bag").write_bytes(_flipped(BAG.read_bytes(), 0.05))
        return tmp_path / "x.bag"
    if kind == "empty directory":
        (tmp_path / "logs").mkdir()
        return tmp_path / "logs"
    if kind == "fake ROS 2 folder":
        (tmp_path / "bag").mkdir()
        (tmp_path / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: x\n")
        return tmp_path / "bag"
    assert kind == "MCAP damaged after its header"
    path = tmp_path / "x.mcap"
    _small_recording(path)
    data = path.read_bytes()
    path.write_bytes(data[:8] + bytes(b ^ 0x5A for b in data[8:]))
    return path


@pytest.mark.parametrize("kind", ["garbage bag", "truncated bag", "bag damaged in its first chunk",
                                  "empty directory", "fake ROS 2 folder", "MCAP damaged after its header"])
def test_bad_inputs_are_one_line_and_exit_2(kind: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    log = _bad_input(kind, tmp_path)
    cfg = load(JACKAL, env={}) if "bag" in kind else Config()
    code, out, err = _replay_main(log, cfg, monkeypatch, capsys)
    assert code == 2 and out == ""  # no table of empty estimates, no "every message was recovered"
    [line] = [line for line in err.splitlines() if "event=" not in line]  # (the reader logs what it recovers)
    assert line.startswith(f"roverd replay: {log}: ") and len(line) < 500


def test_bad_inputs_on_the_command_line_give_no_traceback(tmp_path: Path) -> None:
    log = _bad_input("fake ROS 2 folder", tmp_path)
    proc = subprocess.run([sys.executable, "-m", "roverd", "replay", str(log)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "not a readable ROS bag" in proc.stderr


def test_a_damaged_mcap_replays_what_came_before_and_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "drive.mcap"
    total = _small_recording(path)
    # the damage inside the middle chunk's records (the message indexes beside the chunks are not read)
    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    at = (middle.chunk_start_offset + middle.chunk_length // 2) / path.stat().st_size
    path.write_bytes(_flipped(path.read_bytes(), at))
    code, out, _ = _replay_main(path, Config(), monkeypatch, capsys)
    assert code == 0
    note = out.strip().splitlines()[-1]
    assert note.startswith("note: the log is damaged") and "every complete message" not in note
    read = int(out.split(" messages,")[0].rsplit(" ", 1)[1])
    assert 0 < read < total and f"({read} messages)" in note


def test_a_bag_damaged_midway_replays_what_came_before_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "jackal.bag"
    path.write_bytes(_flipped(BAG.read_bytes(), 0.6))
    code, out, _ = _replay_main(path, load(JACKAL, env={}), monkeypatch, capsys)
    assert code == 0
    note = out.strip().splitlines()[-1]
    assert note.startswith("note: the log is damaged (OSError") and "only the first" in note


def test_replaying_a_roverd_recording_imports_no_bag_reader_writer_or_plot() -> None:
    # what `roverd replay LOG` loads before it reads: the bag library (~0.15 s), the MCAP writer (its package
    # version lookup) and matplotlib only when a bag, a recording or a plot is asked for
    code = ("import sys, roverd.replay; print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('rosbags', 'matplotlib') or m in ('mcap.writer', 'roverd.record.writer', 'roverd.core.phone')))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def _same(a: Any, b: Any) -> bool:
    """Equal, NaN equal to NaN (every field of a message, nested tuples included)."""
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and _same(dataclasses.astuple(a), dataclasses.astuple(b))  # type: ignore[arg-type]
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


def _reference(reader: Any, conn: Any, raw: bytes, bag_time_ns: int) -> tuple[float, Any] | None:
    """What read_bag makes of a record through rosbags; None where that fails."""
    try:
        ros = reader.deserialize(raw, conn.msgtype)
        t = rosbag.stamp_s(ros, bag_time_ns)
        return t, (rosbag.odometry_from_ros(ros, t) if conn.msgtype == rosbag.ODOMETRY else rosbag.imu_from_ros(ros, t))
    except Exception:  # noqa: BLE001 - any failure: the fast decoder must then leave the record to rosbags
        return None


def test_the_fast_ros1_decoder_equals_rosbags_on_every_record_and_on_altered_ones() -> None:
    rng = random.Random(7)
    checked = altered = 0
    with rosbag._open(BAG) as reader:
        for conn, bag_time_ns, raw in reader.messages():
            fast = rosbag.fast_ros1(conn.digest, raw, bag_time_ns)
            ref = _reference(reader, conn, raw, bag_time_ns)
            assert fast is not None and ref is not None and _same(fast, ref), (conn.topic, bag_time_ns)
            checked += 1
            if checked % 50:
                continue
            # the same record with bytes changed: header fields (stamp signs, string lengths, non-ASCII frame
            # ids), -1 or zero covariances, NaN, a zero quaternion, or cut short / extended by a byte
            for _ in range(20):
                data = bytearray(raw)
                kind = rng.randrange(4)
                if kind == 0:
                    at = rng.randrange(min(len(data), 40))
                    data[at] = rng.choice((0x00, 0x7F, 0x80, 0xFF, rng.randrange(256)))
                elif kind == 1:
                    at = 8 * rng.randrange(len(data) // 8 - 1) + len(data) % 8
                    value = rng.choice((-1.0, 0.0, math.nan, -0.0, math.inf, 1e-300))
                    data[at : at + 8] = struct.pack("<d", value)
                elif kind == 2:
                    data = data[: rng.randrange(len(data))]
                else:
                    data += bytes([rng.randrange(256)])
                got = rosbag.fast_ros1(conn.digest, bytes(data), bag_time_ns)
                if got is not None:
                    want = _reference(reader, conn, bytes(data), bag_time_ns)
                    assert want is not None and _same(got, want), (conn.topic, kind, bytes(data).hex())
                    altered += 1
    assert checked == 6121 and altered > 1000
    # a record whose type is not one of the two layouts is always left to rosbags
    assert rosbag.fast_ros1("0" * 32, raw, bag_time_ns) is None


def test_a_log_that_starts_at_zero_replays_its_whole_duration(tmp_path: Path) -> None:
    # A headless recording's clock starts at 0.0: its first message may be stamped exactly 0.
    path = tmp_path / "from-zero.mcap"
    with McapLogWriter(path, WriterSettings(), topics=topics.ALL) as writer:
        for k in range(101):  # 2 s of 50 Hz encoder counts, the rover driving straight
            writer.write("arduino/encoders", EncoderTicks(t=k * 0.02, device_ms=20 * k, left_ticks=3 * k,
                                                          right_ticks=3 * k))
    result = replay(path, Config())
    assert result.duration_s == pytest.approx(2.0, abs=1e-9)
