"""Drive node: arbitrate `cmd/vel` sources, limit, turn into wheel targets, close the wheel-speed loop.

Priority, highest first (twist_mux style): e-stop > safety > teleop (api, ws) > autonomous (auto, sim). Each
source's command holds only for its timeout: teleop for `deadman_timeout_s` (0.5 s), autonomous for
`auto_timeout_s`. When the deadman runs out the targets ramp to zero and the motor output is forced to zero at
once, so a dropped phone stops the rover within the deadman plus one control period. What the node selected,
the limits in force and why motion is held go out on `drive/status` (the state document's mode reads it), on
every change and at least every `STATUS_PERIOD_S`.

The loop runs at `rate_hz`, and also right away when a new command arrives, so that a teleop message reaches
the motors within a millisecond instead of waiting up to a period.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields, replace
from operator import attrgetter

from roverd.bus import Bus
from roverd.clock import MONOTONIC, Clock
from roverd.config import Config
from roverd.core.kinematics import scale_to_wheel_limit, twist_to_wheels
from roverd.core.limits import SpeedLimiter
from roverd.core.pid import WheelPid
from roverd.messages import CmdVel, DriveHold, DriveMode, DriveStatus, MotorCmd, WheelOdom, WheelTargets
from roverd.nodes.safety import Safety
from roverd.params import angular_limits, drive_geometry, linear_limits, pid
from roverd.runtime import Runtime
from roverd.topics import CMD_VEL, DRIVE_STATUS, MOTOR_CMD, ODOM_WHEEL, WHEEL_TARGETS

log = logging.getLogger(__name__)

TELEOP = frozenset({"api", "ws"})
AUTO = frozenset({"auto", "sim"})
ODOM_STALE_S = 0.3  # no wheel speeds for this long: the loop cannot be closed, so command zero
STATUS_PERIOD_S = 0.2  # drive/status is republished this often when nothing changes (late readers, recordings)
# Every field of a DriveStatus but its stamp, as a tuple: "changed" is the dataclass equality of all the others
# (one C call per period where `replace(last, t=now) != status` built a third object through Python).
_BUT_TIME = attrgetter(*(f.name for f in fields(DriveStatus) if f.name != "t"))


@dataclass
class Selected:
    """The command chosen for this period and why."""

    linear_mps: float
    angular_rps: float
    source: str


class DriveNode:
    """cmd/vel -> limits -> wheel targets -> per-wheel PID -> drive/motor_cmd."""

    def __init__(self, bus: Bus, config: Config, safety: Safety, runtime: Runtime | None = None,
                 clock: Clock = MONOTONIC) -> None:
        self.config = config
        self.clock = clock
        self.safety = safety
        self.runtime = runtime
        self.geometry = drive_geometry(config)
        self.linear = SpeedLimiter(linear_limits(config))
        # Slowing towards zero (a released joystick, a deadman, an obstacle hold) may brake harder than the
        # rover is allowed to accelerate: stop_decel_mps2, like diff_drive_controller's separate deceleration.
        self.linear_brake = SpeedLimiter(replace(linear_limits(config),
                                                 max_acceleration=max(config.drive.stop_decel_mps2,
                                                                      config.drive.max_linear_accel_mps2),
                                                 min_acceleration=None))
        self.angular = SpeedLimiter(angular_limits(config))
        self.pids = (WheelPid(pid(config)), WheelPid(pid(config)))
        self._cmds = bus.get(CMD_VEL).subscribe("drive", policy="all", maxlen=256)
        self._odom = bus.get(ODOM_WHEEL)
        self._targets = bus.get(WHEEL_TARGETS)
        self._motor = bus.get(MOTOR_CMD)
        self._status = bus.get(DRIVE_STATUS)
        self._latest: dict[str, CmdVel] = {}
        self._last_step: float | None = None
        self._deadman_was_active = False
        self.periods: list[float] = []  # actual control periods, s (bounded; for the jitter benchmark)

    # -- arbitration --

    def select(self, now: float) -> Selected:
        """The command in force at `now` after priorities and timeouts."""
        teleop = [c for s, c in self._latest.items() if s in TELEOP]
        auto = [c for s, c in self._latest.items() if s in AUTO]
        d = self.config.drive
        fresh_teleop = [c for c in teleop if now - c.t <= d.deadman_timeout_s]
        if fresh_teleop:
            c = max(fresh_teleop, key=lambda c: c.t)
            return Selected(c.linear_mps, c.angular_rps, c.source)
        fresh_auto = [c for c in auto if now - c.t <= d.auto_timeout_s]
        if fresh_auto:
            c = max(fresh_auto, key=lambda c: c.t)
            return Selected(c.linear_mps, c.angular_rps, c.source)
        return Selected(0.0, 0.0, "none")

    # -- one control period --

    def step(self, now: float) -> MotorCmd:
        """Run one control period at time `now` and publish targets and motor command."""
        dt = 1.0 / self.config.drive.rate_hz if self._last_step is None else max(now - self._last_step, 1e-4)
        if self._last_step is not None and len(self.periods) < 100_000:
            self.periods.append(dt)
        # An e-stop engaged and released since the last period still stops the rover at once: the limiters
        # start again from zero instead of ramping down from the speed the rover had.
        estopped = self.safety.estop or (self._last_step is not None and self.safety.released_t >= self._last_step)
        self._last_step = now
        for cmd in self._cmds.drain():
            self._latest[cmd.source] = cmd
        released_t = self.safety.released_t
        for source in [s for s, c in self._latest.items() if c.t < released_t]:
            del self._latest[source]  # given before the last e-stop release: never resumed

        sel = self.select(now)
        requested = sel
        holds: list[DriveHold] = []
        teleop_expired = sel.source == "none" and any(s in TELEOP for s in self._latest)
        self.safety.set_deadman_expired(sel.source == "none")
        force_zero = False
        stopping = self.runtime is not None and not self.runtime.accepting_commands
        if estopped:
            holds.append("estop")
        if stopping:
            holds.append("stopping")
        if self.safety.obstacle_hold:
            holds.append("obstacle")
        if teleop_expired:
            holds.append("deadman")
        if estopped or stopping:
            sel = Selected(0.0, 0.0, "estop")
            force_zero = True
            self.linear.reset(0.0)
            self.linear_brake.reset(0.0)
            self.angular.reset(0.0)
        elif self.safety.obstacle_hold and sel.linear_mps > 0.0:
            sel = Selected(0.0, sel.angular_rps, "safety")  # turning and reversing stay allowed
        if sel.source == "none":
            force_zero = True  # deadman or nothing ever commanded: targets ramp, output is zero now
            if teleop_expired and not self._deadman_was_active:
                log.info("event=deadman_expired timeout_s=%.2f", self.config.drive.deadman_timeout_s)
        self._deadman_was_active = teleop_expired

        last = self.linear.last
        braking = abs(sel.linear_mps) < abs(last) and sel.linear_mps * last >= 0.0
        v = (self.linear_brake if braking else self.linear).step(sel.linear_mps, dt)
        (self.linear if braking else self.linear_brake).reset(v)  # both limiters share one history
        w = self.angular.step(sel.angular_rps, dt)
        left_t, right_t = twist_to_wheels(v, w, self.geometry)
        left_t, right_t = scale_to_wheel_limit(left_t, right_t, self.config.geometry.max_wheel_speed_mps)
        self._targets.publish(WheelTargets(t=now, left_mps=left_t, right_mps=right_t))

        odom: WheelOdom | None = self._odom.last
        if odom is None or now - odom.t > ODOM_STALE_S:
            force_zero = True  # no wheel speeds: do not drive open-loop
            holds.append("odom_stale")
        if force_zero:
            for p in self.pids:
                p.reset()
            out = MotorCmd(t=now, left=0.0, right=0.0)
        else:
            assert odom is not None
            left = self.pids[0].step(left_t, odom.left_mps, dt)
            right = self.pids[1].step(right_t, odom.right_mps, dt)
            out = MotorCmd(t=now, left=left, right=right)
        self._motor.publish(out)
        self._publish_status(now, requested, estopped, tuple(holds))
        return out

    def _publish_status(self, now: float, requested: Selected, estopped: bool, holds: tuple[DriveHold, ...]) -> None:
        mode: DriveMode = ("estop" if estopped else "teleop" if requested.source in TELEOP
                           else "auto" if requested.source in AUTO else "idle")
        d = self.config.drive
        status = DriveStatus(t=now, mode=mode, source=requested.source, holds=holds,
                             linear_mps=requested.linear_mps, angular_rps=requested.angular_rps,
                             max_linear_mps=d.max_linear_mps, max_angular_rps=d.max_angular_rps,
                             max_forward_mps=0.0 if "obstacle" in holds else d.max_linear_mps)
        last: DriveStatus | None = self._status.last
        if last is None or now - last.t >= STATUS_PERIOD_S or _BUT_TIME(last) != _BUT_TIME(status):
            self._status.publish(status)

    async def run(self) -> None:
        """The control loop: every 1/rate_hz, and at once when a command arrives."""
        clock = self.clock
        period = 1.0 / self.config.drive.rate_hz
        next_tick = clock.now()
        while True:
            self.step(clock.now())
            now = clock.now()
            # Only the scheduled step advances the schedule: a command-triggered step in between must not
            # use up the next tick, or the fixed-rate periods stretch under teleop.
            if now >= next_tick - 1e-4:
                next_tick += period
                if next_tick < now - period:
                    next_tick = now  # we were stalled: resynchronise instead of bursting
            # Wake at the next tick, or earlier when a new command is queued (low teleop latency).
            timeout = max(next_tick - clock.now(), 0.0)
            if len(self._cmds) == 0:
                await self._cmds.wait(timeout)

    def close(self) -> None:
        """Unsubscribe."""
        self._cmds.close()
