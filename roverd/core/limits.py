"""Velocity, acceleration and jerk limits with the semantics of ros_controllers' diff_drive_controller.

Port of `diff_drive_controller::SpeedLimiter` (ROS 1): limit() applies jerk, then acceleration, then velocity,
each against the previous command v0 and the one before it v1 (not against the measured speed), so a limited
command ramps the same way whatever the wheels do. A limit left as None is not applied; a min left as None is
the negated max, as in the ROS parameters.
"""

from __future__ import annotations

from dataclasses import dataclass


def _clamp(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


@dataclass(frozen=True, slots=True)
class SpeedLimits:
    """Limits of one speed (linear m/s or angular rad/s); units follow the speed's, per s and per s^2."""

    max_velocity: float | None = None
    min_velocity: float | None = None
    max_acceleration: float | None = None
    min_acceleration: float | None = None
    max_jerk: float | None = None
    min_jerk: float | None = None

    def __post_init__(self) -> None:
        for lo, hi in self._pairs():
            if hi is not None and lo > hi:
                raise ValueError(f"min {lo} above max {hi}")

    def _pairs(self) -> list[tuple[float, float | None]]:
        return [
            (self.velocity_range[0], self.max_velocity),
            (self.acceleration_range[0], self.max_acceleration),
            (self.jerk_range[0], self.max_jerk),
        ]

    @staticmethod
    def _range(lo: float | None, hi: float | None) -> tuple[float, float]:
        if hi is None:
            return (-float("inf"), float("inf"))
        return (-hi if lo is None else lo, hi)

    @property
    def velocity_range(self) -> tuple[float, float]:
        """(min, max) velocity; +-inf when unlimited."""
        return self._range(self.min_velocity, self.max_velocity)

    @property
    def acceleration_range(self) -> tuple[float, float]:
        """(min, max) acceleration, per s; +-inf when unlimited."""
        return self._range(self.min_acceleration, self.max_acceleration)

    @property
    def jerk_range(self) -> tuple[float, float]:
        """(min, max) jerk, per s^2; +-inf when unlimited."""
        return self._range(self.min_jerk, self.max_jerk)


def limit_velocity(v: float, limits: SpeedLimits) -> float:
    """v clamped to [min_velocity, max_velocity]."""
    if limits.max_velocity is None:
        return v
    lo, hi = limits.velocity_range
    return _clamp(v, lo, hi)


def limit_acceleration(v: float, v0: float, dt_s: float, limits: SpeedLimits) -> float:
    """v limited so that (v - v0) / dt_s lies in the acceleration range; v0 is the previous command."""
    if limits.max_acceleration is None:
        return v
    lo, hi = limits.acceleration_range
    # dv = clamp(v - v0, a_min dt, a_max dt); v = v0 + dv
    return v0 + _clamp(v - v0, lo * dt_s, hi * dt_s)


def limit_jerk(v: float, v0: float, v1: float, dt_s: float, limits: SpeedLimits) -> float:
    """v limited in jerk given the previous two commands v0 (last) and v1 (the one before)."""
    if limits.max_jerk is None:
        return v
    lo, hi = limits.jerk_range
    # As in ROS: da = clamp(dv - dv0, j_min 2 dt^2, j_max 2 dt^2), v = v0 + dv0 + da. The factor 2 is ROS's
    # (it allows twice the nominal jerk); kept so that configurations carry over unchanged.
    dv = v - v0
    dv0 = v0 - v1
    dt2 = 2.0 * dt_s * dt_s
    return v0 + dv0 + _clamp(dv - dv0, lo * dt2, hi * dt2)


def limit(v: float, v0: float, v1: float, dt_s: float, limits: SpeedLimits) -> float:
    """Jerk, then acceleration, then velocity limit of v against the previous commands v0 and v1."""
    v = limit_jerk(v, v0, v1, dt_s, limits)
    v = limit_acceleration(v, v0, dt_s, limits)
    return limit_velocity(v, limits)


class SpeedLimiter:
    """One limited speed with its command history: step(v, dt) -> the command to send."""

    def __init__(self, limits: SpeedLimits, initial: float = 0.0) -> None:
        self.limits = limits
        self._v0 = initial  # last command
        self._v1 = initial  # the command before it

    @property
    def last(self) -> float:
        """The last command returned."""
        return self._v0

    def reset(self, value: float = 0.0) -> None:
        """Forget the history: the rover is known to be at `value` (e.g. 0 after an e-stop)."""
        self._v0 = self._v1 = value

    def step(self, v: float, dt_s: float) -> float:
        """Limit the request v over a period dt_s, s, remember it, and return it."""
        if dt_s < 0.0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        out = limit(v, self._v0, self._v1, dt_s, self.limits)
        self._v1, self._v0 = self._v0, out
        return out
