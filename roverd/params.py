"""The one place where the pydantic config becomes the plain parameter dataclasses of roverd.core."""

from __future__ import annotations

import math

from roverd.config import Config
from roverd.core.kinematics import DriveGeometry
from roverd.core.limits import SpeedLimits
from roverd.core.odometry import OdometryParams
from roverd.core.pid import PidGains
from roverd.core.sonar import SonarParams


def drive_geometry(cfg: Config) -> DriveGeometry:
    """Track, skid multiplier and wheel size."""
    g = cfg.geometry
    return DriveGeometry(track_m=g.track_m, skid_multiplier=g.skid_multiplier, wheel_diameter_m=g.wheel_diameter_m)


def odometry(cfg: Config) -> OdometryParams:
    """Odometry calibration: per-wheel ticks per metre (nominal unless calibrated)."""
    g, o = cfg.geometry, cfg.odometry
    return OdometryParams(geometry=drive_geometry(cfg), left_ticks_per_m=g.ticks_per_m("left"),
                          right_ticks_per_m=g.ticks_per_m("right"), velocity_window_s=o.velocity_window_s,
                          var_vx_floor=o.var_vx_floor, var_vx_per_mps=o.var_vx_per_mps,
                          var_vyaw_floor=o.var_vyaw_floor, var_vyaw_per_rps=o.var_vyaw_per_rps,
                          var_wheel_per_m=o.var_wheel_per_m)


def pid(cfg: Config) -> PidGains:
    """Per-wheel velocity PID gains."""
    p = cfg.drive.pid
    # The PID's reference model includes the odometry's velocity window: they must be the same number.
    return PidGains(kff=p.kff, kp=p.kp, ki=p.ki, kd=p.kd, derivative_tau_s=p.derivative_tau_s,
                    reference_tau_s=p.reference_tau_s, measurement_lag_s=p.measurement_lag_s,
                    measurement_window_s=cfg.odometry.velocity_window_s, deadband=p.deadband,
                    output_limit=p.output_limit)


def linear_limits(cfg: Config) -> SpeedLimits:
    """Velocity/acceleration/jerk limits on the linear speed."""
    d = cfg.drive
    return SpeedLimits(max_velocity=d.max_linear_mps, max_acceleration=d.max_linear_accel_mps2,
                       max_jerk=d.max_linear_jerk_mps3)


def angular_limits(cfg: Config) -> SpeedLimits:
    """Velocity/acceleration/jerk limits on the turn rate."""
    d = cfg.drive
    return SpeedLimits(max_velocity=d.max_angular_rps, max_acceleration=d.max_angular_accel_rps2,
                       max_jerk=d.max_angular_jerk_rps3)


def sonar(cfg: Config) -> SonarParams:
    """Sonar conversion and mounting."""
    s = cfg.sonar
    return SonarParams(temperature_c=s.temperature_c, min_range_m=s.min_range_m, max_range_m=s.max_range_m,
                       servo_offset_deg=s.servo_offset_deg, servo_direction=s.servo_direction,
                       mount_x_m=s.mount_x_m, mount_y_m=s.mount_y_m)


def cone_half_angle_rad(cfg: Config) -> float:
    """The obstacle-hold cone's half angle, rad."""
    return math.radians(cfg.sonar.cone_half_angle_deg)
