"""Skid-steer 4WD physics at a fixed step: motors with lag, battery sag and cut-off, slip, collisions.

Each side's two motors share one Sabertooth channel, so a side is one wheel speed. A normalised command c in
-1..1 (the R/C pulse) asks for c * max_rpm * V / V_full (DC motor speed is proportional to voltage; the
Sabertooth is linear); the wheel follows with a first-order lag. Ground speed and yaw rate come from the
wheel surface speeds with an effective track wider than the geometric one (skid steering scrubs sideways in
turns), randomly varying (Gauss-Markov), plus a small longitudinal slip and white yaw-rate disturbances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from roverd.sim.world import Pose2D, World

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True, slots=True)
class PhysicsParams:
    """Rover body, drive train and battery; defaults are the thesis's Lynxmotion A4WD1 on 2S Li-ion."""

    step_hz: float = 200.0
    wheel_diameter_m: float = 0.1207  # 4.75 in, nominal (what the daemon assumes until `calibrate ticks`)
    # True rolling diameters per side (None: the nominal). Tyre wear and pressure make them differ by a
    # percent or two, which is what `roverd calibrate ticks` measures; the encoders count wheel angle, so the
    # true counts per metre of a side are counts_per_rev / (pi x its diameter).
    left_wheel_diameter_m: float | None = None
    right_wheel_diameter_m: float | None = None
    max_wheel_rpm: float = 200.0  # at full_battery_v and full command
    full_battery_v: float = 8.4
    cutoff_battery_v: float = 6.0  # the Sabertooth's lithium cut-off: motors stop
    start_battery_v: float = 8.4
    battery_run_time_s: float = 5400.0  # full -> cut-off with both sides at full command
    idle_load: float = 0.05  # drain with the motors stopped, as a fraction of the full-load drain
    motor_tau_s: float = 0.1  # first-order lag from command to wheel speed
    # Geometric track, wheel centre to wheel centre: the tape-measured value that geometry.track_m holds too,
    # so that `calibrate track` recovers track_multiplier itself.
    track_m: float = 0.255
    track_multiplier: float = 1.6  # effective / geometric track (skid-steer scrub; 1.5-1.9 in peers)
    track_slip_std: float = 0.02  # relative std of the effective track (Gauss-Markov)
    track_slip_tau_s: float = 5.0
    longitudinal_slip_std: float = 0.01  # relative std of ground speed vs wheel surface speed (Gauss-Markov)
    longitudinal_slip_tau_s: float = 3.0
    yaw_noise_rad_per_sqrt_s: float = 0.004  # heading random walk from bumps, at full speed (scales with speed)
    radius_m: float = 0.23  # collision footprint: a circle around the chassis centre

    @property
    def dt_s(self) -> float:
        """Physics step (s)."""
        return 1.0 / self.step_hz

    @property
    def wheel_radius_m(self) -> float:
        """Wheel radius (m)."""
        return self.wheel_diameter_m / 2.0

    @property
    def left_wheel_radius_m(self) -> float:
        """True rolling radius of the left wheels (m)."""
        d = self.wheel_diameter_m if self.left_wheel_diameter_m is None else self.left_wheel_diameter_m
        return d / 2.0

    @property
    def right_wheel_radius_m(self) -> float:
        """True rolling radius of the right wheels (m)."""
        d = self.wheel_diameter_m if self.right_wheel_diameter_m is None else self.right_wheel_diameter_m
        return d / 2.0

    @property
    def max_wheel_rps(self) -> float:
        """Wheel angular speed at full command and full battery (rad/s)."""
        return self.max_wheel_rpm * 2.0 * math.pi / 60.0

    @property
    def max_speed_mps(self) -> float:
        """Wheel surface speed at full command and full battery (m/s)."""
        return self.max_wheel_rps * self.wheel_radius_m

    @property
    def effective_track_m(self) -> float:
        """Nominal effective track (m): what a calibration would find on average."""
        return self.track_m * self.track_multiplier

    def noiseless(self) -> PhysicsParams:
        """The same rover with every random term off (slip multiplier kept, it is deterministic)."""
        return replace(self, track_slip_std=0.0, longitudinal_slip_std=0.0, yaw_noise_rad_per_sqrt_s=0.0)


class NormalBuffer:
    """Standard normal draws from a numpy Generator, fetched in blocks (per-call numpy overhead dominates)."""

    def __init__(self, rng: np.random.Generator, block: int = 4096) -> None:
        self._rng = rng
        self._block = block
        self._buf: list[float] = []

    def next(self) -> float:
        """One N(0, 1) draw."""
        if not self._buf:
            self._buf = self._rng.standard_normal(self._block).tolist()
        return self._buf.pop()


class SkidSteerPhysics:
    """Mutable rover state advanced by `step(cmd_left, cmd_right)` at PhysicsParams.step_hz."""

    def __init__(self, params: PhysicsParams, world: World | None, rng: np.random.Generator, start: Pose2D) -> None:
        if params.step_hz <= 0 or params.motor_tau_s < 0 or params.battery_run_time_s <= 0:
            raise ValueError("step_hz and battery_run_time_s must be > 0, motor_tau_s >= 0")
        self.p = params
        self.world = world
        self._n = NormalBuffer(rng)
        dt = params.dt_s
        self._dt = dt
        self._lag = 1.0 - math.exp(-dt / params.motor_tau_s) if params.motor_tau_s > 0 else 1.0
        self._a_track = math.exp(-dt / params.track_slip_tau_s)
        self._q_track = params.track_slip_std * math.sqrt(1.0 - self._a_track**2)
        self._a_long = math.exp(-dt / params.longitudinal_slip_tau_s)
        self._q_long = params.longitudinal_slip_std * math.sqrt(1.0 - self._a_long**2)
        self._r_left, self._r_right = params.left_wheel_radius_m, params.right_wheel_radius_m
        self._drain_vps = (params.full_battery_v - params.cutoff_battery_v) / params.battery_run_time_s
        # White yaw-rate noise with std density / sqrt(dt) integrates to a step-rate independent random walk.
        self._yaw_noise = params.yaw_noise_rad_per_sqrt_s / math.sqrt(dt) / max(params.max_speed_mps, 1e-9)
        # Start the slip processes in their stationary distribution so early and late behaviour match.
        self.track_slip = params.track_slip_std * self._n.next()
        self.long_slip = params.longitudinal_slip_std * self._n.next()
        self.t_s = 0.0
        self.steps = 0
        self.x_m, self.y_m, self.yaw_rad = start.x_m, start.y_m, start.yaw_rad
        self.v_mps = 0.0  # ground speed along body x
        self.w_rps = 0.0  # yaw rate
        self.ax_mps2 = 0.0  # body-frame acceleration (dv/dt, v*w)
        self.ay_mps2 = 0.0
        self.wheel_l_rps = 0.0  # wheel angular speeds (rad/s), + = forward
        self.wheel_r_rps = 0.0
        self.wheel_l_rad = 0.0  # accumulated wheel angles, what the encoders count
        self.wheel_r_rad = 0.0
        self.cmd_l = 0.0
        self.cmd_r = 0.0
        self.battery_v = params.start_battery_v
        self.cut_off = self.battery_v <= params.cutoff_battery_v
        self.blocked = False  # the last step's translation was refused by a collision
        self.collision_steps = 0
        self.collisions = 0  # separate contact events
        self._free_m = -1.0  # distance the rover may travel before the next exact collision check
        if world is not None and world.clearance_m(start.x_m, start.y_m) < params.radius_m:
            raise ValueError("the start pose overlaps an obstacle")

    def step(self, cmd_left: float, cmd_right: float) -> None:
        """Advance one fixed step with normalised motor commands (-1..1, clamped)."""
        p = self.p
        dt = self._dt
        cl = min(1.0, max(-1.0, cmd_left))
        cr = min(1.0, max(-1.0, cmd_right))
        self.cmd_l, self.cmd_r = cl, cr

        # Battery: linear in charge drawn; the load is the mean |command| (current ~ motor duty).
        if not self.cut_off:
            load = p.idle_load + (1.0 - p.idle_load) * 0.5 * (abs(cl) + abs(cr))
            self.battery_v -= self._drain_vps * load * dt
            if self.battery_v <= p.cutoff_battery_v:
                self.battery_v = p.cutoff_battery_v
                self.cut_off = True  # latched, as the Sabertooth does until power is cycled
        scale = 0.0 if self.cut_off else p.max_wheel_rps * self.battery_v / p.full_battery_v
        lag = self._lag
        self.wheel_l_rps += (cl * scale - self.wheel_l_rps) * lag
        self.wheel_r_rps += (cr * scale - self.wheel_r_rps) * lag
        self.wheel_l_rad += self.wheel_l_rps * dt
        self.wheel_r_rad += self.wheel_r_rps * dt

        self.track_slip = self._a_track * self.track_slip + self._q_track * self._n.next()
        self.long_slip = self._a_long * self.long_slip + self._q_long * self._n.next()
        vl, vr = self.wheel_l_rps * self._r_left, self.wheel_r_rps * self._r_right
        track = p.effective_track_m * (1.0 + self.track_slip)
        v = 0.5 * (vl + vr) * (1.0 + self.long_slip)
        w = (vr - vl) / track
        if self._yaw_noise:
            w += self._yaw_noise * 0.5 * (abs(vl) + abs(vr)) * self._n.next()

        # Midpoint rule on the heading: exact for straight lines, O(dt^3) per step on arcs.
        yaw_mid = self.yaw_rad + 0.5 * w * dt
        nx = self.x_m + v * dt * math.cos(yaw_mid)
        ny = self.y_m + v * dt * math.sin(yaw_mid)
        self.yaw_rad = math.remainder(self.yaw_rad + w * dt, math.tau)
        if self._moves_into_obstacle(nx, ny, abs(v) * dt):
            # Pushing against an obstacle: the body stays put; the wheels keep turning (they slip on the
            # pavement), so the encoders still count, as they would on the real rover.
            if not self.blocked:
                self.collisions += 1
            self.blocked = True
            self.collision_steps += 1
            v = 0.0
        else:
            self.blocked = False
            self.x_m, self.y_m = nx, ny
        self.ax_mps2 = (v - self.v_mps) / dt
        self.ay_mps2 = v * w
        self.v_mps, self.w_rps = v, w
        self.steps += 1
        self.t_s = self.steps * dt

    def _moves_into_obstacle(self, nx: float, ny: float, travel_m: float) -> bool:
        world = self.world
        if world is None:
            return False
        # The exact clearance check costs a few array operations; most steps skip it because the rover
        # cannot reach an obstacle before it has travelled the clearance left at the last check.
        self._free_m -= travel_m
        if self._free_m > 0.0:
            return False
        new_clear = world.clearance_m(nx, ny) - self.p.radius_m
        if new_clear >= 0.0:
            self._free_m = new_clear
            return False
        # Allow moves that increase clearance, so a blocked rover can back or turn away.
        old_clear = world.clearance_m(self.x_m, self.y_m) - self.p.radius_m
        self._free_m = -1.0
        return new_clear < old_clear
