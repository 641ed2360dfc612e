"""Recording throughput: JSON encode, JSON + MCAP write, MCAP read + decode (indexed and recovered), bag read.

The read of the topics replay uses is also timed with the mcap library's reader and the general JSON decode
(the reference the fast reader must equal), side by side, as a speed-up and as times real time.
"""

from __future__ import annotations

import logging
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from roverd import topics
from roverd.messages import CmdVel, EncoderTicks, FusedState, ImuSample, MotorCmd, SonarRange, WheelOdom
from roverd.record.reader import read_log
from roverd.record.rosbag import read_bag
from roverd.record.schema import encode
from roverd.record.writer import McapLogWriter

JACKAL = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "rosbag" / "jackal-odom-imu-61s.bag"
_DIAG3 = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.02)


def _stream(seconds: float) -> list[tuple[str, Any]]:
    """A daemon-like mix: IMU and encoders at 200 Hz, odometry and fusion at 50 Hz, sonar/commands at 20 Hz."""
    out: list[tuple[str, Any]] = []
    for i in range(int(seconds * 200)):
        t = 1000.0 + i / 200.0
        out.append(("arduino/encoders", EncoderTicks(t=t, device_ms=5 * i, left_ticks=7 * i, right_ticks=7 * i)))
        out.append(
            (
                "phone/imu",
                ImuSample(
                    t=t,
                    orientation_xyzw=(0.0, 0.0, math.sin(i * 1e-3), math.cos(i * 1e-3)),
                    orientation_cov=_DIAG3,
                    angular_velocity_rps=(0.001, -0.002, 0.2),
                    angular_velocity_cov=_DIAG3,
                    linear_accel_mps2=(0.1, 0.0, 9.81),
                    linear_accel_cov=_DIAG3,
                    device_t_s=t - 0.01,
                ),
            )
        )
        if i % 4 == 0:
            out.append(("odom/wheel", WheelOdom(t, 0.01 * i, 0.0, 0.001 * i, 0.5, 0.2, 1e-4, 1e-3, 0.5, 0.5)))
            cov = ((0.02, 0.001), (0.001, 0.03))
            out.append(
                ("fusion/local", FusedState(t, "odom", "ekf", 0.01 * i, 0.0, 0.0, 0.1, 0.5, 0.0, 0.2, cov, 0.01))
            )
        if i % 10 == 0:
            rng = math.inf if i % 20 == 0 else 1.2
            out.append(("sonar/range", SonarRange(t=t, angle_deg=i % 180, bearing_rad=0.3, range_m=rng)))
            out.append(("drive/motor_cmd", MotorCmd(t=t, left=0.3, right=0.32)))
            out.append(("cmd/vel", CmdVel(t=t, linear_mps=0.5, angular_rps=0.2, source="ws")))
    return out


REPLAY_TOPICS = ("arduino/encoders", "arduino/status", "phone/imu", "phone/gps", "sim/truth", "bag/odom")


def _seconds(fn: Any) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _rate(n: int, fn: Any) -> float:
    start = time.perf_counter()
    fn()
    return n / (time.perf_counter() - start)


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Messages/s through each stage of recording and reading back (medians of repeated runs)."""
    stream = _stream(5.0 if quick else 60.0)
    n = len(stream)
    repeats = 1 if quick else 5
    enc, wr, rd, rec, sizes = [], [], [], [], []
    raw_fast: list[float] = []
    raw_library: list[float] = []
    n_raw = sum(1 for topic, _ in stream if topic in REPLAY_TOPICS)
    span_s = stream[-1][1].t - stream[0][1].t
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"

        def encode_all() -> None:
            for _, msg in stream:
                encode(msg)

        def write_all() -> None:
            path.unlink(missing_ok=True)  # the writer never replaces an existing recording
            with McapLogWriter(path, topics=topics.ALL) as writer:
                for topic, msg in stream:
                    writer.write(topic, msg)

        def read_all() -> None:
            count = sum(1 for _ in read_log(path))
            assert count == n, count

        def read_replay_topics() -> None:
            count = sum(1 for _ in read_log(path, REPLAY_TOPICS))
            assert count == n_raw, count

        def read_replay_topics_library() -> None:
            """The reference read: mcap's StreamReader for every record, the general JSON decode for every message."""
            count = sum(1 for _ in read_log(path, REPLAY_TOPICS, fast=False))
            assert count == n_raw, count

        def recover_all() -> None:
            count = sum(1 for _ in read_log(cut))
            assert count > 0.99 * n, count

        cut = Path(tmp) / "killed.mcap"
        reader_log = logging.getLogger("roverd.record.reader")
        level = reader_log.level
        reader_log.setLevel(logging.ERROR)  # silence the recovery warning on every repeat
        try:
            for _ in range(repeats):
                enc.append(_rate(n, encode_all))
                wr.append(_rate(n, write_all))
                sizes.append(path.stat().st_size)
                rd.append(_rate(n, read_all))
                raw_fast.append(_seconds(read_replay_topics))
                raw_library.append(_seconds(read_replay_topics_library))
                data = path.read_bytes()
                cut.write_bytes(data[: int(len(data) * 0.999)])  # a killed writer: no summary, torn tail
                rec.append(_rate(n, recover_all))
        finally:
            reader_log.setLevel(level)
    result: dict[str, float | int | str] = {
        "messages": n,
        "encode_json_msgs_per_s": statistics.median(enc),
        "write_json_mcap_msgs_per_s": statistics.median(wr),
        "read_mcap_decode_msgs_per_s": statistics.median(rd),
        "read_recovered_no_index_msgs_per_s": statistics.median(rec),
        "read_replay_topics_msgs_per_s": n_raw / statistics.median(raw_fast),
        "read_replay_topics_x_real_time": span_s / statistics.median(raw_fast),
        "read_replay_topics_library_msgs_per_s": n_raw / statistics.median(raw_library),
        "read_replay_topics_speedup_vs_library": statistics.median(raw_library) / statistics.median(raw_fast),
        "bytes_per_msg_zstd": statistics.median(sizes) / n,
    }
    if JACKAL.exists():
        bag_rates = []
        for _ in range(1 if quick else 3):
            start = time.perf_counter()
            count = sum(1 for _ in read_bag(JACKAL))
            bag_rates.append(count / (time.perf_counter() - start))
        result["read_ros1_bag_msgs_per_s"] = statistics.median(bag_rates)
    return result


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key}: {value:.1f}" if isinstance(value, float) else f"{key}: {value}")
