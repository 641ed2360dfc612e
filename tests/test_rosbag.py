"""ROS bags without ROS: the Jackal ROS1 bag, and synthetic ROS1/ROS2 bags with the edge cases."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

from roverd.messages import GpsFix, ImuSample
from roverd.record.reader import read_log
from roverd.record.rosbag import (
    BAG_TOPIC_TYPES,
    BagOdometry,
    BagReport,
    bag_topics,
    default_topic_map,
    imu_from_ros,
    is_rosbag,
    read_bag,
)
from roverd.record.writer import McapLogWriter

JACKAL = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "rosbag" / "jackal-odom-imu-61s.bag"


def _yaw(q: tuple[float, float, float, float]) -> float:
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@pytest.fixture(scope="module")
def jackal() -> tuple[list[tuple[str, Any]], BagReport]:
    if not JACKAL.exists():
        pytest.skip(f"{JACKAL} not present")
    report = BagReport()
    return list(read_bag(JACKAL, report=report)), report


def test_jackal_counts_duration_and_order(jackal: tuple[list[tuple[str, Any]], BagReport]) -> None:
    msgs, report = jackal
    assert Counter(topic for topic, _ in msgs) == {"bag/odom": 3060, "phone/imu": 3061}
    assert report.messages == 6121 and not report.skipped
    ts = [m.t for _, m in msgs]
    assert ts == sorted(ts)
    assert report.duration_s == pytest.approx(61.2, abs=0.02)
    assert ts[0] == pytest.approx(47.58, abs=1e-6)  # header stamps, seconds
    odom_dt = np.diff([m.t for topic, m in msgs if topic == "bag/odom"])
    assert np.median(odom_dt) == pytest.approx(0.02, abs=1e-6)  # 50 Hz


def test_jackal_odometry_is_sane(jackal: tuple[list[tuple[str, Any]], BagReport]) -> None:
    odom = [m for topic, m in jackal[0] if topic == "bag/odom"]
    assert all(isinstance(m, BagOdometry) for m in odom)
    assert {(m.frame_id, m.child_frame_id) for m in odom} == {("odom", "base_link")}
    q = np.array([m.orientation_xyzw for m in odom])
    assert np.all(np.isfinite(q)) and np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    assert all(len(m.pose_cov) == 36 and len(m.twist_cov) == 36 for m in odom)
    assert odom[0].pose_cov[0] == pytest.approx(1e-3) and odom[0].twist_cov[35] == pytest.approx(0.03)
    vx = np.array([m.linear_mps[0] for m in odom])
    assert np.all(np.isfinite(vx)) and np.max(np.abs(vx)) < 2.1  # a Jackal tops out at 2 m/s
    # Dead-reckoning the twist must retrace the recorded pose: proves linear/angular and frames are mapped right.
    x, y, yaw = odom[0].position_m[0], odom[0].position_m[1], _yaw(odom[0].orientation_xyzw)
    path_m = 0.0
    for a, b in zip(odom, odom[1:], strict=False):
        dt = b.t - a.t
        yaw += a.angular_rps[2] * dt
        x += a.linear_mps[0] * math.cos(yaw) * dt
        y += a.linear_mps[0] * math.sin(yaw) * dt
        path_m += math.dist(a.position_m[:2], b.position_m[:2])
    end = odom[-1]
    assert path_m == pytest.approx(84.2, abs=0.5)
    assert math.dist((x, y), end.position_m[:2]) < 0.01 * path_m
    assert abs(math.remainder(yaw - _yaw(end.orientation_xyzw), math.tau)) < 0.1


def test_jackal_imu_is_sane(jackal: tuple[list[tuple[str, Any]], BagReport]) -> None:
    imu = [m for topic, m in jackal[0] if topic == "phone/imu"]
    assert all(isinstance(m, ImuSample) for m in imu)
    assert all(m.orientation_xyzw is not None and m.angular_velocity_rps is not None for m in imu)
    q = np.array([m.orientation_xyzw for m in imu])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    accel = np.array([m.linear_accel_mps2 for m in imu])
    assert np.all(np.isfinite(accel))
    assert np.median(np.linalg.norm(accel, axis=1)) == pytest.approx(9.81, abs=0.2)  # gravity, at rest or rolling
    assert np.median(accel[:, 2]) > 9.0  # z up
    gyro = np.array([m.angular_velocity_rps for m in imu])
    assert np.max(np.abs(gyro[:, 2])) < 3.0
    assert imu[0].angular_velocity_cov == (2.5e-05, 0.0, 0.0, 0.0, 2.5e-05, 0.0, 0.0, 0.0, 2.5e-05)
    # Integrating the gyro's z rate retraces the orientation's yaw change: rates and orientation are mapped right.
    t = np.array([m.t for m in imu])
    integrated = float(np.sum(gyro[:-1, 2] * np.diff(t)))
    yaw = np.unwrap([_yaw(m.orientation_xyzw) for m in imu])
    assert integrated == pytest.approx(yaw[-1] - yaw[0], abs=0.1)
    assert integrated == pytest.approx(4.8, abs=0.1)
    # (The skid-steer wheel odometry claims 35.7 rad of turning over the same drive: the slip fusion must fix.)


def test_jackal_bag_topics_and_default_map() -> None:
    if not JACKAL.exists():
        pytest.skip(f"{JACKAL} not present")
    found = bag_topics(JACKAL)
    assert [(b.topic, b.msgtype, b.count) for b in found] == [
        ("/imu/data", "sensor_msgs/msg/Imu", 3061),
        ("/jackal_velocity_controller/odom", "nav_msgs/msg/Odometry", 3060),
    ]
    assert default_topic_map(found) == {"/imu/data": "phone/imu", "/jackal_velocity_controller/odom": "bag/odom"}
    assert is_rosbag(JACKAL)


# --- synthetic bags ----------------------------------------------------------------------------------------------


def _messages(ts: Any, ros1: bool) -> list[tuple[str, str, int, Any]]:
    """(topic, msgtype, bag time ns, message) covering each conversion rule."""
    T = ts.types

    def header(t: float, frame: str) -> Any:
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=round((t % 1) * 1e9))
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    vec = T["geometry_msgs/msg/Vector3"]
    quat = T["geometry_msgs/msg/Quaternion"]

    def imu(t: float, orientation_cov0: float, accel_cov: np.ndarray) -> Any:
        return T["sensor_msgs/msg/Imu"](
            header=header(t, "imu_link"),
            orientation=quat(x=0.0, y=0.0, z=0.0, w=2.0),  # not normalised on purpose
            orientation_covariance=np.array([orientation_cov0] + [0.0] * 8),
            angular_velocity=vec(x=0.0, y=0.0, z=0.5),
            angular_velocity_covariance=np.diag([0.01, 0.01, 0.02]).ravel(),
            linear_acceleration=vec(x=0.1, y=0.0, z=9.8),
            linear_acceleration_covariance=accel_cov,
        )

    def fix(t: float, status: int, cov_type: int, lat: float = 48.1) -> Any:
        return T["sensor_msgs/msg/NavSatFix"](
            header=header(t, "gps"),
            status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
            latitude=lat,
            longitude=11.5,
            altitude=520.0,
            position_covariance=np.diag([4.0, 9.0, 16.0]).ravel(),
            position_covariance_type=cov_type,
        )

    def odom(t: float, x: float) -> Any:
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0), orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0)
        )
        twist = T["geometry_msgs/msg/Twist"](linear=vec(x=0.5, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.1))
        return T["nav_msgs/msg/Odometry"](
            header=header(t, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.eye(6).ravel() * 0.01),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.eye(6).ravel() * 0.02),
        )

    s = 1_000_000_000
    return [
        ("/imu", "sensor_msgs/msg/Imu", 10 * s, imu(10.0, 0.001, np.diag([0.1, 0.1, 0.1]).ravel())),
        ("/imu", "sensor_msgs/msg/Imu", 11 * s, imu(11.0, -1.0, np.zeros(9))),  # no orientation; accel cov unknown
        ("/odom", "nav_msgs/msg/Odometry", 11 * s + 100, odom(10.5, 1.0)),  # stamp lags the bag order
        ("/odom", "nav_msgs/msg/Odometry", 12 * s, odom(0.0, 2.0)),  # zero stamp: the bag time is used
        ("/fix", "sensor_msgs/msg/NavSatFix", 13 * s, fix(13.0, -1, 2)),  # no fix: skipped
        ("/fix", "sensor_msgs/msg/NavSatFix", 14 * s, fix(14.0, 0, 2)),
        ("/fix", "sensor_msgs/msg/NavSatFix", 15 * s, fix(15.0, 0, 0)),  # covariance unknown
        ("/fix", "sensor_msgs/msg/NavSatFix", 16 * s, fix(16.0, 0, 2, lat=math.nan)),  # no position: skipped
    ]


def _write_ros1(path: Path) -> Path:
    ts = get_typestore(Stores.ROS1_NOETIC)
    with Ros1Writer(path) as writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, t_ns, msg in _messages(ts, ros1=True):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], t_ns, ts.serialize_ros1(msg, msgtype))
    return path


def _write_ros2(path: Path, storage: StoragePlugin = StoragePlugin.SQLITE3) -> Path:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Ros2Writer(path, version=8, storage_plugin=storage) as writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, t_ns, msg in _messages(ts, ros1=False):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], t_ns, ts.serialize_cdr(msg, msgtype))
    return path


@pytest.fixture(params=["ros1", "ros2-sqlite3", "ros2-bare-mcap"])
def synthetic(request: pytest.FixtureRequest, tmp_path: Path) -> Path:
    if request.param == "ros1":
        return _write_ros1(tmp_path / "synthetic.bag")
    if request.param == "ros2-sqlite3":
        return _write_ros2(tmp_path / "synthetic_ros2")
    folder = _write_ros2(tmp_path / "synthetic_mcap", StoragePlugin.MCAP)
    bare = tmp_path / "shared.mcap"  # the .mcap file alone, as people pass them around
    (folder / "synthetic_mcap.mcap").rename(bare)
    return bare


TOPIC_MAP = {"/imu": "phone/imu", "/odom": "bag/odom", "/fix": "phone/gps"}


def test_synthetic_bag_conversion_rules(synthetic: Path) -> None:
    assert is_rosbag(synthetic)
    report = BagReport()
    out = list(read_bag(synthetic, TOPIC_MAP, report=report))
    assert [topic for topic, _ in out] == ["phone/imu", "bag/odom", "phone/imu", "bag/odom", "phone/gps", "phone/gps"]
    assert [m.t for _, m in out] == pytest.approx([10.0, 10.5, 11.0, 12.0, 14.0, 15.0])
    assert report.skipped == {"/fix": 2}
    imu_full, odom_lag, imu_part, odom_zero, fix_known, fix_unknown = (m for _, m in out)
    assert imu_full.orientation_xyzw == (0.0, 0.0, 0.0, 1.0)  # normalised
    assert imu_full.orientation_cov == pytest.approx((0.001, 0, 0, 0, 0, 0, 0, 0, 0))
    assert imu_full.linear_accel_cov == pytest.approx(tuple(np.diag([0.1, 0.1, 0.1]).ravel()))
    assert imu_part.orientation_xyzw is None and imu_part.orientation_cov is None  # covariance[0] == -1
    assert imu_part.linear_accel_mps2 == pytest.approx((0.1, 0.0, 9.8)) and imu_part.linear_accel_cov is None
    assert imu_part.angular_velocity_rps == (0.0, 0.0, 0.5)
    assert odom_lag.position_m == (1.0, 0.0, 0.0) and odom_zero.position_m == (2.0, 0.0, 0.0)
    assert odom_zero.linear_mps == (0.5, 0.0, 0.0) and odom_zero.angular_rps == (0.0, 0.0, 0.1)
    assert odom_zero.pose_cov[0] == pytest.approx(0.01) and odom_zero.twist_cov[7] == pytest.approx(0.02)
    assert isinstance(fix_known, GpsFix) and fix_known.source == "bag"
    assert (fix_known.lat_deg, fix_known.lon_deg, fix_known.alt_m) == (48.1, 11.5, 520.0)
    assert fix_known.cov_enu_m2 == pytest.approx((4.0, 0, 0, 0, 9.0, 0, 0, 0, 16.0))
    assert fix_known.accuracy_m == pytest.approx(1.51 * math.sqrt(6.5), rel=0.01)  # 68 % radius of the ENU cov
    assert fix_unknown.cov_enu_m2[0] == pytest.approx(100.0)  # GpsConfig's 10 m fallback sigma


def test_default_map_and_bad_maps(synthetic: Path) -> None:
    assert Counter(topic for topic, _ in read_bag(synthetic)) == {"phone/imu": 2, "bag/odom": 2, "phone/gps": 2}
    assert len(list(read_bag(synthetic, {"/imu": "phone/imu"}))) == 2
    with pytest.raises(ValueError, match="WheelOdom"):
        list(read_bag(synthetic, {"/odom": "odom/wheel"}))
    with pytest.raises(ValueError, match="not in the bag"):
        list(read_bag(synthetic, {"/nope": "phone/imu"}))
    with pytest.raises(ValueError, match="several bag topics"):
        default_topic_map(
            [*bag_topics(synthetic), type(bag_topics(synthetic)[0])("/odom2", "nav_msgs/msg/Odometry", 1)]
        )


def test_bag_messages_record_and_read_back(synthetic: Path, tmp_path: Path) -> None:
    out = list(read_bag(synthetic, TOPIC_MAP))
    with McapLogWriter(tmp_path / "from_bag.mcap") as writer:
        for topic, msg in out:
            writer.write(topic, msg)
    assert not is_rosbag(tmp_path / "from_bag.mcap")  # roverd's own recordings are not bags
    back = list(read_log(tmp_path / "from_bag.mcap", types=BAG_TOPIC_TYPES))
    assert [(topic, repr(m)) for topic, m in back] == [(topic, repr(m)) for topic, m in out]  # repr: NaN == NaN


def test_imu_from_ros_rejects_zero_quaternion() -> None:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msg = _messages(ts, ros1=False)[0][3]
    msg.orientation.w = 0.0
    sample = imu_from_ros(msg, 1.0)
    assert sample.orientation_xyzw is None and sample.angular_velocity_rps == (0.0, 0.0, 0.5)
