"""Sonar node: `arduino/sonar` -> `sonar/range` and `sonar/scan`, and the obstacle hold.

Obstacle hold: the latest range at each servo angle inside the forward cone is kept for a short time; if any
is closer than the stop distance d0 + v t_react + v^2 / (2 a_max) for the current forward speed, forward motion
is forbidden (turning and reversing stay allowed) until every fresh range in the cone is clear again, with a
small hysteresis so the hold does not chatter at the boundary.

While the rover drives forward the sweep is narrowed to the cone (with a coarser step) so the cone is
refreshed several times a second; it widens again when the rover stops.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

from roverd.bus import Bus
from roverd.config import Config
from roverd.core.sonar import (
    ScanAssembler,
    base_to_odom,
    echo_to_range_m,
    point_in_base,
    servo_to_bearing_rad,
    stop_distance_m,
)
from roverd.messages import SonarEcho, SonarRange, SonarScan, WheelOdom
from roverd.nodes.safety import Safety
from roverd.params import cone_half_angle_rad, sonar
from roverd.topics import ARDUINO_SONAR, ODOM_WHEEL, SONAR_RANGE, SONAR_SCAN

log = logging.getLogger(__name__)

CLEAR_HYSTERESIS_M = 0.05
DRIVING_MPS = 0.05  # forward speed above which the sweep narrows to the cone
NARROW_STEP_DEG = 4

SweepSetter = Callable[[int, int, int], None]  # (min_deg, max_deg, step_deg)


class SonarNode:
    """Converts pings, assembles scans, places echoes in the odom frame and decides the obstacle hold."""

    def __init__(self, bus: Bus, config: Config, safety: Safety, set_sweep: SweepSetter | None = None) -> None:
        self.config = config
        self.params = sonar(config)
        self.safety = safety
        self.set_sweep = set_sweep
        self.half_angle = cone_half_angle_rad(config)
        self.assembler = ScanAssembler(self.params)
        self._pings = bus.get(ARDUINO_SONAR).subscribe("sonar", policy="all", maxlen=512)
        self._odom = bus.get(ODOM_WHEEL)
        self._range = bus.get(SONAR_RANGE)
        self._scan = bus.get(SONAR_SCAN)
        self._cone: dict[int, tuple[float, float]] = {}  # servo angle -> (t, range)
        self._narrow = False
        # A cone reading is fresh for two narrowed sweeps across the cone.
        steps = max(1, int(2 * math.degrees(self.half_angle) / NARROW_STEP_DEG))
        self.fresh_s = 2.5 * steps * config.arduino.sweep_step_delay_ms / 1000.0

    def stop_distance(self, speed_mps: float) -> float:
        """Range needed to stop from speed_mps, m."""
        s = self.config.sonar
        return stop_distance_m(speed_mps, s.stop_margin_m, s.reaction_time_s, s.max_decel_mps2)

    def on_ping(self, ping: SonarEcho) -> SonarRange:
        """Convert and publish one ping; update the scan and the obstacle hold."""
        rng = echo_to_range_m(ping.echo_us, self.params)
        bearing = servo_to_bearing_rad(ping.angle_deg, self.params)
        odom: WheelOdom | None = self._odom.last
        point = point_in_base(bearing, rng, self.params)
        odom_xy = base_to_odom(point, odom.x_m, odom.y_m, odom.yaw_rad) if point and odom else None
        msg = SonarRange(t=ping.t, angle_deg=ping.angle_deg, bearing_rad=bearing, range_m=rng, odom_xy_m=odom_xy)
        self._range.publish(msg)
        scan = self.assembler.add(ping.t, ping.angle_deg, rng)
        if scan is not None:
            self._scan.publish(SonarScan(t=ping.t, points=scan))
        if abs(bearing) <= self.half_angle:
            self._cone[ping.angle_deg] = (ping.t, rng)
        self.update_hold(ping.t, odom.vx_mps if odom else 0.0)
        return msg

    def update_hold(self, now: float, speed_mps: float) -> bool:
        """Recompute the obstacle hold from fresh cone readings at forward speed speed_mps."""
        fresh = [r for t, r in self._cone.values() if now - t <= self.fresh_s]
        limit = self.stop_distance(speed_mps)
        if self.safety.obstacle_hold:
            hold = any(r < limit + CLEAR_HYSTERESIS_M for r in fresh)
        else:
            hold = any(r < limit for r in fresh)
        self.safety.set_obstacle_hold(hold)
        self._adapt_sweep(speed_mps)
        return hold

    def _adapt_sweep(self, speed_mps: float) -> None:
        if self.set_sweep is None or not self.config.sonar.narrow_sweep_when_driving:
            return
        narrow = speed_mps > DRIVING_MPS
        if narrow == self._narrow:
            return
        self._narrow = narrow
        a = self.config.arduino
        if narrow:
            half = math.degrees(self.half_angle)
            ahead = self.params.servo_ahead_deg - self.params.servo_offset_deg
            lo, hi = max(0, int(ahead - half)), min(180, int(math.ceil(ahead + half)))
            self.set_sweep(lo, hi, max(a.sweep_step_deg, NARROW_STEP_DEG))
        else:
            self.set_sweep(a.sweep_min_deg, a.sweep_max_deg, a.sweep_step_deg)

    async def run(self) -> None:
        """Consume pings forever."""
        async for ping in self._pings:
            self.on_ping(ping)

    def close(self) -> None:
        """Unsubscribe."""
        self._pings.close()
