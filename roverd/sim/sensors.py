"""Simulated sensors: wheel encoders, the swept PING))) sonar, the phone's IMU and GPS, the phone's clock.

Each sensor has a frozen params dataclass (rates and noise, realistic defaults for the thesis's hardware) and a
small stateful class fed the true state; SimRover (rover.py) decides when each one samples.

Phone frame (phone flat on the top panel, screen up, top edge toward the front): phone x = rover right
(-y of base_link), phone y = rover forward (+x), phone z = up. The rotation vector is Android's: the phone's
orientation in a world frame with x east, y MAGNETIC north, z up, as (x, y, z, w) with w >= 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from roverd.core.rotations import quat_multiply
from roverd.sim.physics import GRAVITY_MPS2, NormalBuffer
from roverd.sim.world import World

INT32_SPAN = 1 << 32


def wrap_int32(n: int) -> int:
    """Wrap an integer to the int32 range, as the firmware's int32_t counters do."""
    return ((n + (1 << 31)) % INT32_SPAN) - (1 << 31)


def speed_of_sound_mps(air_temp_c: float) -> float:
    """Speed of sound in air (m/s) at a temperature (deg C): C = 331.5 + 0.6 T."""
    return 331.5 + 0.6 * air_temp_c


# --- params ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EncoderParams:
    """Quadrature encoders on the front wheels: 100 PPR, counted on channel A changes = 200 counts/rev."""

    counts_per_rev: int = 200
    rate_hz: float = 50.0  # how often SimRover emits an EncoderReading (the firmware's default)
    start_left_counts: int = 0  # counts at t = 0 (tests use it to reach the int32 wrap)
    start_right_counts: int = 0


@dataclass(frozen=True, slots=True)
class SonarParams:
    """PING))) on a pan servo, swept as the firmware does (defaults = the firmware's CONFIG defaults)."""

    sweep_min_deg: int = 0
    sweep_max_deg: int = 180
    step_deg: int = 1
    step_delay_s: float = 0.1
    beam_half_angle_rad: float = math.radians(10.0)
    min_range_m: float = 0.02
    max_range_m: float = 3.0
    air_temp_c: float = 20.0
    mount_x_m: float = 0.12  # servo axis ahead of the chassis centre
    mount_y_m: float = 0.0
    range_noise_std_m: float = 0.005
    dropout_prob: float = 0.01  # a ping that gets no echo (soft or oblique surface)
    holdoff_s: float = 750e-6  # PING))): trigger to the start of the echo pulse
    no_echo_pulse_s: float = 18.5e-3  # PING))): echo line held this long when nothing is in range


@dataclass(frozen=True, slots=True)
class ImuParams:
    """Phone accelerometer and gyroscope (MPU-6050 class) and its fused rotation vector."""

    rate_hz: float = 50.0
    accel_noise_std_mps2: float = 0.05  # white, per axis (sensor noise plus chassis vibration)
    accel_bias_std_mps2: float = 0.05  # per axis, drawn once per run
    gyro_noise_std_rps: float = 0.003  # white, per axis
    gyro_bias_std_rps: float = 0.005  # initial bias per axis, drawn once per run
    gyro_bias_walk_rps_per_sqrt_s: float = 2e-4  # random walk of the gyro bias
    heading_noise_std_rad: float = math.radians(0.5)  # white, on the rotation vector's yaw
    heading_bias_std_rad: float = math.radians(2.0)  # magnetic disturbance, Gauss-Markov
    heading_bias_tau_s: float = 60.0
    tilt_noise_std_rad: float = math.radians(0.2)  # white, roll and pitch of the rotation vector
    compass_offset_rad: float = 0.0  # the rotation vector's yaw minus the true yaw (a phone mounted sideways)
    compass_drift_rad_per_s: float = 0.0  # steady drift of that offset (motors, temperature)


@dataclass(frozen=True, slots=True)
class GpsParams:
    """Phone GPS: white noise plus a slowly varying Gauss-Markov bias, and occasional outliers."""

    rate_hz: float = 1.0
    first_fix_s: float = 1.0
    noise_std_m: float = 2.0  # white, per horizontal axis (radial RMS 2.8 m)
    bias_std_m: float = 1.5  # Gauss-Markov, per horizontal axis
    bias_tau_s: float = 100.0
    vertical_factor: float = 1.5  # vertical errors are this many times the horizontal ones
    outlier_prob: float = 0.01  # per fix
    outlier_size_m: float = 25.0  # an outlier jumps 0.5x to 1.5x this far, in a random direction
    speed_noise_std_mps: float = 0.1
    bearing_noise_std_rad: float = math.radians(5.0)
    bearing_min_speed_mps: float = 0.3  # below this the fix carries no bearing (NaN)
    accuracy_jitter: float = 0.1  # relative jitter of the reported accuracy


@dataclass(frozen=True, slots=True)
class PhoneClockParams:
    """The phone's boot clock (SystemClock.elapsedRealtimeNanos) and its UTC clock."""

    boot_offset_s: float = 273_611.25  # the phone has been up ~3 days when the simulation starts
    drift_ppm: float = 0.0
    utc_start_s: float = 1_494_259_200.0  # 2017-05-08T16:00:00Z, the thesis's spring


@dataclass(frozen=True, slots=True)
class SensorParams:
    """All sensors of the simulated rover."""

    encoders: EncoderParams = field(default_factory=EncoderParams)
    sonar: SonarParams = field(default_factory=SonarParams)
    imu: ImuParams = field(default_factory=ImuParams)
    gps: GpsParams = field(default_factory=GpsParams)
    clock: PhoneClockParams = field(default_factory=PhoneClockParams)

    def noiseless(self) -> SensorParams:
        """The same sensors with every random term off (quantisation stays)."""
        return replace(
            self,
            sonar=replace(self.sonar, range_noise_std_m=0.0, dropout_prob=0.0),
            imu=replace(
                self.imu,
                accel_noise_std_mps2=0.0,
                accel_bias_std_mps2=0.0,
                gyro_noise_std_rps=0.0,
                gyro_bias_std_rps=0.0,
                gyro_bias_walk_rps_per_sqrt_s=0.0,
                heading_noise_std_rad=0.0,
                heading_bias_std_rad=0.0,
                tilt_noise_std_rad=0.0,
            ),
            gps=replace(
                self.gps,
                noise_std_m=0.0,
                bias_std_m=0.0,
                outlier_prob=0.0,
                speed_noise_std_mps=0.0,
                bearing_noise_std_rad=0.0,
                accuracy_jitter=0.0,
            ),
        )


# --- readings --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EncoderReading:
    """Both encoder counts (int32) at simulated time t_s."""

    t_s: float
    left_ticks: int
    right_ticks: int


@dataclass(frozen=True, slots=True)
class SonarReading:
    """One ping: servo angle (0 right, 90 ahead), echo round trip in us (0 = no echo), counts at the ping."""

    t_s: float
    angle_deg: int
    echo_us: int
    left_ticks: int
    right_ticks: int
    true_range_m: float  # geometry, before noise and limits; inf if nothing inside the beam (truth only)


@dataclass(frozen=True, slots=True)
class ImuReading:
    """Phone IMU sample, phone frame: specific force (m/s^2), angular rate (rad/s), rotation vector (x,y,z,w)."""

    t_s: float
    boot_ns: int  # phone elapsedRealtimeNanos of the sample
    accel_mps2: tuple[float, float, float]
    gyro_rps: tuple[float, float, float]
    rotation_xyzw: tuple[float, float, float, float]
    heading_accuracy_rad: float


@dataclass(frozen=True, slots=True)
class GpsReading:
    """Phone location fix as Android reports it (accuracy = 68 % horizontal radius, bearing deg from north)."""

    t_s: float
    boot_ns: int
    utc_ms: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    accuracy_m: float
    speed_mps: float
    bearing_deg: float  # NaN when slower than bearing_min_speed_mps
    outlier: bool  # truth only: this fix was made an outlier


SensorReading = EncoderReading | SonarReading | ImuReading | GpsReading


# --- sensors ---------------------------------------------------------------------------------------------


class Encoders:
    """Counts from wheel angles: floor of revolutions x counts_per_rev, as edge counting quantises."""

    def __init__(self, params: EncoderParams) -> None:
        self.p = params
        self._k = params.counts_per_rev / math.tau

    def counts(self, wheel_l_rad: float, wheel_r_rad: float) -> tuple[int, int]:
        """int32 (left, right) counts for accumulated wheel angles (rad)."""
        return (
            wrap_int32(math.floor(wheel_l_rad * self._k) + self.p.start_left_counts),
            wrap_int32(math.floor(wheel_r_rad * self._k) + self.p.start_right_counts),
        )


class SonarSweep:
    """Servo sweep and ping as the firmware does: ping at the current angle, then step, bouncing at the ends.

    A cycle is: trigger, wait for the echo pulse to end (`ping_duration_s`), publish, move the servo, wait
    step_delay_s, trigger again; so pings are step_delay plus the echo time apart.
    """

    def __init__(self, params: SonarParams, rng: np.random.Generator) -> None:
        self.p = params
        self._rng = rng
        self.min_deg = params.sweep_min_deg
        self.max_deg = params.sweep_max_deg
        self.step_deg = params.step_deg
        self.step_delay_s = params.step_delay_s
        self.angle_deg = self.min_deg
        self._dir = 1
        self._c_mps = speed_of_sound_mps(params.air_temp_c)

    def configure(self, min_deg: int, max_deg: int, step_deg: int, step_delay_s: float) -> None:
        """Apply a new sweep (already clamped); like the firmware, the servo keeps its angle until it steps."""
        if not (0 <= min_deg <= max_deg <= 180 and step_deg >= 1 and step_delay_s > 0):
            raise ValueError("sweep needs 0 <= min <= max <= 180, step >= 1, delay > 0")
        self.min_deg, self.max_deg, self.step_deg, self.step_delay_s = min_deg, max_deg, step_deg, step_delay_s

    def restart(self) -> None:
        """Servo back to min_deg, stepping up (a board reset)."""
        self.angle_deg, self._dir = self.min_deg, 1

    @property
    def sweeping(self) -> bool:
        """True when the sweep moves (min < max), the firmware's STATUS sweep flag."""
        return self.min_deg < self.max_deg

    def advance(self) -> None:
        """Move the servo one step: the firmware's sweep_next (an angle outside new limits restarts at min)."""
        lo, hi = self.min_deg, self.max_deg
        if lo >= hi:
            self.angle_deg = lo
            return
        a = self.angle_deg
        if a < lo or a > hi:
            self.angle_deg, self._dir = lo, 1
            return
        a += self._dir * self.step_deg
        if a >= hi:
            a, self._dir = hi, -1
        elif a <= lo:
            a, self._dir = lo, 1
        self.angle_deg = a

    def ping_duration_s(self, echo_us: int) -> float:
        """Trigger to the end of the echo pulse (s): hold-off plus the echo, or the no-echo pulse."""
        return self.p.holdoff_s + (echo_us * 1e-6 if echo_us else self.p.no_echo_pulse_s)

    def ping(self, world: World | None, x_m: float, y_m: float, yaw_rad: float) -> tuple[int, float]:
        """(echo_us, true range m) for the current servo angle from a rover pose."""
        return self.echo_at(world, x_m, y_m, yaw_rad, self.angle_deg)

    def echo_at(
        self, world: World | None, x_m: float, y_m: float, yaw_rad: float, angle_deg: float
    ) -> tuple[int, float]:
        """(echo_us, true range m) of a ping with the servo at angle_deg (0 right, 90 ahead) from a pose."""
        p = self.p
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        ox = x_m + c * p.mount_x_m - s * p.mount_y_m
        oy = y_m + s * p.mount_x_m + c * p.mount_y_m
        bearing = yaw_rad + math.radians(angle_deg - 90)
        true_r = (
            math.inf
            if world is None
            else world.nearest_in_cone(ox, oy, bearing, p.beam_half_angle_rad, p.max_range_m)
        )
        r = true_r
        if p.range_noise_std_m and math.isfinite(r):
            r += p.range_noise_std_m * float(self._rng.standard_normal())
        if p.dropout_prob and float(self._rng.random()) < p.dropout_prob:
            r = math.inf
        if not math.isfinite(r) or r > p.max_range_m:
            return 0, true_r
        r = max(r, p.min_range_m)  # the PING))) cannot report closer than its minimum
        return round(2.0 * r / self._c_mps * 1e6), true_r


class PhoneClock:
    """Phone boot clock (ns) and UTC (ms) as functions of simulated time."""

    def __init__(self, params: PhoneClockParams) -> None:
        self.p = params
        self._rate = 1.0 + params.drift_ppm * 1e-6

    def boot_ns(self, t_s: float) -> int:
        """elapsedRealtimeNanos at simulated time t_s."""
        return round((self.p.boot_offset_s + t_s * self._rate) * 1e9)

    def utc_ms(self, t_s: float) -> int:
        """UTC milliseconds since the epoch at simulated time t_s."""
        return round((self.p.utc_start_s + t_s) * 1e3)


class PhoneImu:
    """Accelerometer (specific force), gyroscope (drifting bias) and rotation vector (magnetic north)."""

    def __init__(self, params: ImuParams, rng: np.random.Generator, declination_rad: float) -> None:
        self.p = params
        self._n = NormalBuffer(rng)
        self.declination_rad = declination_rad
        n = self._n
        self.accel_bias = tuple(params.accel_bias_std_mps2 * n.next() for _ in range(3))
        self.gyro_bias = [params.gyro_bias_std_rps * n.next() for _ in range(3)]
        self.heading_bias_rad = params.heading_bias_std_rad * n.next()
        self.compass_rad = params.compass_offset_rad  # offset + drift so far

    def sample(self, dt_s: float, yaw_rad: float, w_rps: float, ax_mps2: float, ay_mps2: float) -> tuple[
        tuple[float, float, float], tuple[float, float, float], tuple[float, float, float, float], float
    ]:
        """(accel, gyro, rotation_xyzw, heading_accuracy) in the phone frame; dt_s = time since last sample."""
        p, n = self.p, self._n
        walk = p.gyro_bias_walk_rps_per_sqrt_s * math.sqrt(max(dt_s, 0.0))
        if walk:
            for i in range(3):
                self.gyro_bias[i] += walk * n.next()
        if p.heading_bias_std_rad:
            a = math.exp(-dt_s / p.heading_bias_tau_s)
            self.heading_bias_rad = a * self.heading_bias_rad + p.heading_bias_std_rad * math.sqrt(
                1 - a * a
            ) * n.next()
        sa, sg = p.accel_noise_std_mps2, p.gyro_noise_std_rps
        ba, bg = self.accel_bias, self.gyro_bias
        # Specific force in base_link is (ax, ay, +g) on flat ground; phone x = -y, phone y = x.
        accel = (
            -ay_mps2 + ba[0] + sa * n.next(),
            ax_mps2 + ba[1] + sa * n.next(),
            GRAVITY_MPS2 + ba[2] + sa * n.next(),
        )
        gyro = (bg[0] + sg * n.next(), bg[1] + sg * n.next(), w_rps + bg[2] + sg * n.next())
        # The phone's y axis points along the rover's heading; in the magnetic ENU frame the rover's yaw
        # is the true yaw + declination (magnetic heading = true heading - declination).
        self.compass_rad += p.compass_drift_rad_per_s * max(dt_s, 0.0)
        theta = yaw_rad + self.declination_rad - math.pi / 2 + self.heading_bias_rad + self.compass_rad
        theta += p.heading_noise_std_rad * n.next()
        half = 0.5 * theta
        q = (0.0, 0.0, math.sin(half), math.cos(half))
        if p.tilt_noise_std_rad:
            hr, hp = 0.5 * p.tilt_noise_std_rad * n.next(), 0.5 * p.tilt_noise_std_rad * n.next()
            q = quat_multiply(q, (math.sin(hr), 0.0, 0.0, math.cos(hr)))
            q = quat_multiply(q, (0.0, math.sin(hp), 0.0, math.cos(hp)))
        if q[3] < 0:  # Android reports w >= 0
            q = (-q[0], -q[1], -q[2], -q[3])
        acc = math.hypot(p.heading_noise_std_rad, p.heading_bias_std_rad)
        return accel, gyro, q, acc


class PhoneGps:
    """Position fixes from true positions: white noise + Gauss-Markov bias + outliers, in lat/lon."""

    def __init__(self, params: GpsParams, rng: np.random.Generator) -> None:
        self.p = params
        self._rng = rng
        self._n = NormalBuffer(rng, block=256)
        n = self._n
        self.bias_m = [params.bias_std_m * n.next() for _ in range(3)]  # east, north, up (up x vertical_factor)

    def fix(
        self, dt_s: float, world: World, x_m: float, y_m: float, v_mps: float, yaw_rad: float
    ) -> tuple[float, float, float, float, float, float, bool]:
        """(lat, lon, alt, accuracy_m, speed, bearing_deg, outlier) from the true state; dt_s since last fix."""
        p, n = self.p, self._n
        if p.bias_std_m:
            a = math.exp(-dt_s / p.bias_tau_s)
            q = p.bias_std_m * math.sqrt(1.0 - a * a)
            self.bias_m = [a * b + q * n.next() for b in self.bias_m]
        ex = self.bias_m[0] + p.noise_std_m * n.next()
        ey = self.bias_m[1] + p.noise_std_m * n.next()
        ez = p.vertical_factor * (self.bias_m[2] + p.noise_std_m * n.next())
        outlier = bool(p.outlier_prob and float(self._rng.random()) < p.outlier_prob)
        if outlier:
            size = p.outlier_size_m * float(self._rng.uniform(0.5, 1.5))
            ang = float(self._rng.uniform(0.0, math.tau))
            ex += size * math.cos(ang)
            ey += size * math.sin(ang)
        lat, lon = world.to_geodetic(x_m + ex, y_m + ey)
        alt = world.datum.alt_m + ez
        # Android's accuracy is the 68 % horizontal radius: 1.51 sigma for a circular 2D Gaussian.
        sigma = math.hypot(p.noise_std_m, p.bias_std_m)
        accuracy = 1.51 * sigma * (1.0 + p.accuracy_jitter * n.next())
        accuracy = round(max(accuracy, 0.5 if sigma else 0.0), 1)
        speed = max(0.0, abs(v_mps) + p.speed_noise_std_mps * n.next())
        if abs(v_mps) >= p.bearing_min_speed_mps:
            course = yaw_rad if v_mps >= 0 else yaw_rad + math.pi
            bearing = math.degrees(math.pi / 2 - course + p.bearing_noise_std_rad * n.next()) % 360.0
        else:
            bearing = math.nan
        return lat, lon, alt, accuracy, speed, bearing, outlier
