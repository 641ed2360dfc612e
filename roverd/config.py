"""The configuration: one frozen pydantic model tree, loaded from TOML, units in every field name.

etc/roverd.toml is the annotated default and must list every key here (tests/test_config.py checks that).
Unknown keys are errors: a typo must never fall back silently to a default. Secrets may come from the
environment (ROVERD_TOKEN) so that they stay out of the file.
"""

import math
import os
import re
import reprlib
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


def _takes_tuple(annotation: Any) -> bool:
    """True for a tuple[...] field, optional or not."""
    if typing.get_origin(annotation) is tuple:
        return True
    return typing.get_origin(annotation) in (typing.Union, types.UnionType) and any(
        _takes_tuple(arg) for arg in typing.get_args(annotation))


def _table() -> Any:
    """A section's default: an empty table, which the enclosing model's validator turns into the defaults."""
    return {}


class Section(BaseModel):
    """Base of every config section: immutable, strictly typed, unknown keys rejected, every float finite."""

    # TOML spells inf and nan; no gain, limit or position means either (an infinite ki turns the PID's output
    # into NaN). Strict: `port = "8080"` is a mistake to report, not a number to guess at; an integer where a
    # float is expected (`gain = 1`) still is a float, and TOML's booleans are not numbers. Subclasses'
    # model_config merges with this one, and it reaches values inside tuples, lists and dicts.
    #
    # No model is built at import (defer_build): Config's validator, built on first use, holds every section,
    # and a section default is an empty table that validator fills in (_table). `config check` then builds
    # one validator instead of one per section as well, and `--help` builds none.
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True, allow_inf_nan=False, strict=True,
                              defer_build=True)

    @model_validator(mode="before")
    @classmethod
    def _arrays_for_tuples(cls, data: Any) -> Any:
        # TOML has arrays only, which arrive as lists; strict mode takes a tuple field from a tuple alone.
        if not isinstance(data, dict):
            return data
        fields = cls.model_fields
        return {k: tuple(v) if isinstance(v, list) and k in fields and _takes_tuple(fields[k].annotation) else v
                for k, v in data.items()}


class ArduinoConfig(Section):
    port: str = "/dev/arduino"
    baud: Literal[9600, 19200, 28800, 38400, 57600, 115200] = 115200
    motor_rate_hz: Annotated[float, Field(ge=5, le=100)] = 20.0
    handshake_timeout_s: Annotated[float, Field(gt=0, le=30)] = 2.0
    stale_timeout_s: Annotated[float, Field(gt=0, le=5)] = 0.3
    reconnect_min_s: Annotated[float, Field(gt=0, le=10)] = 0.2
    reconnect_max_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    encoder_rate_hz: Annotated[int, Field(ge=1, le=100)] = 50
    motor_timeout_ms: Annotated[int, Field(ge=50, le=2000)] = 250
    sweep_min_deg: Annotated[int, Field(ge=0, le=180)] = 0
    sweep_max_deg: Annotated[int, Field(ge=0, le=180)] = 180
    sweep_step_deg: Annotated[int, Field(ge=1, le=45)] = 1
    sweep_step_delay_ms: Annotated[int, Field(ge=30, le=1000)] = 100
    stop_ack_timeout_s: Annotated[float, Field(gt=0, le=5)] = 0.5
    # Wiring fixes, applied by the link alone (so drive, odometry, sonar and recordings all see forward as
    # positive): a motor whose pulse drives it backwards, an encoder that counts down going forward.
    invert_left_motor: bool = False
    invert_right_motor: bool = False
    invert_left_encoder: bool = False
    invert_right_encoder: bool = False

    def motor_signs(self) -> tuple[int, int]:
        """(left, right) factors, +1 or -1, from a motor command to the pulse the firmware sends."""
        return (-1 if self.invert_left_motor else 1, -1 if self.invert_right_motor else 1)

    def encoder_signs(self) -> tuple[int, int]:
        """(left, right) factors, +1 or -1, from the firmware's encoder counts to forward-positive counts."""
        return (-1 if self.invert_left_encoder else 1, -1 if self.invert_right_encoder else 1)

    @model_validator(mode="after")
    def _sweep_order(self) -> Self:
        if self.sweep_min_deg > self.sweep_max_deg:
            raise ValueError(
                f"sweep_min_deg ({self.sweep_min_deg}) must be <= sweep_max_deg ({self.sweep_max_deg})"
            )
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError("reconnect_min_s must be <= reconnect_max_s")
        return self


class PhoneConfig(Section):
    urls: list[str] = []  # pydantic copies a mutable default for each instance
    magnetic_declination_deg: Annotated[float, Field(ge=-180, le=180)] = 0.0
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, -90.0)
    orientation_var_rad2: Positive = 0.0025
    angular_velocity_var_rad2ps2: Positive = 4e-4
    linear_accel_var_m2ps4: Positive = 0.04
    gps_uere_m: Positive = 5.0
    reconnect_min_s: Positive = 0.5
    reconnect_max_s: Positive = 5.0
    max_message_bytes: Annotated[int, Field(ge=1024, le=1 << 20)] = 65536
    max_nmea_lines_per_s: Annotated[float, Field(ge=10, le=10_000)] = 200.0
    max_sensor_messages_per_s: Annotated[float, Field(ge=10, le=20_000)] = 1000.0
    max_gps_fixes_per_s: Annotated[float, Field(ge=1, le=100)] = 20.0
    gps_max_speed_mps: Annotated[float, Field(gt=0, le=1000)] = 50.0


class GeometryConfig(Section):
    wheel_diameter_m: Annotated[float, Field(gt=0, le=1)] = 0.1207
    track_m: Annotated[float, Field(gt=0, le=2)] = 0.255
    skid_multiplier: Annotated[float, Field(ge=1, le=3)] = 1.5
    counts_per_rev: Annotated[int, Field(gt=0)] = 200
    left_ticks_per_m: Positive | None = None
    right_ticks_per_m: Positive | None = None
    max_wheel_speed_mps: Positive = 1.26

    def ticks_per_m(self, side: Literal["left", "right"]) -> float:
        """Calibrated ticks per metre of one wheel, or the nominal value from diameter and counts per rev."""
        calibrated = self.left_ticks_per_m if side == "left" else self.right_ticks_per_m
        if calibrated is not None:
            return calibrated
        return self.counts_per_rev / (math.pi * self.wheel_diameter_m)


class PidConfig(Section):
    kff: NonNegative = 0.79
    kp: NonNegative = 1.0
    ki: NonNegative = 10.0
    kd: NonNegative = 0.0
    derivative_tau_s: Positive = 0.02
    reference_tau_s: NonNegative = 0.1
    measurement_lag_s: NonNegative = 0.02
    deadband: Annotated[float, Field(ge=0, lt=0.5)] = 0.03
    output_limit: Annotated[float, Field(gt=0, le=1)] = 1.0


class OdometryConfig(Section):
    velocity_window_s: Annotated[float, Field(gt=0, le=2)] = 0.1
    var_vx_floor: Positive = 1e-4
    var_vx_per_mps: NonNegative = 4e-3
    var_vyaw_floor: Positive = 1e-3
    var_vyaw_per_rps: NonNegative = 2e-2
    var_wheel_per_m: NonNegative = 1e-3


class DriveConfig(Section):
    rate_hz: Annotated[float, Field(ge=5, le=200)] = 50.0
    deadman_timeout_s: Annotated[float, Field(gt=0, le=5)] = 0.5
    auto_timeout_s: Annotated[float, Field(gt=0, le=5)] = 1.0
    max_linear_mps: Annotated[float, Field(gt=0, le=2)] = 1.0
    max_angular_rps: Annotated[float, Field(gt=0, le=10)] = 3.0
    max_linear_accel_mps2: Positive = 2.0
    max_angular_accel_rps2: Positive = 6.0
    max_linear_jerk_mps3: Positive | None = None
    max_angular_jerk_rps3: Positive | None = None
    stop_decel_mps2: Positive = 3.0
    pid: PidConfig = Field(default_factory=_table)


class SonarConfig(Section):
    temperature_c: Annotated[float, Field(ge=-40, le=60)] = 20.0
    min_range_m: Annotated[float, Field(gt=0, le=1)] = 0.02
    max_range_m: Annotated[float, Field(gt=0, le=10)] = 3.0
    servo_offset_deg: Annotated[float, Field(ge=-45, le=45)] = 0.0
    servo_direction: Literal[1, -1] = 1
    mount_x_m: float = 0.12
    mount_y_m: float = 0.0
    cone_half_angle_deg: Annotated[float, Field(gt=0, le=90)] = 20.0
    beam_half_angle_deg: Annotated[float, Field(gt=0, le=45)] = 10.0
    stop_margin_m: NonNegative = 0.4
    reaction_time_s: NonNegative = 0.4
    max_decel_mps2: Positive = 1.5
    memory_timeout_s: Annotated[float, Field(gt=0, le=600)] = 30.0
    narrow_sweep_when_driving: bool = True


def _mask(*indices: int) -> list[bool]:
    return [i in indices for i in range(15)]


# State order: x y z roll pitch yaw vx vy vz vroll vpitch vyaw ax ay az (robot_localization's).
VX, VY, VYAW, YAW, X, Y = 6, 7, 11, 5, 0, 1


class MountingConfig(Section):
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0


# When a sensor counts as silent, by kind. Wheel odometry: the firmware's watchdog (arduino.motor_timeout_ms,
# 250 ms) neutralises the motors after the last MOTOR frame and the wheels spin down in about 0.1 s (the
# simulator's motor time constant): after 0.35 s without wheel data the rover is at rest. IMU: a phone streams
# at 50-100 Hz, but Wi-Fi stalls of a few hundred ms are common. GPS: one fix a second.
SILENT_AFTER_S: dict[str, float] = {"odometry": 0.35, "imu": 1.0, "gps": 3.0}


class FusionSensorConfig(Section):
    source: Literal["odom/wheel", "bag/odom", "phone/imu", "phone/gps"]
    kind: Literal["odometry", "imu", "gps"]
    config: Annotated[list[bool], Field(min_length=15, max_length=15)]
    differential: bool = False
    relative: bool = False
    pose_rejection_threshold: Positive | None = None  # None: never reject
    twist_rejection_threshold: Positive | None = None
    linear_acceleration_rejection_threshold: Positive | None = None
    remove_gravitational_acceleration: bool = True
    mounting: MountingConfig = Field(default_factory=_table)
    # No message for this long: the sensor is silent (the state document lists it). None: by kind (SILENT_AFTER_S).
    silent_after_s: Annotated[float, Field(gt=0, le=60)] | None = None

    @property
    def silence_s(self) -> float:
        """How long (s) without a message makes this sensor silent."""
        return SILENT_AFTER_S[self.kind] if self.silent_after_s is None else self.silent_after_s

    @model_validator(mode="after")
    def _kind_matches_source(self) -> Self:
        expected = {"odometry": ("odom/wheel", "bag/odom"), "imu": ("phone/imu",), "gps": ("phone/gps",)}[self.kind]
        if self.source not in expected:
            raise ValueError(f"a {self.kind} sensor reads {' or '.join(expected)}, not {self.source}")
        return self


class FusionFilterConfig(Section):
    world_frame: Literal["odom", "map"] = "odom"
    frequency_hz: Annotated[float, Field(gt=0, le=200)] = 30.0
    sensor_timeout_s: Annotated[float, Field(gt=0, le=10)] = 0.1
    two_d_mode: bool = True
    smooth_lagged_data: bool = True
    history_length_s: Annotated[float, Field(ge=0, le=60)] = 1.0
    predict_to_current_time: bool = True
    process_noise_covariance: list[float] | None = None  # 15 (diagonal) or 225 values; None: robot_localization's
    initial_estimate_covariance: list[float] | None = None
    dynamic_process_noise_covariance: bool = False
    rejection_threshold_kind: Literal["chi2", "sigma"] = "chi2"
    # While every wheel-odometry sensor (odom/wheel) is silent, the motors are stopped (the firmware's watchdog,
    # the drive node's zero without wheel speeds): fuse zero velocity and acceleration instead of driving the
    # last velocity on. false: robot_localization's behaviour (predict with the last velocity).
    stop_when_wheels_silent: bool = True
    sensors: dict[str, FusionSensorConfig]

    @model_validator(mode="after")
    def _shapes(self) -> Self:
        for name in ("process_noise_covariance", "initial_estimate_covariance"):
            values = getattr(self, name)
            if values is not None and len(values) not in (15, 225):
                raise ValueError(f"{name} needs 15 (diagonal) or 225 (15x15) values, got {len(values)}")
        if not self.sensors:
            raise ValueError("a fusion configuration needs at least one sensor")
        if any(s.kind == "gps" for s in self.sensors.values()) and self.world_frame != "map":
            raise ValueError("a configuration that fuses GPS has world_frame = \"map\"")
        return self


# The defaults below are tables, as a file would give them: the validator of the model holding them checks them.
def _odom_sensor() -> dict[str, Any]:
    return {"source": "odom/wheel", "kind": "odometry", "config": _mask(VX, VY, VYAW)}


def _imu_sensor() -> dict[str, Any]:
    return {"source": "phone/imu", "kind": "imu", "config": _mask(YAW, VYAW)}


def _gps_sensor() -> dict[str, Any]:
    # 0.999 chi-square gate on the 2D position: the simulator's (and real phones') GPS outliers are refused.
    return {"source": "phone/gps", "kind": "gps", "config": _mask(X, Y), "pose_rejection_threshold": 0.999}


# The map-frame filter weighs dead reckoning against GPS by its position process noise. robot_localization's
# 0.05 m^2/s per axis says dead reckoning wanders ~4 m in 5 minutes; wheels + IMU close the simulator's 333 s
# loop to 1.3-2.4 m (0.003-0.009 m^2/s per axis), so 0.01 keeps the filter honest and stops it chasing the
# GPS's slow wander (docs/fusion.md, "GPS loop closure"). The other entries are robot_localization's.
MAP_PROCESS_NOISE = [0.01, 0.01, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015]


def _default_fusion_configs() -> dict[str, Any]:
    """The thesis's three configurations (Table 6.1)."""
    return {
        "wheel": {"sensors": {"odom": _odom_sensor()}},
        "wheel+imu": {"sensors": {"odom": _odom_sensor(), "imu": _imu_sensor()}},
        "wheel+imu+gps": {
            "world_frame": "map", "sensors": {"odom": _odom_sensor(), "imu": _imu_sensor(), "gps": _gps_sensor()},
            "process_noise_covariance": list(MAP_PROCESS_NOISE),
        },
    }


class NavsatConfig(Section):
    # The phone link already turns the rotation vector to true north (phone.magnetic_declination_deg), so
    # the IMU yaw navsat sees is true: no second declination here unless the IMU source is magnetic.
    magnetic_declination_rad: Annotated[float, Field(ge=-math.pi, le=math.pi)] = 0.0
    yaw_offset_rad: Annotated[float, Field(ge=-math.pi, le=math.pi)] = 0.0
    zero_altitude: bool = True
    use_local_cartesian: bool = True
    datum: tuple[float, float, float] | None = None  # (lat_deg, lon_deg, yaw_rad); None: the first good fix
    antenna: MountingConfig = Field(default_factory=_table)
    # A datum from a fix puts the robot at that fix, whose error is metres: keep that error as the robot's
    # position variance in the map frame (navsat_transform pins it to zero: the filter is then overconfident).
    uncertain_datum: bool = True
    # Without a configured datum, fixes over this long after the first one refine it (median of where they
    # land against the dead-reckoned pose; none is fused meanwhile): one fix's metres of error then no longer
    # shift the whole map. 0: the first fix alone (navsat_transform).
    datum_window_s: Annotated[float, Field(ge=0, le=600)] = 10.0
    # Phone GPS errors are correlated over minutes (multipath, atmosphere, the chipset's own smoothing);
    # fused as independent they make the filter overconfident. Each fix's covariance is scaled by
    # (1 + rho) / (1 - rho), rho = exp(-dt / tau), the variance factor of the mean of such a process.
    # Outliers are still gated against the fix's own covariance. 0: fixes are independent (r_l). 100 s: the
    # simulator's Gauss-Markov bias; stationary receivers' error autocorrelation bends near a minute and
    # keeps a tail of several.
    gps_error_correlation_s: Annotated[float, Field(ge=0, le=3600)] = 100.0
    # How each fused fix's variance is found. "learned" (core/gps_model.py): white + Gauss-Markov error whose
    # sigmas and time constant a bank of filters over a grid of hypotheses learns online from the fixes
    # against dead reckoning; the fix's own covariance is then used only to gate outliers.
    # "fixed": the fix's own covariance scaled by gps_error_correlation_s as above, or, when
    # gps_bias_sigma_m is set, gps_white_sigma_m^2 + gps_bias_sigma_m^2 (1 + rho) / (1 - rho) per axis
    # (a known receiver: the benchmark's oracle).
    gps_error_model: Literal["learned", "fixed"] = "learned"
    gps_white_sigma_m: Annotated[float, Field(ge=0, le=100)] = 0.0
    gps_bias_sigma_m: Annotated[float, Field(ge=0, le=100)] | None = None
    # "fixed" with gps_bias_sigma_m: the dead reckoning's drift (a random walk, m^2/s per axis) it assumes
    odometry_drift_m2_per_s: Annotated[float, Field(gt=0, le=10)] = 0.004
    # The published map estimate takes each fused fix's correction in over this time constant instead of at
    # once (the filter itself is not delayed): at 1 Hz a 2.5 m white receiver's corrections otherwise add a
    # quarter to the map track's length in steps. 0: publish the filter's position as it is.
    gps_smoothing_s: Annotated[float, Field(ge=0, le=60)] = 2.0
    # GPS refused for this long in a row while the fixes of that time agree with one another on where the robot
    # is: the map filter dead reckons on a wrong position it is sure of (a wrong datum, a drift while GPS was
    # out), and its gate would refuse every fix forever. Its position is re-seeded from those fixes. 0: never.
    reseed_after_s: Annotated[float, Field(ge=0, le=3600)] = 10.0
    # Heading alignment from motion (core/yaw_align.py), for a map-frame configuration that fuses an IMU's
    # absolute yaw and has no configured datum: the offset from the IMU's yaw to ENU is fitted from how the
    # fixes move against odometry over the last heading_window_m of travel, and added to the IMU yaw the map
    # filter fuses, so the map frame is ENU whatever the compass says. Until the offset is known no fix is
    # fused (the map is published, marked unaligned). declination + yaw_offset is the prior; false: taken as
    # true (navsat_transform).
    align_heading: bool = True
    # declination + yaw_offset as a prior: right to within heading_prior_sigma_rad with this probability,
    # else any angle (a phone mounted any way round); a fit that agrees with it is averaged with it, one that
    # does not ignores it. 1: taken as true, the map aligned from the start (navsat_transform).
    heading_prior_probability: Annotated[float, Field(ge=0, le=1)] = 0.5
    # A phone's rotation vector, when it is right, is good to a few degrees (the simulator's: 2 degrees).
    heading_prior_sigma_rad: Annotated[float, Field(gt=0, le=10)] = 0.05
    # The fit's window of travelled distance: longer averages more GPS error, shorter follows a drifting
    # compass faster (40 m at 0.4 m/s: under two minutes, where 1 deg/min of drift is under 2 degrees).
    heading_window_m: Annotated[float, Field(gt=0, le=1000)] = 40.0
    # Travel in the window before the fit may decide, and the offset's sigma at which it is taken as known.
    heading_min_distance_m: Annotated[float, Field(ge=0, le=1000)] = 25.0
    heading_aligned_sigma_rad: Annotated[float, Field(gt=0, le=1)] = 0.05


class FusionConfig(Section):
    local: str = "wheel+imu"  # the configuration published on fusion/local (and the state document's odom)
    global_name: str = Field(default="wheel+imu+gps", alias="global")  # published on fusion/global
    gravitational_acceleration_mps2: Positive = 9.80665
    # A sensor refused for longer than this in a row (from its last fused measurement to its last refused one)
    # is reported once per streak: a warning in the log and a line in the state document.
    rejected_warning_s: Annotated[float, Field(gt=0, le=3600)] = 10.0
    # The live daemon holds measurements back by the sensors' observed arrival latency (their 95th
    # percentile), at most this long, so late ones are fused in time order instead of rewinding the filter;
    # the published estimate is predicted to now. 0: fuse on arrival (rewind every late measurement).
    live_lag_max_s: Annotated[float, Field(ge=0, le=1)] = 0.0
    navsat: NavsatConfig = Field(default_factory=_table)
    configs: dict[str, FusionFilterConfig] = Field(default_factory=_default_fusion_configs)

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True, populate_by_name=True,
                              serialize_by_alias=True)

    @model_validator(mode="after")
    def _names_exist(self) -> Self:
        names = ", ".join(sorted(self.configs))
        if self.local not in self.configs:
            raise ValueError(f"local = {self.local!r} is not a configuration (have: {names})")
        if self.configs[self.local].world_frame != "odom":
            raise ValueError(f"local = {self.local!r} must have world_frame = \"odom\"")
        if self.global_name and self.global_name not in self.configs:
            raise ValueError(f"global = {self.global_name!r} is not a configuration (have: {names})")
        return self


class ReplayConfig(Section):
    # ROS bag topic -> roverd topic (bag/odom for nav_msgs/Odometry, phone/imu, phone/gps); empty: each
    # supported message type found on exactly one bag topic is taken.
    topic_map: dict[str, Literal["bag/odom", "phone/imu", "phone/gps"]] = {}
    # processes the fusion configurations are split over (0: one per CPU, at most one per configuration)
    jobs: Annotated[int, Field(ge=0, le=64)] = 0


class RecordConfig(Section):
    directory: str = "recordings"  # where API/page-started recordings go (systemd: /var/lib/roverd)
    flush_interval_s: Annotated[float, Field(gt=0, le=10)] = 0.5
    chunk_size_kb: Annotated[int, Field(ge=4, le=65536)] = 64
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    rotate_mb: Positive | None = None
    rotate_s: Positive | None = None


class ApiConfig(Section):
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8080
    token: str | None = None
    token_file: str | None = None  # None: roverd.apitoken.state_directory() / "token"
    allowed_origins: list[str] = []  # pydantic copies a mutable default for each instance
    state_rate_hz: Annotated[float, Field(gt=0, le=30)] = 20.0
    max_body_bytes: Annotated[int, Field(ge=64, le=1 << 20)] = 4096
    cmd_rate_limit_hz: Annotated[float, Field(gt=0, le=1000)] = 60.0
    ws_heartbeat_s: Annotated[float, Field(gt=0, le=10)] = 0.5
    ws_lag_close_s: Annotated[float, Field(gt=0, le=60)] = 5.0
    ws_max_per_client: Annotated[int, Field(ge=1, le=1000)] = 4
    ws_max_total: Annotated[int, Field(ge=1, le=10000)] = 16
    idle_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 10.0
    body_timeout_s: Annotated[float, Field(gt=0, le=300)] = 5.0


class MdnsConfig(Section):
    advertise: bool = True
    name: str | None = Field(default=None, min_length=1, max_length=63)  # None: "roverd on HOSTNAME"
    browse_s: Annotated[float, Field(gt=0, le=30)] = 2.0


class HostConfig(Section):
    """The computer roverd runs on: its battery (the laptop riding the rover), read from Linux's power supplies."""

    power_supply_dir: str = Field(default="/sys/class/power_supply", min_length=1, max_length=4096)
    power_poll_s: Annotated[float, Field(ge=1, le=3600)] = 10.0
    battery_warn_pct: Annotated[float, Field(ge=0, le=100)] = 15.0


class SimConfig(Section):
    seed: int = 1
    speed_factor: Annotated[float, Field(gt=0, le=1000)] = 1.0
    world: str = "parking_lot"
    # Unset: the world file's own datum and declination (the parking lot's is in Sarasota, FL).
    datum_lat_deg: Annotated[float, Field(ge=-90, le=90)] | None = None
    datum_lon_deg: Annotated[float, Field(ge=-180, le=180)] | None = None
    datum_alt_m: float | None = None
    magnetic_declination_deg: Annotated[float, Field(ge=-180, le=180)] | None = None
    true_skid_multiplier: Annotated[float, Field(ge=1, le=3)] = 1.6
    # The simulated rover's true build, a little off the nominal geometry so that calibration has work to do:
    # geometric track as tape-measured (the same as geometry.track_m), and rolling diameters per side that give
    # 517.2 and 522.2 counts per metre instead of the nominal 527.4 (-1.9 %, -1.0 %).
    track_m: Annotated[float, Field(gt=0, le=2)] = 0.255
    left_wheel_diameter_m: Annotated[float, Field(gt=0, le=1)] = 0.1231
    right_wheel_diameter_m: Annotated[float, Field(gt=0, le=1)] = 0.1219
    start_battery_v: Annotated[float, Field(ge=6.0, le=8.4)] = 8.4  # 2S Li-ion: 8.4 full, 7.0 sagged
    # Both encoder counters when the simulated board first boots (a reset restarts them at 0); set near 2^31
    # to exercise the int32 wrap.
    encoder_start_counts: Annotated[int, Field(ge=-(2**31), lt=2**31)] = 0
    air_temperature_c: Annotated[float, Field(ge=-40, le=60)] = 20.0
    battery_run_time_s: Positive = 3600.0
    noise: bool = True
    # The simulated phone app's sampling rate, as set in the app. Each sensor keeps its own phase and jitter
    # at that rate (roverd.sim.phone.PhoneTiming); SensorServer's own default is 5 Hz.
    phone_rate_hz: Annotated[float, Field(gt=0, le=200)] = 50.0
    # The phone's compass: an offset of its yaw from the true one (a phone mounted sideways, motors next to
    # it) and a steady drift of that offset; the IMU yaw is true yaw + offset + drift * t.
    compass_offset_deg: Annotated[float, Field(ge=-360, le=360)] = 0.0
    compass_drift_deg_per_min: Annotated[float, Field(ge=-60, le=60)] = 0.0
    gps_rate_hz: Annotated[float, Field(gt=0, le=20)] = 1.0  # phone GPS fixes per second
    # Miswiring of the simulated rover, for learning and testing `roverd calibrate motors`: a motor wired
    # backwards to the Sabertooth, an encoder whose channels A and B are swapped.
    left_motor_reversed: bool = False
    right_motor_reversed: bool = False
    left_encoder_reversed: bool = False
    right_encoder_reversed: bool = False
    # The simulated GPS's error family (roverd.sim.sensors.GPS_PRESETS): "white" (2.5 m white, 0.3 m bias),
    # "bias" (2 m white, a 1.5 m Gauss-Markov bias with tau 100 s) or "neo-m8n" (the stationary u-blox log's
    # errors: 0.02 m white, 2.2 m wandering with tau 60 s).
    gps_preset: Literal["white", "bias", "neo-m8n"] = "bias"


class ShutdownConfig(Section):
    refuse_timeout_s: Positive = 0.2
    stop_motors_timeout_s: Positive = 0.6
    close_websockets_timeout_s: Positive = 0.5
    cancel_timeout_s: Positive = 0.5
    close_ports_timeout_s: Positive = 0.3


class LogConfig(Section):
    level: Literal["debug", "info", "warning", "error"] = "info"


class Config(Section):
    """The whole configuration of one daemon."""

    arduino: ArduinoConfig = Field(default_factory=_table)
    phone: PhoneConfig = Field(default_factory=_table)
    geometry: GeometryConfig = Field(default_factory=_table)
    odometry: OdometryConfig = Field(default_factory=_table)
    drive: DriveConfig = Field(default_factory=_table)
    sonar: SonarConfig = Field(default_factory=_table)
    fusion: FusionConfig = Field(default_factory=_table)
    record: RecordConfig = Field(default_factory=_table)
    replay: ReplayConfig = Field(default_factory=_table)
    api: ApiConfig = Field(default_factory=_table)
    mdns: MdnsConfig = Field(default_factory=_table)
    host: HostConfig = Field(default_factory=_table)
    sim: SimConfig = Field(default_factory=_table)
    shutdown: ShutdownConfig = Field(default_factory=_table)
    log: LogConfig = Field(default_factory=_table)

    @model_validator(mode="after")
    def _wheels_stop_after_the_watchdog(self) -> Self:
        # Taking the rover to be at rest while the firmware may still drive its motors would be wrong.
        watchdog_s = self.arduino.motor_timeout_ms / 1000.0
        for name, fc in self.fusion.configs.items():
            for sensor, sc in fc.sensors.items():
                if fc.stop_when_wheels_silent and sc.source == "odom/wheel" and sc.silence_s < watchdog_s:
                    raise ValueError(
                        f"fusion.configs.{name}.sensors.{sensor}.silent_after_s = {sc.silence_s} is shorter than "
                        f"arduino.motor_timeout_ms ({self.arduino.motor_timeout_ms} ms): the motors may still run")
        return self


class ConfigError(Exception):
    """The configuration is invalid; `lines` holds one human-readable line per problem."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__("\n".join(lines))
        self.lines = lines


def _lookup(data: Any, loc: tuple[int | str, ...]) -> Any:
    node = data
    for part in loc:
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def _allowed_keys(loc: tuple[int | str, ...]) -> list[str]:
    """The keys the table at loc[:-1] may hold (a table of named tables, like fusion.configs, is stepped through)."""
    model: type[BaseModel] = Config
    parts = iter(loc[:-1])
    for part in parts:
        field = model.model_fields.get(str(part))
        ann = field.annotation if field else None
        if typing.get_origin(ann) is dict:
            ann = typing.get_args(ann)[1]
            if next(parts, None) is None:  # the table of named tables itself: any name is allowed
                return []
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            model = ann
        else:
            return []
    return sorted(model.model_fields)


# Values and keys in error lines are shown shortened and depth-limited: a file's value may be a 4,000-digit
# number or an array nested hundreds deep (whose plain repr() itself overflows the stack).
_SHOW = reprlib.Repr()
_SHOW.maxlevel, _SHOW.maxstring, _SHOW.maxother, _SHOW.maxlong, _SHOW.maxlist = 2, 80, 80, 40, 6
_MAX_KEY_CHARS = 120

# Enough of TOML's key syntax to find the line that sets a key: [table] / [[array]] headers and `a.b = ...`.
_KEY = r"""(?:[A-Za-z0-9_-]+|"(?:[^"\\\n]|\\.)*"|'[^'\n]*')"""
_DOTTED = rf"{_KEY}(?:[ \t]*\.[ \t]*{_KEY})*"
_HEADER = re.compile(rf"[ \t]*\[\[?[ \t]*({_DOTTED})[ \t]*\]\]?[ \t]*(?:#.*)?$")
_ASSIGN = re.compile(rf"[ \t]*({_DOTTED})[ \t]*=")
_KEY_PART = re.compile(_KEY)


def _key_parts(dotted: str) -> tuple[str, ...]:
    return tuple(k[1:-1] if k[0] in "\"'" else k for k in _KEY_PART.findall(dotted))


def key_lines(text: str) -> dict[tuple[str, ...], int]:
    """Where a TOML text first names each table and key: key path -> line number (1-based).

    A dotted key (`arduino.port = ...`, `[fusion.configs.wheel]`) also names each table on its way.
    """
    found: dict[tuple[str, ...], int] = {}
    table: tuple[str, ...] = ()
    for number, line in enumerate(text.split("\n"), 1):
        if m := _HEADER.match(line):
            table = _key_parts(m.group(1))
            path = table
        elif m := _ASSIGN.match(line):
            path = table + _key_parts(m.group(1))
        else:
            continue
        for end in range(1, len(path) + 1):
            found.setdefault(path[:end], number)
    return found


_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z0-9_]+)*")


def _line_of(loc: tuple[int | str, ...], lines: dict[tuple[str, ...], int], msg: str = "",
             check: bool = False) -> int | None:
    """The line of the key at loc (for a check: of a key its message names), else of the nearest table."""
    path = tuple(p for p in loc if isinstance(p, str))
    # A check across keys fails at the section (or the whole config) that holds them; its message names the
    # key to blame ("sweep_min_deg (100) must be <= ..."), relative to that section or from the top.
    for word in _WORD.findall(msg) if check else ():
        parts = tuple(word.split("."))
        for candidate in (path + parts, parts):
            if candidate in lines:
                return lines[candidate]
    while path:
        if path in lines:
            return lines[path]
        path = path[:-1]
    return None


def format_errors(err: ValidationError, data: dict[str, Any], text: str | None = None) -> list[str]:
    """One line per error: dotted key, the bad value and what is allowed (and its line, given the text)."""
    lines = []
    where = key_lines(text) if text is not None else {}
    for e in err.errors():
        loc = tuple(e["loc"])
        key = ".".join(str(p) for p in loc) or "(top level)"
        if len(key) > _MAX_KEY_CHARS:
            key = key[:_MAX_KEY_CHARS] + "..."
        value = e.get("input", _lookup(data, loc))
        if e["type"] == "extra_forbidden":
            allowed = ", ".join(_allowed_keys(loc))
            line = f"{key} = {_SHOW.repr(value)}: unknown key (allowed here: {allowed})"
        elif e["type"] == "value_error" and isinstance(value, dict):
            # a check across keys: its message names the keys, relative to the section (or from the top)
            msg = e["msg"].removeprefix("Value error, ")
            line = msg if not loc else f"{key}: {msg}"
        else:
            shown = _SHOW.repr(value)
            line = f"{key} = {shown}: {e['msg']}"
        number = _line_of(loc, where, e["msg"], check=e["type"] == "value_error")
        lines.append(line if number is None else f"{line} (line {number})")
    return lines


def parse(data: dict[str, Any], text: str | None = None) -> Config:
    """Validate a config mapping (read from text, if given: errors then name lines); raises ConfigError."""
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_errors(err, data, text)) from None
    except RecursionError:
        raise ConfigError(["(top level): values nested too deeply"]) from None


def _apply_overrides(data: dict[str, Any], overrides: dict[str, Any]) -> None:
    for dotted, value in overrides.items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                child = node[part] = {}
            node = child
        node[leaf] = value


# A config is a few KB. The cap bounds what a wrong path costs: /dev/zero or a multi-GB log is refused after
# reading one MiB, where read_text() would read until memory ran out.
MAX_FILE_BYTES = 1 << 20
_BOM = b"\xef\xbb\xbf"


def _read_capped(path: str | Path) -> bytes:
    """At most MAX_FILE_BYTES of the file (regular or not); ConfigError if it cannot be read or is longer."""
    try:
        with open(path, "rb") as fp:
            raw = fp.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError([f"{path}: cannot read: {exc.strerror or exc}"]) from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError([f"{path}: longer than {MAX_FILE_BYTES} bytes: not a roverd config file"])
    return raw


def _decode(path: str | Path, raw: bytes) -> str:
    """The file's text: UTF-8, as TOML requires, with an optional BOM (Windows editors write one)."""
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise ConfigError([f"{path}: line 1: UTF-16 text; TOML is UTF-8 (save the file as UTF-8)"])
    raw = raw.removeprefix(_BOM)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        column = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(
            [f"{path}: line {line}, column {column}: byte 0x{raw[exc.start]:02x} is not UTF-8 text (TOML is UTF-8)"]
        ) from None


# tomllib's time grows with the square of a dotted key's length (it extends a tuple part by part): a 200 KB
# `x.a.a.a... = 1` takes minutes and gigabytes, in a table header or an inline table alike. The deepest key
# roverd has is fusion.configs.NAME.sensors.NAME.mounting.x_m (7 parts). The search is linear: a match
# starts only where a key can start, and its parts never backtrack (atomic groups).
MAX_KEY_PARTS = 32
_ATOMIC_KEY = r"""(?>[A-Za-z0-9_-]+|"(?:[^"\\\n]|\\.)*+"|'[^'\n]*+')"""
_LONG_KEY = re.compile(rf"""(?<![A-Za-z0-9_\-"'])(?:{_ATOMIC_KEY}[ \t]*+\.[ \t]*+){{{MAX_KEY_PARTS}}}""")


def _parse_toml(path: str | Path, text: str) -> dict[str, Any]:
    """The TOML document; every way tomllib can fail becomes a ConfigError."""
    if long_key := _LONG_KEY.search(text):
        number = text.count("\n", 0, long_key.start()) + 1
        raise ConfigError([f"{path}: line {number}: a dotted key of more than {MAX_KEY_PARTS} parts"])
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:  # its message names the line and column
        raise ConfigError([f"{path}: not valid TOML: {exc}"]) from None
    except RecursionError:
        raise ConfigError([f"{path}: not valid TOML: arrays or inline tables nested too deeply"]) from None
    except ValueError as exc:
        # Python refuses to convert integers of more than sys.get_int_max_str_digits() digits.
        digits = re.search(r"[0-9_]{1000,}", text)
        at = f" (line {text.count(chr(10), 0, digits.start()) + 1})" if digits else ""
        raise ConfigError([f"{path}: not valid TOML{at}: {str(exc).split(';')[0]}"]) from None


def load(
    path: str | Path | None,
    env: dict[str, str] | None = None,
    overrides: dict[str, Any] | None = None,
) -> Config:
    """Load a TOML file (None: the defaults), apply dotted-key overrides (command line) and ROVERD_TOKEN."""
    env = dict(os.environ) if env is None else env
    data: dict[str, Any] = {}
    text: str | None = None
    if path is not None:
        text = _decode(path, _read_capped(path))
        data = _parse_toml(path, text)
    if overrides:
        _apply_overrides(data, overrides)
    config = parse(data, text)
    token = env.get("ROVERD_TOKEN")
    if token:
        config = config.model_copy(update={"api": config.api.model_copy(update={"token": token})})
    return config


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_drop_none(v) for v in value]
    return value


def to_toml(config: Config, hide_secrets: bool = True) -> str:
    """The effective configuration as TOML (keys left unset, like an absent token, are omitted)."""
    data = config.model_dump(mode="json")
    if hide_secrets and data["api"].get("token"):
        data["api"]["token"] = "********"
    return tomli_w.dumps(_drop_none(data))
