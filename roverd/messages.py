"""Messages carried on the bus: frozen dataclasses, SI units, units in names where ambiguous.

Every message has `t`, the laptop's monotonic clock in seconds at which the data was true (links stamp it
once, on receipt or from a synchronised device clock). Device clocks travel alongside (`device_ms`,
`device_t_s`). Covariances are row-major tuples so that messages stay hashable and immutable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

Vec3 = tuple[float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]
Quat = tuple[float, float, float, float]
Mat2 = tuple[tuple[float, float], tuple[float, float]]

CmdSource = Literal["estop", "safety", "api", "ws", "sim", "auto"]


# --- arduino/* -------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EncoderTicks:
    """`arduino/encoders`: cumulative wheel encoder counts (int32 as sent by the firmware)."""

    t: float
    device_ms: int
    left_ticks: int
    right_ticks: int
    ack_seq: int = 0


@dataclass(frozen=True, slots=True)
class SonarEcho:
    """`arduino/sonar`: one ping of the sweep; echo_us is the round trip, 0 when nothing echoed."""

    t: float
    device_ms: int
    angle_deg: int
    echo_us: int
    left_ticks: int = 0
    right_ticks: int = 0


ArduinoEvent = Literal["hello", "status", "disconnected", "reset", "config"]


@dataclass(frozen=True, slots=True)
class ArduinoStatus:
    """`arduino/status`: link and firmware state; `event` says why it was published."""

    t: float
    event: ArduinoEvent
    connected: bool
    protocol_version: int = 0
    firmware_version: str = ""
    build_id: int = 0
    reset_cause: int = 0
    rx_crc_errors: int = 0
    rx_overflows: int = 0
    watchdog_stops: int = 0
    loop_overruns: int = 0
    watchdog_tripped: bool = False


# --- phone/* ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ImuSample:
    """`phone/imu`: base_link IMU sample; orientation is ENU (x east, y north), quaternion x, y, z, w.

    Any part may be missing (None) when the phone did not send it in this sample.
    """

    t: float
    orientation_xyzw: tuple[float, float, float, float] | None = None
    orientation_cov: Mat3 | None = None
    angular_velocity_rps: Vec3 | None = None
    angular_velocity_cov: Mat3 | None = None
    linear_accel_mps2: Vec3 | None = None  # specific force, gravity included
    linear_accel_cov: Mat3 | None = None
    device_t_s: float = math.nan


@dataclass(frozen=True, slots=True)
class GpsFix:
    """`phone/gps`: one accepted position fix; alt_m is ellipsoidal; cov_enu_m2 is the 3x3 ENU covariance."""

    t: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    accuracy_m: float
    cov_enu_m2: Mat3
    source: str = "phone"
    utc_s: float = math.nan
    speed_mps: float = math.nan
    bearing_deg: float = math.nan


# --- cmd/* and drive/* -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CmdVel:
    """`cmd/vel`: a velocity request in base_link; held by the drive node only for the source's timeout."""

    t: float
    linear_mps: float
    angular_rps: float
    source: CmdSource = "api"


@dataclass(frozen=True, slots=True)
class WheelTargets:
    """`drive/wheel_targets`: wheel surface speeds the PID is asked to reach."""

    t: float
    left_mps: float
    right_mps: float


@dataclass(frozen=True, slots=True)
class MotorCmd:
    """`drive/motor_cmd`: normalised motor command -1..1 per side (0 = stop), as sent to the Arduino."""

    t: float
    left: float
    right: float


DriveMode = Literal["idle", "teleop", "auto", "estop"]
DriveHold = Literal["estop", "stopping", "obstacle", "deadman", "odom_stale"]


@dataclass(frozen=True, slots=True)
class DriveStatus:
    """`drive/status`: what the drive node selected in its last period, the limits in force and what holds it.

    mode: "estop" while the e-stop stops the rover, else "teleop" or "auto" by the source in force, else "idle".
    source: the `cmd/vel` source in force ("api", "ws", "auto", "sim"), "none" when no command is fresh.
    holds: why motion is (partly) held: "estop"; "stopping" (the daemon refuses commands while it stops);
    "obstacle" (the sonar forbids forward motion); "deadman" (the last teleop command timed out);
    "odom_stale" (no wheel speeds: the output is zero).
    max_forward_mps is max_linear_mps, or 0 under an obstacle hold.
    """

    t: float
    mode: DriveMode
    source: str
    holds: tuple[DriveHold, ...]
    linear_mps: float  # the request in force, before limits and holds
    angular_rps: float
    max_linear_mps: float
    max_angular_rps: float
    max_forward_mps: float


@dataclass(frozen=True, slots=True)
class SweepCmd:
    """`sonar/sweep`: the sonar sweep the Arduino should run: servo angles min..max (deg) in steps of step_deg."""

    t: float
    min_deg: int
    max_deg: int
    step_deg: int


# --- link health -------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ArduinoHealth:
    """`link/arduino`: the serial link's health; published at once when it connects, disconnects, retries or
    sees a reset, and at most twice a second while frames arrive.

    Counters are since the daemon started (crc_errors, decode_errors and lost_frames: of the current session);
    rx_* and the watchdog fields are the firmware's own, from its last STATUS. last_motor: the last MOTOR frame
    sent, permille per side.
    """

    t: float
    connected: bool
    port: str
    frames: int = 0
    crc_errors: int = 0
    decode_errors: int = 0
    lost_frames: int = 0
    reconnects: int = 0
    resets: int = 0
    firmware: str = ""
    build_id: int = 0
    reset_cause: int = 0
    rtt_ms: float | None = None
    rx_crc_errors: int = 0
    rx_overflows: int = 0
    watchdog_stops: int = 0
    loop_overruns: int = 0
    watchdog_tripped: bool = False
    last_motor: tuple[int, int] | None = None


@dataclass(frozen=True, slots=True)
class HostPower:
    """`host/power`: the battery of the computer roverd runs on (the laptop riding the rover), every 10 s.

    battery_pct: 0-100, NaN when it has none (a desktop, a Pi on a plain supply); charging and on_mains: None
    when the system does not say; batteries: how many (a peripheral's own battery is not counted).
    """

    t: float
    battery_pct: float = math.nan
    charging: bool | None = None
    on_mains: bool | None = None
    batteries: int = 0


@dataclass(frozen=True, slots=True)
class PhoneHealth:
    """`link/phone`: every phone stream's health together; published on changes of state and twice a second.

    streams: (URL without credentials, up) per configured stream. problem: null, or one line saying what the
    phone app refused or lacks and what roverd does instead. orientation_source: the heading source in use.
    """

    t: float
    connected: bool
    configured: bool
    imu_samples: int = 0
    gps_fixes: int = 0
    rejected: int = 0
    overrun: int = 0
    refused_senders: int = 0
    reconnects: int = 0
    streams: tuple[tuple[str, bool], ...] = ()
    clock_locked: bool = False
    clock_jitter_p50_ms: float = math.nan
    clock_jitter_p99_ms: float = math.nan
    clock_skew_ppm: float = math.nan
    problem: str | None = None
    orientation_source: str | None = None


# --- odom, sonar, fusion, safety ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WheelOdom:
    """`odom/wheel`: twist from the encoders with its covariance, and the dead-reckoned pose (odom frame)."""

    t: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vyaw_rps: float
    var_vx: float
    var_vyaw: float
    left_mps: float = 0.0
    right_mps: float = 0.0
    pose_cov: Mat3 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # x, y, yaw


@dataclass(frozen=True, slots=True)
class SonarRange:
    """`sonar/range`: one ping as a range along a bearing in base_link; inf = nothing in range (REP-117)."""

    t: float
    angle_deg: int
    bearing_rad: float
    range_m: float
    odom_xy_m: tuple[float, float] | None = None  # the echo's point in the odom frame, when finite


@dataclass(frozen=True, slots=True)
class SonarScan:
    """`sonar/scan`: the last full sweep: (bearing_rad, range_m, t) per ping."""

    t: float
    points: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True, slots=True)
class FusedState:
    """`fusion/local` (odom frame) and `fusion/global` (map frame): a fused estimate."""

    t: float
    frame: Literal["odom", "map"]
    config: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    vyaw_rps: float
    cov_xy: Mat2
    var_yaw: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    lat_deg: float | None = None
    lon_deg: float | None = None
    stale: bool = False  # nothing measures the motion now: wheel odometry (or, without it, every sensor) silent
    silent: tuple[str, ...] = ()  # the configuration's sensors that have sent nothing for their silent_after_s
    aligned: bool | None = None  # map frame: whether its heading is known (GPS fused); None in the odom frame
    heading_offset_rad: float | None = None  # map frame: added to the IMU yaw to make it ENU


@dataclass(frozen=True, slots=True)
class FusionStatus:
    """`fusion/status`: per sensor of each live configuration, measurements fused and rejected.

    One row per (configuration, sensor), as parallel tuples; rejected_streak_s is the time from the sensor's
    last fused measurement to its last rejected one while it keeps being rejected (0 otherwise). warnings: a
    line per sensor rejected for longer than fusion.rejected_warning_s in a row.
    """

    t: float
    configs: tuple[str, ...]
    sensors: tuple[str, ...]
    fused: tuple[int, ...]
    rejected: tuple[int, ...]
    rejected_streak_s: tuple[float, ...]
    warnings: tuple[str, ...] = ()
    reseeds: int = 0  # times GPS re-seeded a map position that it had refused for long
    # per configuration with a learned GPS error model: (config, white sigma m, bias sigma m, tau s, fixes)
    gps_models: tuple[tuple[str, float, float, float, int], ...] = ()


@dataclass(frozen=True, slots=True)
class SafetyState:
    """`safety/state`: why the rover is (not) allowed to move."""

    t: float
    estop: bool
    deadman_expired: bool
    obstacle_hold: bool


@dataclass(frozen=True, slots=True)
class SimTruth:
    """`sim/truth`: the simulator's ground truth (never used by estimation, only for display and scoring)."""

    t: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float = 0.0
    vyaw_rps: float = 0.0
    lat_deg: float | None = None
    lon_deg: float | None = None
    battery_v: float = math.nan
    extra: tuple[tuple[str, float], ...] = field(default_factory=tuple)


@dataclass(frozen=True, slots=True)
class BagOdometry:
    """`bag/odom`: nav_msgs/Odometry from a bag: pose of child_frame_id in frame_id, twist in child_frame_id."""

    t: float
    frame_id: str
    child_frame_id: str
    position_m: Vec3
    orientation_xyzw: Quat
    pose_cov: tuple[float, ...]  # 6x6 row-major over x, y, z, roll, pitch, yaw (m^2, rad^2)
    linear_mps: Vec3
    angular_rps: Vec3
    twist_cov: tuple[float, ...]  # 6x6 row-major over vx, vy, vz, wx, wy, wz
