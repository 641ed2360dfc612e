"""Sonar node: `arduino/sonar` -> `sonar/range` and `sonar/scan`, and the obstacle hold.

Obstacle hold: every echo is kept in the odom frame (core.sonar.ObstacleMemory), so it stays where it was
relative to the rover as the rover drives, turns or reverses, until the sweep looks at that bearing again and
measures it clear, the rover leaves it out of the servo's reach or range, or it ages out. If a kept echo inside
the forward cone is closer than the stop distance d0 + v t_react + v^2 / (2 a_max) for the current forward
speed, forward motion is forbidden (turning and reversing stay allowed). The hold keeps the largest stop
distance it engaged for and releases beyond it plus a small hysteresis, so standing still does not shrink the
distance and let the rover creep. A car's narrow end or a pole is seen only by the looks that point at it;
the memory is what keeps the hold while the sweep looks elsewhere.

While the rover drives forward the sweep is narrowed to the cone (with a coarser step) so the cone is
refreshed several times a second; it widens again when the rover stops. The node asks for a sweep on
`sonar/sweep`; the Arduino link (or the headless simulator) carries it out, and recordings keep it.
"""

from __future__ import annotations

import logging
import math

from roverd.bus import Bus
from roverd.config import Config
from roverd.core.sonar import (
    ObstacleMemory,
    Pose,
    ScanAssembler,
    base_to_odom,
    echo_to_range_m,
    next_hold,
    point_in_base,
    servo_to_bearing_rad,
    stop_distance_m,
)
from roverd.messages import SonarEcho, SonarRange, SonarScan, SweepCmd, WheelOdom
from roverd.nodes.safety import Safety
from roverd.params import cone_half_angle_rad, sonar
from roverd.topics import ARDUINO_SONAR, ODOM_WHEEL, SONAR_RANGE, SONAR_SCAN, SONAR_SWEEP

log = logging.getLogger(__name__)

CLEAR_HYSTERESIS_M = 0.05
DRIVING_MPS = 0.05  # forward speed above which the sweep narrows to the cone
NARROW_STEP_DEG = 4
# A ping speaks for kept echoes within half a sweep step of its axis, so every bearing the sweep crosses is
# looked at again; the slack covers a bearing that falls exactly between two steps.
LOOK_SLACK_DEG = 0.1


class SonarNode:
    """Converts pings, assembles scans, places echoes in the odom frame and decides the obstacle hold."""

    def __init__(self, bus: Bus, config: Config, safety: Safety) -> None:
        self.config = config
        self.params = sonar(config)
        self.safety = safety
        self.half_angle = cone_half_angle_rad(config)
        self.assembler = ScanAssembler(self.params)
        self._pings = bus.get(ARDUINO_SONAR).subscribe("sonar", policy="all", maxlen=512)
        self._odom = bus.get(ODOM_WHEEL)
        self._range = bus.get(SONAR_RANGE)
        self._scan = bus.get(SONAR_SCAN)
        self._sweep = bus.get(SONAR_SWEEP)
        self.memory = ObstacleMemory(self.params, config.sonar.memory_timeout_s)
        self._held_stop_m: float | None = None  # the stop distance the hold engaged for; None: not held
        self._narrow = False
        self._step_deg = config.arduino.sweep_step_deg

    def stop_distance(self, speed_mps: float) -> float:
        """Range needed to stop from speed_mps, m."""
        s = self.config.sonar
        return stop_distance_m(speed_mps, s.stop_margin_m, s.reaction_time_s, s.max_decel_mps2)

    def look_half_angle_rad(self) -> float:
        """How far from a ping's axis it speaks for kept echoes, rad: half the sweep step, at most the beam's half."""
        half = math.radians(self._step_deg / 2.0 + LOOK_SLACK_DEG)
        return min(half, math.radians(self.config.sonar.beam_half_angle_deg))

    def pose(self) -> Pose:
        """The latest wheel-odometry pose; the odom origin before the first one (the rover cannot drive yet)."""
        odom: WheelOdom | None = self._odom.last
        return (odom.x_m, odom.y_m, odom.yaw_rad) if odom else (0.0, 0.0, 0.0)

    def on_ping(self, ping: SonarEcho) -> SonarRange:
        """Convert and publish one ping; update the scan, the obstacle memory and the hold."""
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
        self.memory.observe(ping.t, bearing, rng, self.pose(), self.look_half_angle_rad())
        self.update_hold(ping.t, odom.vx_mps if odom else 0.0)
        return msg

    def update_hold(self, now: float, speed_mps: float) -> bool:
        """Recompute the obstacle hold at time now, s, from the kept echoes at forward speed speed_mps."""
        pose = self.pose()
        self.memory.expire(now, pose)
        nearest = self.memory.nearest_in_cone(pose, self.half_angle)
        self._held_stop_m = next_hold(nearest, self.stop_distance(speed_mps), self._held_stop_m, CLEAR_HYSTERESIS_M)
        hold = self._held_stop_m is not None
        self.safety.set_obstacle_hold(hold)
        self._adapt_sweep(now, speed_mps)
        return hold

    def _adapt_sweep(self, now: float, speed_mps: float) -> None:
        if not self.config.sonar.narrow_sweep_when_driving:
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
            self._step_deg = max(a.sweep_step_deg, NARROW_STEP_DEG)
            self._sweep.publish(SweepCmd(t=now, min_deg=lo, max_deg=hi, step_deg=self._step_deg))
        else:
            self._step_deg = a.sweep_step_deg
            self._sweep.publish(SweepCmd(t=now, min_deg=a.sweep_min_deg, max_deg=a.sweep_max_deg,
                                         step_deg=a.sweep_step_deg))

    def pump(self) -> int:
        """Handle every ping queued so far (on_ping); returns how many."""
        pending = self._pings.drain()
        for ping in pending:
            self.on_ping(ping)
        return len(pending)

    async def run(self) -> None:
        """Consume pings forever."""
        async for ping in self._pings:
            self.on_ping(ping)

    def close(self) -> None:
        """Unsubscribe."""
        self._pings.close()
