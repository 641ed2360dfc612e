"""SimRover: the whole simulated rover, physics and sensors on one simulated clock.

Feed it normalised motor commands (-1..1, the Sabertooth pulses), call `step()` (one physics step) or
`run_for(duration_s)`, and collect the sensor readings it emits with their simulated timestamps. Everything
random comes from one seeded numpy Generator, so a run is reproducible from (world, params, seed, commands).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from roverd.core.rotations import yaw_from_quat
from roverd.messages import SimTruth
from roverd.sim.physics import PhysicsParams, SkidSteerPhysics
from roverd.sim.sensors import (
    EncoderReading,
    Encoders,
    GpsReading,
    ImuReading,
    PhoneClock,
    PhoneGps,
    PhoneImu,
    SensorParams,
    SensorReading,
    SonarReading,
    SonarSweep,
)
from roverd.sim.world import Pose2D, World, load_world


@dataclass(frozen=True, slots=True)
class Wiring:
    """How the board's outputs and inputs meet the motors and encoders: +1 as designed, -1 reversed."""

    left_motor: int = 1  # -1: the motor's two wires swapped on the Sabertooth (a forward pulse turns it back)
    right_motor: int = 1
    left_encoder: int = 1  # -1: channels A and B swapped (the count falls while the wheel turns forward)
    right_encoder: int = 1


@dataclass(frozen=True, slots=True)
class RoverParams:
    """Physics and sensor parameters of the simulated rover."""

    physics: PhysicsParams = field(default_factory=PhysicsParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    wiring: Wiring = field(default_factory=Wiring)

    def noiseless(self) -> RoverParams:
        """Every random term off: for comparisons with analytic kinematics and geometry."""
        return replace(self, physics=self.physics.noiseless(), sensors=self.sensors.noiseless())


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at simulated time t_s (world frame: x east, y north; yaw from east)."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    w_rps: float
    lat_deg: float
    lon_deg: float
    battery_v: float
    wheel_left_mps: float
    wheel_right_mps: float
    cut_off: bool
    blocked: bool
    collisions: int

    def to_message(self, t: float) -> SimTruth:
        """The `sim/truth` bus message, stamped with the laptop time t (s)."""
        return SimTruth(
            t=t,
            x_m=self.x_m,
            y_m=self.y_m,
            yaw_rad=self.yaw_rad,
            vx_mps=self.v_mps,
            vyaw_rps=self.w_rps,
            lat_deg=self.lat_deg,
            lon_deg=self.lon_deg,
            battery_v=self.battery_v,
            extra=(("collisions", float(self.collisions)), ("blocked", float(self.blocked)),
                   ("wheel_left_mps", self.wheel_left_mps), ("wheel_right_mps", self.wheel_right_mps)),
        )


class _Schedule:
    """A periodic event on the physics grid: due when t reaches next_s (float accumulation, no drift)."""

    __slots__ = ("period_s", "next_s", "last_s", "_k", "_t0")

    def __init__(self, period_s: float, first_s: float) -> None:
        self.period_s = period_s
        self._t0 = first_s
        self._k = 0
        self.next_s = first_s
        self.last_s = 0.0

    def due(self, t_s: float) -> bool:
        return t_s >= self.next_s - 1e-9

    def fire(self, t_s: float) -> float:
        """Mark fired at t_s; return the time since the previous firing (s)."""
        while self.next_s <= t_s + 1e-9:
            self._k += 1
            self.next_s = self._t0 + self._k * self.period_s
        dt = t_s - self.last_s
        self.last_s = t_s
        return dt

    def restart(self, period_s: float, t_s: float) -> None:
        self.period_s, self._t0, self._k, self.next_s = period_s, t_s + period_s, 0, t_s + period_s


class SimRover:
    """The simulated rover: `set_motors`, then `step()` / `run_for()`; readings carry simulated time."""

    def __init__(
        self,
        world: World | None = None,
        params: RoverParams | None = None,
        seed: int | None = 0,
        start: Pose2D | None = None,
    ) -> None:
        self.world = world if world is not None else load_world()
        self.params = params if params is not None else RoverParams()
        self.seed = seed
        # Independent streams per component, so adding draws in one does not reshuffle the others.
        r_phys, r_sonar, r_imu, r_gps = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))
        sp = self.params.sensors
        self.physics = SkidSteerPhysics(self.params.physics, self.world, r_phys, start or self.world.start)
        self.encoders = Encoders(sp.encoders)
        self.sonar = SonarSweep(sp.sonar, r_sonar)
        self.imu = PhoneImu(sp.imu, r_imu, self.world.datum.declination_rad)
        self.gps = PhoneGps(sp.gps, r_gps)
        self.clock = PhoneClock(sp.clock)
        self.sonar_enabled = True
        self.encoder_enabled = True
        self._cmd_l = 0.0
        self._cmd_r = 0.0
        self._enc = _Schedule(1.0 / sp.encoders.rate_hz, 1.0 / sp.encoders.rate_hz)
        self._son_trigger_s = sp.sonar.step_delay_s  # the firmware's first ping is one step delay after boot
        self._son_pending: tuple[float, int, float] | None = None  # (publish at s, echo_us, true range m)
        self._imu = _Schedule(1.0 / sp.imu.rate_hz, 1.0 / sp.imu.rate_hz)
        self._gps = _Schedule(1.0 / sp.gps.rate_hz, sp.gps.first_fix_s)

    # --- inputs ------------------------------------------------------------------------------------------

    def set_motors(self, left: float, right: float) -> None:
        """Set the normalised motor commands (-1..1, clamped; 0 = stop) held until changed."""
        self._cmd_l = min(1.0, max(-1.0, float(left)))
        self._cmd_r = min(1.0, max(-1.0, float(right)))

    @property
    def motors(self) -> tuple[float, float]:
        """The motor commands being applied (left, right), -1..1."""
        return self._cmd_l, self._cmd_r

    def configure_sweep(self, min_deg: int, max_deg: int, step_deg: int, step_delay_s: float) -> None:
        """Change the sonar sweep (as a CONFIG frame does); the new delay applies after the next ping."""
        self.sonar.configure(min_deg, max_deg, step_deg, step_delay_s)

    def restart_sweep(self, min_deg: int, max_deg: int, step_deg: int, step_delay_s: float) -> None:
        """Restart the sweep as after a board reset: servo at min_deg going up, first ping one delay from now."""
        self.sonar.configure(min_deg, max_deg, step_deg, step_delay_s)
        self.sonar.restart()
        self._son_pending = None
        self._son_trigger_s = self.t_s + step_delay_s

    def configure_encoder_rate(self, rate_hz: float) -> None:
        """Change how often EncoderReadings are emitted (Hz)."""
        self._enc.restart(1.0 / rate_hz, self.t_s)

    # --- state -------------------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time since the start (s)."""
        return self.physics.t_s

    @property
    def dt_s(self) -> float:
        """The physics step (s)."""
        return self.physics.p.dt_s

    def encoder_counts(self) -> tuple[int, int]:
        """Current int32 (left, right) encoder counts."""
        ph, w = self.physics, self.params.wiring
        return self.encoders.counts(w.left_encoder * ph.wheel_l_rad, w.right_encoder * ph.wheel_r_rad)

    def truth(self) -> Truth:
        """Ground truth now."""
        ph = self.physics
        lat, lon = self.world.to_geodetic(ph.x_m, ph.y_m)
        r = ph.p.wheel_radius_m
        return Truth(
            t_s=ph.t_s,
            x_m=ph.x_m,
            y_m=ph.y_m,
            yaw_rad=ph.yaw_rad,
            v_mps=ph.v_mps,
            w_rps=ph.w_rps,
            lat_deg=lat,
            lon_deg=lon,
            battery_v=ph.battery_v,
            wheel_left_mps=ph.wheel_l_rps * r,
            wheel_right_mps=ph.wheel_r_rps * r,
            cut_off=ph.cut_off,
            blocked=ph.blocked,
            collisions=ph.collisions,
        )

    # --- stepping ----------------------------------------------------------------------------------------

    def step(self) -> list[SensorReading]:
        """Advance one physics step; return the readings that fell due (usually none)."""
        ph, w = self.physics, self.params.wiring
        ph.step(w.left_motor * self._cmd_l, w.right_motor * self._cmd_r)
        t = ph.t_s
        out: list[SensorReading] = []
        if self._imu.due(t):
            dt = self._imu.fire(t)
            accel, gyro, q, acc = self.imu.sample(dt, ph.yaw_rad, ph.w_rps, ph.ax_mps2, ph.ay_mps2)
            out.append(ImuReading(t, self.clock.boot_ns(t), accel, gyro, q, acc))
        if self.encoder_enabled and self._enc.due(t):
            self._enc.fire(t)
            left, right = self.encoder_counts()
            out.append(EncoderReading(t, left, right))
        pending = self._son_pending
        if pending is not None:
            if t >= pending[0] - 1e-9:
                # Published when the echo pulse ends, with the counts of that moment; then the servo moves
                # and settles for step_delay before the next trigger (the firmware's poll_sweep).
                left, right = self.encoder_counts()
                out.append(SonarReading(t, self.sonar.angle_deg, pending[1], left, right, pending[2]))
                self.sonar.advance()
                self._son_pending = None
                self._son_trigger_s = t + self.sonar.step_delay_s
        elif self.sonar_enabled and t >= self._son_trigger_s - 1e-9:
            echo_us, true_r = self.sonar.ping(self.world, ph.x_m, ph.y_m, ph.yaw_rad)
            self._son_pending = (t + self.sonar.ping_duration_s(echo_us), echo_us, true_r)
        if self._gps.due(t):
            dt = self._gps.fire(t)
            lat, lon, alt, acc_m, speed, bearing, outlier = self.gps.fix(
                dt, self.world, ph.x_m, ph.y_m, ph.v_mps, ph.yaw_rad
            )
            boot_ns, utc_ms = self.clock.boot_ns(t), self.clock.utc_ms(t)
            out.append(GpsReading(t, boot_ns, utc_ms, lat, lon, alt, acc_m, speed, bearing, outlier))
        return out

    def run_for(
        self, duration_s: float, on_reading: Callable[[SensorReading], None] | None = None
    ) -> list[SensorReading]:
        """Step for duration_s (s); readings go to on_reading, or are returned when it is None."""
        out: list[SensorReading] = []
        sink = on_reading if on_reading is not None else out.append
        n = max(0, round(duration_s / self.dt_s))
        for _ in range(n):
            for reading in self.step():
                sink(reading)
        return out


def heading_from_rotation(q_xyzw: tuple[float, float, float, float], declination_rad: float) -> float:
    """True ENU yaw of the rover (rad) from a simulated phone rotation vector (inverse of PhoneImu's mapping)."""
    theta = yaw_from_quat(q_xyzw)
    return math.remainder(theta + math.pi / 2 - declination_rad, math.tau)
