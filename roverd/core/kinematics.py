"""Skid-steer kinematics: twist <-> wheel speeds and exact-arc pose integration (REP-103, SI units).

A skid-steer base turns by scrubbing its wheels sideways, so it rotates less than a differential drive of the
same geometric track would: model it as a differential drive with an effective track b = track x multiplier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Below this |dyaw/2| (rad) sin(u)/u is taken from its series: the direct quotient loses digits as u -> 0.
_SINC_SERIES_BELOW = 1e-4


@dataclass(frozen=True, slots=True)
class DriveGeometry:
    """Wheel and track geometry of the base; skid_multiplier comes from `roverd calibrate track`."""

    track_m: float = 0.254  # lateral distance between left and right wheel centres (measure it)
    skid_multiplier: float = 1.0  # effective / geometric track; skid-steer peers calibrate to 1.5-1.9
    wheel_diameter_m: float = 0.1207  # 4.75 in Lynxmotion A4WD1 wheel
    motor_max_rpm: float = 200.0  # no-load speed of the gear motors at a full battery

    def __post_init__(self) -> None:
        if not (self.track_m > 0 and self.skid_multiplier > 0 and self.wheel_diameter_m > 0):
            raise ValueError("track_m, skid_multiplier and wheel_diameter_m must be > 0")
        if not self.motor_max_rpm > 0:
            raise ValueError("motor_max_rpm must be > 0")

    @property
    def effective_track_m(self) -> float:
        """Track of the equivalent differential drive, m."""
        return self.track_m * self.skid_multiplier

    @property
    def wheel_circumference_m(self) -> float:
        """Distance rolled per wheel revolution, m."""
        return math.pi * self.wheel_diameter_m

    @property
    def max_wheel_mps(self) -> float:
        """Wheel surface speed at motor_max_rpm, m/s."""
        return self.motor_max_rpm / 60.0 * self.wheel_circumference_m


def twist_to_wheels(linear_mps: float, angular_rps: float, geometry: DriveGeometry) -> tuple[float, float]:
    """Body twist (v m/s, w rad/s) to (left, right) wheel surface speeds, m/s."""
    # L = v - w b / 2, R = v + w b / 2
    half_b = 0.5 * geometry.effective_track_m
    return linear_mps - angular_rps * half_b, linear_mps + angular_rps * half_b


def wheels_to_twist(left_mps: float, right_mps: float, geometry: DriveGeometry) -> tuple[float, float]:
    """(left, right) wheel surface speeds, m/s, to body twist (v m/s, w rad/s)."""
    # v = (L + R) / 2, w = (R - L) / b
    return 0.5 * (left_mps + right_mps), (right_mps - left_mps) / geometry.effective_track_m


def wheel_distances_to_delta(left_m: float, right_m: float, geometry: DriveGeometry) -> tuple[float, float]:
    """Distances rolled by each wheel, m, to (ds m along the arc, dyaw rad)."""
    return wheels_to_twist(left_m, right_m, geometry)


def scale_to_wheel_limit(left_mps: float, right_mps: float, max_mps: float) -> tuple[float, float]:
    """Scale both wheel speeds, m/s, by one factor so neither exceeds max_mps; the path curvature is kept."""
    peak = max(abs(left_mps), abs(right_mps))
    if peak <= max_mps or peak == 0.0:
        return left_mps, right_mps
    k = max_mps / peak
    return left_mps * k, right_mps * k


def wrap_angle(angle_rad: float) -> float:
    """Angle wrapped to [-pi, pi), rad."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def sinc_half(dyaw_rad: float) -> float:
    """sin(dyaw/2) / (dyaw/2), the chord-to-arc ratio of a turn of dyaw rad; smooth through 0."""
    u = 0.5 * dyaw_rad
    if abs(u) < _SINC_SERIES_BELOW:
        # sin(u)/u = 1 - u^2/6 + O(u^4); the dropped term is < 1e-17 here.
        return 1.0 - u * u / 6.0
    return math.sin(u) / u


def integrate_pose(x_m: float, y_m: float, yaw_rad: float, ds_m: float, dyaw_rad: float) -> tuple[float, float, float]:
    """Pose (x m, y m, yaw rad) after moving ds m along a circular arc that turns dyaw rad; yaw wrapped."""
    # The chord of the arc has length ds * sin(dyaw/2)/(dyaw/2) and points along yaw + dyaw/2; this equals
    # x += R (sin(yaw + dyaw) - sin(yaw)) with R = ds / dyaw, without dividing by dyaw.
    chord_m = ds_m * sinc_half(dyaw_rad)
    heading = yaw_rad + 0.5 * dyaw_rad
    return (
        x_m + chord_m * math.cos(heading),
        y_m + chord_m * math.sin(heading),
        wrap_angle(yaw_rad + dyaw_rad),
    )
