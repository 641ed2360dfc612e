"""PING))) sonar on a panning servo: echo time to range, servo angle to bearing, sweeps to scans, stop distance.

Ranges follow REP-117: +inf means nothing in range (no echo, or beyond the maximum), -inf means something closer
than the sensor can measure; never 0, which a consumer would read as an obstacle touching the sensor.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

# (bearing rad in base_link, range m, t s): one ping, as in messages.SonarScan.points
Ping = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class SonarParams:
    """Sensor limits, air temperature and the servo's mounting on the chassis."""

    temperature_c: float = 20.0
    min_range_m: float = 0.02
    max_range_m: float = 3.0
    servo_ahead_deg: float = 90.0  # servo angle that looks along base_link +x
    servo_offset_deg: float = 0.0  # added to the servo angle before conversion (horn mounting error)
    servo_direction: int = 1  # +1: a larger servo angle looks further left (counter-clockwise from above)
    mount_x_m: float = 0.0  # servo axis in base_link
    mount_y_m: float = 0.0
    sensor_radius_m: float = 0.0  # from the servo axis to the transducer face, along the beam

    def __post_init__(self) -> None:
        if not 0.0 < self.min_range_m < self.max_range_m:
            raise ValueError("need 0 < min_range_m < max_range_m")
        if self.servo_direction not in (1, -1):
            raise ValueError("servo_direction must be +1 or -1")


def speed_of_sound_mps(temperature_c: float) -> float:
    """Speed of sound in air at temperature_c, deg C: C = 331.5 + 0.6 T, m/s."""
    return 331.5 + 0.6 * temperature_c


def echo_to_range_m(echo_us: float, params: SonarParams) -> float:
    """Round-trip echo time, us (0 = no echo), to range from the transducer, m; +-inf outside the limits."""
    if echo_us <= 0:
        return math.inf
    # The echo pulse lasts for the round trip, so the distance is half of C x t.
    r = 0.5 * speed_of_sound_mps(params.temperature_c) * echo_us * 1e-6
    if r > params.max_range_m:
        return math.inf
    if r < params.min_range_m:
        return -math.inf
    return r


def servo_to_bearing_rad(angle_deg: float, params: SonarParams) -> float:
    """Servo angle, deg (0 = right, 90 = ahead, 180 = left), to the beam's bearing in base_link, rad."""
    return params.servo_direction * math.radians(angle_deg + params.servo_offset_deg - params.servo_ahead_deg)


def point_in_base(bearing_rad: float, range_m: float, params: SonarParams) -> tuple[float, float] | None:
    """The echo's (x, y) in base_link, m, or None when the range is not finite."""
    if not math.isfinite(range_m):
        return None
    d = params.sensor_radius_m + range_m
    return params.mount_x_m + d * math.cos(bearing_rad), params.mount_y_m + d * math.sin(bearing_rad)


def base_to_odom(point_xy_m: tuple[float, float], x_m: float, y_m: float, yaw_rad: float) -> tuple[float, float]:
    """A base_link point, m, to the odom frame given the base's pose (x m, y m, yaw rad) in odom."""
    px, py = point_xy_m
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return x_m + c * px - s * py, y_m + s * px + c * py


def stop_distance_m(speed_mps: float, margin_m: float, reaction_s: float, max_decel_mps2: float) -> float:
    """Range needed to stop from a forward speed: d0 + v t_react + v^2 / (2 a_max), m; d0 when not forward."""
    if not max_decel_mps2 > 0.0:
        raise ValueError("max_decel_mps2 must be > 0")
    v = max(speed_mps, 0.0)
    return margin_m + v * reaction_s + v * v / (2.0 * max_decel_mps2)


def forward_cone_blocked(scan_points: Iterable[Sequence[float]], half_angle_rad: float, stop_distance: float) -> bool:
    """True if any (bearing rad, range m, ...) point within +-half_angle_rad of ahead is closer than stop_distance, m.

    -inf (too close to measure) blocks; +inf (nothing in range) and NaN do not.
    """
    for point in scan_points:
        bearing, range_m = point[0], point[1]
        if abs(bearing) <= half_angle_rad and range_m < stop_distance:
            return True
    return False


class ScanAssembler:
    """Collects pings into sweeps; a reversal of the sweep direction (or a wrap back) completes a scan.

    A sweep fixed at one angle never completes; read `current` for it.
    """

    def __init__(self, params: SonarParams, max_gap_s: float = 2.0) -> None:
        self.params = params
        self.max_gap_s = max_gap_s  # a longer silence drops the sweep in progress
        self._current: list[Ping] = []
        self._last_angle: float | None = None
        self._last_t = -math.inf
        self._direction = 0  # +1 increasing servo angle, -1 decreasing, 0 not known yet
        self.last_scan: tuple[Ping, ...] = ()

    @property
    def current(self) -> tuple[Ping, ...]:
        """The pings of the sweep in progress."""
        return tuple(self._current)

    def add(self, t: float, angle_deg: float, range_m: float) -> tuple[Ping, ...] | None:
        """Add one ping at time t, s; returns the completed scan when this ping starts a new sweep."""
        completed: tuple[Ping, ...] | None = None
        if t - self._last_t > self.max_gap_s:
            self._current, self._last_angle, self._direction = [], None, 0
        if self._last_angle is not None:
            step = angle_deg - self._last_angle
            direction = (step > 0) - (step < 0)
            if direction != 0 and self._direction != 0 and direction != self._direction:
                # The servo turned round (or jumped back to the start): the sweep is complete. The new
                # sweep's direction is set by its own next step, so a wrap is not taken for a second turn.
                completed = tuple(self._current)
                self.last_scan = completed
                self._current = []
                self._direction = 0
            elif direction != 0:
                self._direction = direction
        self._current.append((servo_to_bearing_rad(angle_deg, self.params), range_m, t))
        self._last_angle = angle_deg
        self._last_t = t
        return completed


# (x m, y m, yaw rad) of base_link in the odom frame
Pose = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Remembered:
    """One echo kept by ObstacleMemory: where it was in the odom frame, m, and when a ping last showed it, s."""

    x_m: float
    y_m: float
    t: float


class ObstacleMemory:
    """Echoes kept in the odom frame, one per look of the sweep, until the sweep looks at that bearing again.

    A PING))) reports the nearest reflector anywhere inside its beam, so one echo only says "something at this
    range, within a beam half-width of the axis"; it is kept at the axis. A later ping speaks for every kept
    echo whose bearing from the sensor (seen from where the rover is now) lies within `look_half_angle_rad` of
    its own axis: those are replaced by what it measured (nothing, for no echo). Kept narrower than the beam,
    that tolerance makes "looked again and found it gone" mean that the new beam covered nearly all of where
    the old reflector could have been. A reflector at the edge of one beam was also seen by the looks nearer
    to it, whose echoes stay, so one look past it (or a dropped echo) does not forget it.

    An echo is also forgotten once the servo can no longer point at it or it is beyond the sensor's range
    (nothing could confirm or clear it), and after `timeout_s` without a look that showed it again.
    """

    def __init__(self, params: SonarParams, timeout_s: float, max_points: int = 720) -> None:
        if not timeout_s > 0.0 or max_points < 1:
            raise ValueError("need timeout_s > 0 and max_points >= 1")
        self.params = params
        self.timeout_s = timeout_s
        self.max_points = max_points  # a bound on the work per ping whatever the sweep does
        ends = (servo_to_bearing_rad(0.0, params), servo_to_bearing_rad(180.0, params))
        self._reach = (min(ends), max(ends))  # bearings the servo can point at, rad
        self._points: list[Remembered] = []

    @property
    def points(self) -> tuple[Remembered, ...]:
        """The kept echoes, oldest look first."""
        return tuple(self._points)

    def sensor_pose(self, pose: Pose) -> Pose:
        """The servo axis in the odom frame (x m, y m, yaw rad) for a base_link pose in odom."""
        sx, sy = base_to_odom((self.params.mount_x_m, self.params.mount_y_m), *pose)
        return sx, sy, pose[2]

    def polar(self, pose: Pose) -> list[tuple[float, float, Remembered]]:
        """Each kept echo as (bearing rad in base_link, range m from the transducer, echo) seen from pose."""
        sx, sy, yaw = self.sensor_pose(pose)
        out = []
        for p in self._points:
            dx, dy = p.x_m - sx, p.y_m - sy
            bearing = math.remainder(math.atan2(dy, dx) - yaw, math.tau)
            out.append((bearing, math.hypot(dx, dy) - self.params.sensor_radius_m, p))
        return out

    def observe(self, t: float, bearing_rad: float, range_m: float, pose: Pose, look_half_angle_rad: float) -> None:
        """Take one ping at time t, s (bearing rad, range m, REP-117) made from pose; forget what it no longer sees."""
        if math.isnan(range_m):
            return  # not a measurement: it neither shows nor clears anything
        kept = [p for b, _r, p in self.polar(pose)
                if abs(math.remainder(b - bearing_rad, math.tau)) > look_half_angle_rad]
        # -inf (closer than measurable) is kept at the minimum range: something is at least that close.
        shown = self.params.min_range_m if range_m == -math.inf else range_m
        point = point_in_base(bearing_rad, shown, self.params)
        if point is not None:
            x, y = base_to_odom(point, *pose)
            kept.append(Remembered(x, y, t))
        self._points = kept[-self.max_points:]

    def expire(self, t: float, pose: Pose) -> None:
        """Forget echoes not shown again for timeout_s, out of the servo's reach, or beyond the range limit."""
        lo, hi = self._reach
        self._points = [p for b, r, p in self.polar(pose)
                        if t - p.t <= self.timeout_s and lo <= b <= hi and r <= self.params.max_range_m]

    def nearest_in_cone(self, pose: Pose, half_angle_rad: float) -> float:
        """Range, m, from the transducer to the nearest kept echo within +-half_angle_rad of ahead; inf if none."""
        return min((r for b, r, _p in self.polar(pose) if abs(b) <= half_angle_rad), default=math.inf)


def next_hold(nearest_m: float, stop_m: float, held_stop_m: float | None, hysteresis_m: float) -> float | None:
    """The obstacle hold after one update: None (forward allowed) or the stop distance it holds for, m.

    It engages when the nearest range in the cone, m, is inside the stop distance for the current speed,
    stop_m. Once engaged it keeps the largest stop distance it has held for and releases only when the range
    is clear of that plus hysteresis_m: standing still shrinks the stop distance to d0, and releasing on that
    would let the rover move again, engage again a little closer, and creep up to d0 in steps.
    """
    if held_stop_m is None:
        return stop_m if nearest_m < stop_m else None
    latched = max(held_stop_m, stop_m)
    return latched if nearest_m < latched + hysteresis_m else None
