"""ROS1 .bag and ROS2 bags, read without ROS (the `rosbags` library), as roverd messages.

Supported message types and what they become:

- nav_msgs/Odometry -> `BagOdometry` (on `bag/odom` by default), for the fusion replay;
- sensor_msgs/Imu -> `ImuSample` (on `phone/imu`); covariance[0] == -1 means that part was not provided
  (value and covariance None); an all-zero covariance means "unknown" (value kept, covariance None);
- sensor_msgs/NavSatFix -> `GpsFix` (on `phone/gps`); status < 0 (no fix) and impossible positions are
  skipped; an unknown covariance takes the GPS fallback sigma of `roverd.core.phone.GpsConfig`.

`t` is the header stamp in seconds (the bag's record time when the stamp is zero). Messages come out ordered
by `t` (a short reorder window absorbs stamps that lag the bag's record order). Bags may lack TF: the frames
are passed through as recorded (the mounting transforms belong to the config).
"""

from __future__ import annotations

import heapq
import math
import struct
from collections import Counter
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from mcap.reader import SeekingReader

from roverd.messages import BagOdometry, GpsFix, ImuSample, Mat3, Quat, Vec3
from roverd.record.schema import TOPIC_TYPES
from roverd.topics import PHONE_GPS, PHONE_IMU, TopicName

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader

    from roverd.core.phone import GpsConfig

# rosbags (~0.15 s of import) and roverd.core.phone are imported where a bag is read: `roverd replay` of a
# roverd recording asks this module only whether its file is a bag.

BAG_ODOM = TopicName("bag/odom", BagOdometry)

ODOMETRY = "nav_msgs/msg/Odometry"
IMU = "sensor_msgs/msg/Imu"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
# The roverd type each ROS type becomes, and the topic it goes to when no map is given.
KINDS: dict[str, TopicName[Any]] = {ODOMETRY: BAG_ODOM, IMU: PHONE_IMU, NAVSATFIX: PHONE_GPS}
BAG_TOPIC_TYPES: dict[str, type] = {BAG_ODOM.name: BagOdometry}


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag."""

    topic: str
    msgtype: str  # ROS2 spelling, e.g. nav_msgs/msg/Odometry
    count: int


class BagError(ValueError):
    """The path is not a bag that can be read (not a bag at all, or its header or index is damaged)."""


@dataclass
class BagReport:
    """What reading a bag found."""

    messages: int = 0  # converted and yielded
    skipped: Counter[str] = field(default_factory=Counter)  # bag topic -> messages skipped (no fix, bad)
    damage: str | None = None  # what ended the read early (a damaged chunk); None: read to the end
    start_t: float | None = None
    end_t: float | None = None

    @property
    def duration_s(self) -> float:
        """Seconds between the first and the last message yielded."""
        if self.start_t is None or self.end_t is None:
            return 0.0
        return self.end_t - self.start_t


# --- conversions (pure) ---------------------------------------------------------------------------------------


def stamp_s(msg: Any, bag_time_ns: int) -> float:
    """The header stamp of a ROS message in seconds, or the bag record time when the stamp is zero."""
    stamp = msg.header.stamp
    t = float(stamp.sec) + float(stamp.nanosec) * 1e-9
    return t if t > 0.0 else bag_time_ns * 1e-9


def _vec3(v: Any) -> Vec3:
    return (float(v.x), float(v.y), float(v.z))


def _quat(q: Any) -> Quat:
    return (float(q.x), float(q.y), float(q.z), float(q.w))


def _floats(a: Any) -> tuple[float, ...]:
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1:
        # how rosbags gives a float64[N] field: tolist() makes the same Python floats in one call
        return tuple(a.tolist())
    return tuple(float(x) for x in a)


def _mat3(a: Any) -> Mat3:
    c = _floats(a)
    if len(c) != 9:
        raise ValueError(f"expected a 3x3 covariance, got {len(c)} values")
    return (c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8])


def odometry_from_ros(msg: Any, t: float) -> BagOdometry:
    """nav_msgs/Odometry -> BagOdometry at time t (s)."""
    return BagOdometry(
        t=t,
        frame_id=str(msg.header.frame_id),
        child_frame_id=str(msg.child_frame_id),
        position_m=_vec3(msg.pose.pose.position),
        orientation_xyzw=_quat(msg.pose.pose.orientation),
        pose_cov=_floats(msg.pose.covariance),
        linear_mps=_vec3(msg.twist.twist.linear),
        angular_rps=_vec3(msg.twist.twist.angular),
        twist_cov=_floats(msg.twist.covariance),
    )


def imu_from_ros(msg: Any, t: float) -> ImuSample:
    """sensor_msgs/Imu -> ImuSample at time t (s); parts marked "not provided" (or a zero quaternion) -> None."""
    return imu_sample(t, _quat(msg.orientation), _mat3(msg.orientation_covariance), _vec3(msg.angular_velocity),
                      _mat3(msg.angular_velocity_covariance), _vec3(msg.linear_acceleration),
                      _mat3(msg.linear_acceleration_covariance))


def _cov_or_none(c: Mat3) -> Mat3 | None:
    return None if all(x == 0.0 for x in c) else c


def imu_sample(t: float, orientation_xyzw: Quat, orientation_cov: Mat3, gyro: Vec3, gyro_cov: Mat3, accel: Vec3,
               accel_cov: Mat3) -> ImuSample:
    """The ImuSample of a sensor_msgs/Imu's fields: a part whose covariance starts with -1 is not provided
    (None), an all-zero covariance is unknown (value kept, covariance None), a zero quaternion is none."""
    orientation: Quat | None = None
    ocov: Mat3 | None = None
    if orientation_cov[0] != -1.0:
        q = orientation_xyzw
        norm = math.sqrt(sum(x * x for x in q))
        if math.isfinite(norm) and norm > 1e-6:  # some drivers send (0, 0, 0, 0) instead of cov[0] = -1
            orientation = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
            ocov = _cov_or_none(orientation_cov)
    has_gyro, has_accel = gyro_cov[0] != -1.0, accel_cov[0] != -1.0
    return ImuSample(
        t=t,
        orientation_xyzw=orientation,
        orientation_cov=ocov,
        angular_velocity_rps=gyro if has_gyro else None,
        angular_velocity_cov=_cov_or_none(gyro_cov) if has_gyro else None,
        linear_accel_mps2=accel if has_accel else None,
        linear_accel_cov=_cov_or_none(accel_cov) if has_accel else None,
    )


# The ROS1 wire layouts of sensor_msgs/Imu and nav_msgs/Odometry, named by their md5sums (a ROS1 connection's
# digest, which covers the whole definition, as ROS's own tools take it): decoded with struct straight from the
# record into what rosbags' deserialize and the converters above make of it, in a tenth of the time. A message
# that does not fit its layout exactly, or has a frame id that is not plain ASCII, goes through rosbags
# (`fast_ros1` says None); tests/test_replay.py holds the two equal.
_IMU_MD5 = "6a62c6daae103f4ff57a132d6f95cec2"
_ODOMETRY_MD5 = "cd5e73d190d741a2f92e81eda573aca7"
_ROS1_HEADER = struct.Struct("<IiII")  # seq, stamp sec (int32, as rosbags reads it), stamp nsec, frame_id length
_U32 = struct.Struct("<I")
_IMU_BODY = struct.Struct("<37d")  # orientation xyzw, its 9 covariances, angular velocity + 9, acceleration + 9
_ODOMETRY_BODY = struct.Struct("<85d")  # position, orientation xyzw, 36 covariances, linear, angular, 36


def fast_ros1(digest: str, raw: bytes | memoryview, bag_time_ns: int) -> tuple[float, Any] | None:
    """(t, message) of a ROS1 Imu or Odometry record decoded with struct; None: leave it to rosbags."""
    if digest != _IMU_MD5 and digest != _ODOMETRY_MD5:
        return None
    size = len(raw)
    if size < 16:
        return None
    _, sec, nsec, n = _ROS1_HEADER.unpack_from(raw, 0)
    pos = 16 + n
    frame = bytes(raw[16:pos])
    if pos > size or not frame.isascii():
        return None
    t = float(sec) + float(nsec) * 1e-9  # as stamp_s
    if not t > 0.0:
        t = bag_time_ns * 1e-9
    if digest == _IMU_MD5:
        if size != pos + _IMU_BODY.size:
            return None
        v = _IMU_BODY.unpack_from(raw, pos)
        return t, imu_sample(t, v[0:4], v[4:13], v[13:16], v[16:25], v[25:28], v[28:37])
    if pos + 4 > size:
        return None
    m = _U32.unpack_from(raw, pos)[0]
    child = bytes(raw[pos + 4 : pos + 4 + m])
    pos += 4 + m
    if size != pos + _ODOMETRY_BODY.size or not child.isascii():
        return None
    v = _ODOMETRY_BODY.unpack_from(raw, pos)
    return t, BagOdometry(t=t, frame_id=frame.decode(), child_frame_id=child.decode(), position_m=v[0:3],
                          orientation_xyzw=v[3:7], pose_cov=v[7:43], linear_mps=v[43:46], angular_rps=v[46:49],
                          twist_cov=v[49:85])


COVARIANCE_TYPE_UNKNOWN = 0


def gps_from_ros(msg: Any, t: float, gps: GpsConfig | None = None) -> GpsFix | None:
    """sensor_msgs/NavSatFix -> GpsFix at time t (s); None when there is no fix (status < 0) or no position."""
    from roverd.core.phone import GpsConfig, accuracy_from_cov, cov_from_accuracy, valid_position

    if int(msg.status.status) < 0:
        return None
    lat, lon, alt = float(msg.latitude), float(msg.longitude), float(msg.altitude)
    if not valid_position(lat, lon):
        return None
    if int(msg.position_covariance_type) == COVARIANCE_TYPE_UNKNOWN:
        cov = cov_from_accuracy(math.nan, None, gps or GpsConfig())
    else:
        cov = _mat3(msg.position_covariance)  # ENU (east, north, up), m^2, row-major, as REP-145 says
    return GpsFix(
        t=t,
        lat_deg=lat,
        lon_deg=lon,
        alt_m=alt if math.isfinite(alt) else math.nan,  # NavSatFix altitude is above the WGS84 ellipsoid
        accuracy_m=accuracy_from_cov(cov),
        cov_enu_m2=cov,
        source="bag",
    )


# --- reading ------------------------------------------------------------------------------------------------


def _bag_paths(path: str | Path) -> list[Path]:
    p = Path(path)
    # A ROS2 bag is a folder with metadata.yaml; accept one of its storage files too. A bare ROS2 .mcap works.
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").exists():
        p = p.parent
    if not p.exists():
        raise FileNotFoundError(f"no bag at {p}")
    return [p]


def _mcap_profile(path: Path) -> str | None:
    try:
        with open(path, "rb") as fp:
            return str(SeekingReader(fp).get_header().profile)
    except Exception:  # not an MCAP file, or a damaged one
        return None


def is_rosbag(path: str | Path) -> bool:
    """True for a ROS1 .bag, a ROS2 bag (folder with metadata.yaml, or a file in one), or a ROS MCAP file.

    roverd's own MCAP recordings (profile "") are not bags: read them with `roverd.record.reader`.
    """
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").exists()
    if p.suffix == ".bag":
        return True
    if p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").exists():
        return True
    return p.suffix == ".mcap" and _mcap_profile(p) in ("ros1", "ros2")


def import_reader() -> None:
    """Import the bag reading library now: `roverd replay` does before it forks its workers, which share it."""
    import rosbags.highlevel  # noqa: F401
    import rosbags.typesys  # noqa: F401


def _describe(exc: BaseException) -> str:
    """One line about a reading failure, at most 200 characters."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= 200 else text[:197] + "..."


@contextmanager
def _open(path: str | Path) -> Iterator[AnyReader]:
    """The bag, open; BagError when it is not one (or its header or index is damaged)."""
    # ROS1 bags carry their message definitions; ROS2 bags before Iron do not, so default to a ROS2 store
    # (built only for those: importing its message tables costs ~0.1 s of CPU per process).
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    paths = _bag_paths(path)
    try:
        ros1 = all(p.suffix == ".bag" for p in paths)  # how AnyReader tells the formats apart
        default = None if ros1 else get_typestore(Stores.ROS2_HUMBLE)
        reader = AnyReader(paths, default_typestore=default)  # reads ROS2 metadata
        reader.open()  # reads a ROS1 bag's header and index
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors, but also UnicodeDecodeError,
        # KeyError, struct.error ... on files that only look like bags; every one means "cannot read this bag".
        raise BagError(f"not a readable ROS bag ({_describe(exc)})") from None
    try:
        yield reader
    finally:
        reader.close()


def bag_topics(path: str | Path) -> list[BagTopic]:
    """Every topic of a bag with its message type and count."""
    with _open(path) as reader:
        counts: Counter[tuple[str, str]] = Counter()
        for c in reader.connections:
            counts[(c.topic, c.msgtype)] += c.msgcount
    return [BagTopic(topic, msgtype, n) for (topic, msgtype), n in sorted(counts.items())]


def default_topic_map(found: list[BagTopic]) -> dict[str, str]:
    """bag topic -> roverd topic for each supported type that appears on exactly one bag topic.

    Raises ValueError when a type is on several topics (say which one to use in the topic map).
    """
    by_type: dict[str, list[str]] = {}
    for bt in found:
        if bt.msgtype in KINDS:
            by_type.setdefault(bt.msgtype, []).append(bt.topic)
    result = {}
    for msgtype, names in by_type.items():
        if len(names) > 1:
            raise ValueError(f"{msgtype} is on several bag topics {names}: give a topic map naming the one to use")
        result[names[0]] = KINDS[msgtype].name
    return result


def _check_map(topic_map: Mapping[str, str], found: dict[str, str]) -> None:
    known = {**TOPIC_TYPES, **BAG_TOPIC_TYPES}
    for bag_topic, roverd_topic in topic_map.items():
        msgtype = found.get(bag_topic)
        if msgtype is None:
            raise ValueError(f"bag topic {bag_topic} is not in the bag (it has {sorted(found)})")
        if msgtype not in KINDS:
            raise ValueError(f"bag topic {bag_topic} carries {msgtype}; supported: {sorted(KINDS)}")
        produced = KINDS[msgtype].msg_type
        expected = known.get(roverd_topic)
        if expected is not None and expected is not produced:
            raise ValueError(
                f"{bag_topic} ({msgtype}) becomes {produced.__name__}, but {roverd_topic} carries {expected.__name__}"
            )


def read_bag(
    path: str | Path,
    topic_map: Mapping[str, str] | None = None,
    *,
    report: BagReport | None = None,
    gps: GpsConfig | None = None,
    reorder_window_s: float = 0.5,
) -> Iterator[tuple[str, Any]]:
    """(roverd topic, message) from a ROS1/ROS2 bag, ordered by t; topic_map is bag topic -> roverd topic.

    A bag that cannot be opened is BagError; one damaged further on yields what came before the damage and
    says what stopped it in report.damage.
    """
    rep = report if report is not None else BagReport()
    with _open(path) as reader:
        found = {c.topic: c.msgtype for c in reader.connections}
        if topic_map is None:
            topic_map = default_topic_map([BagTopic(t, m, 0) for t, m in found.items()])
        _check_map(topic_map, found)
        connections = [c for c in reader.connections if c.topic in topic_map]
        heap: list[tuple[float, int, str, Any]] = []
        newest = -math.inf
        seq = 0
        ros1 = not reader.is2
        for conn, bag_time_ns, raw in _until_damage(reader.messages(connections=connections), rep):
            msg: Any = None
            fast = fast_ros1(conn.digest, raw, bag_time_ns) if ros1 else None
            if fast is not None:
                t, msg = fast
            else:
                try:
                    ros = reader.deserialize(raw, conn.msgtype)
                    t = stamp_s(ros, bag_time_ns)
                    if conn.msgtype == ODOMETRY:
                        msg = odometry_from_ros(ros, t)
                    elif conn.msgtype == IMU:
                        msg = imu_from_ros(ros, t)
                    else:
                        msg = gps_from_ros(ros, t, gps)
                except (ValueError, AttributeError, TypeError):
                    msg = None  # a malformed message: skip it, count it
            if msg is None:
                rep.skipped[conn.topic] += 1
                continue
            heapq.heappush(heap, (t, seq, topic_map[conn.topic], msg))
            seq += 1
            newest = max(newest, t)
            while heap and heap[0][0] < newest - reorder_window_s:
                yield _emit(heapq.heappop(heap), rep)
        while heap:
            yield _emit(heapq.heappop(heap), rep)


def _until_damage(records: Iterator[Any], rep: BagReport) -> Iterator[Any]:
    """records until they end or reading one fails (the failure noted in rep.damage)."""
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - a damaged chunk fails in the decompressor (OSError, zlib,
            # lz4), in struct or in rosbags itself; whichever it is, the bag ends there.
            rep.damage = _describe(exc)
            return
        yield record


def _emit(item: tuple[float, int, str, Any], rep: BagReport) -> tuple[str, Any]:
    t, _, topic, msg = item
    if rep.start_t is None:
        rep.start_t = t
    rep.end_t = t
    rep.messages += 1
    return topic, msg
