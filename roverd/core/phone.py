"""Phone readings -> base_link IMU samples and ENU position fixes (pure: times are arguments, no I/O).

Frames. Android's sensor frame ("phone frame"): x to the right of the screen, y toward the top edge, z out of
the screen. Android's rotation vector rotates phone-frame vectors into a world frame with x east, y magnetic
north, z up, i.e. ENU referenced to *magnetic* north. roverd's world is ENU referenced to true north, so the
magnetic frame is turned about z by the declination D (east positive): magnetic north lies at azimuth D, so
R_enu_mag = Rz(-D).

Mounting. `PhoneMount.rpy_rad` is the phone frame's orientation in base_link (fixed-axis roll, pitch, yaw:
R_base_phone = Rz(yaw) Ry(pitch) Rx(roll)), so v_base = R_base_phone v_phone. Default: phone flat, screen up,
top edge toward the front: phone y = base x, phone x = -base y, phone z = base z, which is a yaw of -90 deg.

Orientation: R_enu_base = Rz(-D) R_mag_phone R_base_phone^T.

Heading sources, best first: the rotation vector (R_mag_phone itself); the game rotation vector, whose world
frame has no north (R_game_phone = Rz(-a) R_mag_phone for an unknown, slowly drifting a), turned by the a
found from the magnetometer seen through the game rotation vector's own tilt; the accelerometer +
magnetometer compass (the rover's own accelerations then tilt it).

Outputs are plain values (`ImuParts`, `FixValues`: NamedTuples with the fields of roverd.messages' ImuSample
and GpsFix); the link turns them into bus messages.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np

from roverd.core.rotations import (
    Quat,
    matrix_from_quat,
    quat_about_z,
    quat_conjugate,
    quat_from_matrix,
    quat_from_rpy,
    quat_multiply,
    quat_slerp,
    rotate,
)

Vec3 = tuple[float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]


class ImuParts(NamedTuple):
    """One base_link IMU sample (the fields of roverd.messages.ImuSample); any part may be None."""

    t: float
    orientation_xyzw: Quat | None = None  # ENU (x east, y north)
    orientation_cov: Mat3 | None = None
    angular_velocity_rps: Vec3 | None = None
    angular_velocity_cov: Mat3 | None = None
    linear_accel_mps2: Vec3 | None = None  # specific force, gravity included
    linear_accel_cov: Mat3 | None = None
    device_t_s: float = math.nan


class FixValues(NamedTuple):
    """One position fix (the fields of roverd.messages.GpsFix); alt_m is ellipsoidal, NaN when unknown."""

    t: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    accuracy_m: float
    cov_enu_m2: Mat3
    source: str = "phone"
    utc_s: float = math.nan
    speed_mps: float = math.nan
    bearing_deg: float = math.nan


class PositionFix(Protocol):
    """What the fix gate reads of a fix (FixValues and roverd.messages.GpsFix both have it)."""

    @property
    def t(self) -> float: ...
    @property
    def lat_deg(self) -> float: ...
    @property
    def lon_deg(self) -> float: ...
    @property
    def accuracy_m(self) -> float: ...

# For a circular 2-D Gaussian, P(r <= R) = 1 - exp(-R^2 / (2 sigma^2)); at P = 0.68, R = 1.5096 sigma.
R68_PER_SIGMA_2D = math.sqrt(-2.0 * math.log(1.0 - 0.68))
# Two-sided 68 % of a 1-D Gaussian lies within 0.9945 sigma (scipy.stats.norm.ppf(0.84)).
R68_PER_SIGMA_1D = 0.994457883209753

ALL_IMU_PARTS: frozenset[str] = frozenset({"orientation", "angular_velocity", "linear_accel"})
# "magnetic" is a fourth part, expected only when the accelerometer + magnetometer compass is the heading.


def _diag(a: float, b: float, c: float) -> Mat3:
    return (a, 0.0, 0.0, 0.0, b, 0.0, 0.0, 0.0, c)


def _mat3(m: np.ndarray) -> Mat3:
    f = [float(v) for v in m.reshape(9)]
    return (f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8])


@dataclass(frozen=True, slots=True)
class PhoneMount:
    """Phone frame orientation in base_link, fixed-axis roll/pitch/yaw in rad (default: flat, top forward)."""

    rpy_rad: tuple[float, float, float] = (0.0, 0.0, -math.pi / 2.0)


@dataclass(frozen=True, slots=True)
class ImuConfig:
    """Conversion parameters for `phone/imu`; variances are per axis, in base_link (orientation: ENU axes)."""

    mount: PhoneMount = field(default_factory=PhoneMount)
    declination_rad: float = 0.0  # magnetic declination at the site, east positive
    orientation_var_rad2: tuple[float, float, float] = (3.0e-4, 3.0e-4, 3.0e-2)  # roll, pitch, yaw
    angular_velocity_var_rps2: float = 1.0e-4
    linear_accel_var_mps2: float = 1.0e-2
    # The rotation vector's 5th value is the phone's own 68 % heading accuracy; when it is worse than the
    # configured yaw sigma it widens the yaw variance (the phone knows when its magnetometer is confused).
    use_heading_accuracy: bool = True
    # Yaw variance when Android flags the rotation vector unreliable (status 0: magnetometer uncalibrated).
    unreliable_yaw_var_rad2: float = 1.0
    # Readings whose device times are this close belong to one IMU sample (phones sample accel and gyro
    # from one FIFO, a few hundred microseconds apart). Once a sensor's own period is known from its stamps,
    # readings pair within that period instead: Android runs each sensor on its own clock, and at a slow rate
    # (SensorServer's default is 5 Hz) the gyroscope and the rotation vector come tens of ms after the
    # accelerometer, never within a few ms of it.
    group_window_s: float = 0.002
    # An incomplete sample is held this long (device time) for its other parts, which may come later on
    # another socket, then emitted as it is; at least the slowest sensor's period, at most max_pair_s.
    hold_s: float = 0.04
    max_pair_s: float = 0.5  # no pairing across more than this, whatever the periods (a 2 Hz phone)
    # Orientation variance per axis (rad^2) of the accelerometer + magnetometer compass: the rover's own
    # accelerations tilt its idea of "down", and with it the heading, by a few degrees.
    accel_mag_var_rad2: float = math.radians(5.0) ** 2
    # The game rotation vector's yaw reference against magnetic north, from the magnetometer: a low-pass of
    # this time constant (device s) over the per-reading estimates. One magnetometer reading is good to about
    # a degree (0.5 uT noise on a 25 uT horizontal field); the reference itself only drifts slowly, so seconds
    # of averaging cost nothing and take the noise down by the square root of the readings averaged.
    game_align_tau_s: float = 2.0
    expected_parts: frozenset[str] = ALL_IMU_PARTS


@dataclass(frozen=True, slots=True)
class GpsConfig:
    """Covariance model for fixes: UERE for HDOP-only sources, fallbacks when a source gives no accuracy."""

    # DRMS horizontal error = HDOP * UERE; each of east and north then has sigma = HDOP * UERE / sqrt(2).
    uere_m: float = 4.0
    # Vertical sigma = factor * horizontal per-axis sigma when the source gives no vertical accuracy.
    vertical_sigma_factor: float = 2.0
    fallback_sigma_m: float = 10.0  # per-axis horizontal sigma when nothing better is known
    min_sigma_m: float = 0.01  # floor: an RTK "1 mm" fix must not make the filter overconfident
    max_accuracy_m: float = math.inf  # fixes with a worse 68 % radius are dropped


def mount_rotation(mount: PhoneMount) -> Quat:
    """R_base_phone as a quaternion (x, y, z, w): rotates phone-frame vectors into base_link."""
    return quat_from_rpy(*mount.rpy_rad)


def declination_rotation(declination_rad: float) -> Quat:
    """R_enu_mag as a quaternion: rotates Android's magnetic-north world frame into true-north ENU (east +)."""
    return quat_about_z(-declination_rad)


def rotation_vector_to_quat(values: Sequence[float]) -> tuple[float, float, float, float]:
    """Android rotation vector [x, y, z(, w(, heading acc))] -> unit quaternion (x, y, z, w), R_mag_phone."""
    x, y, z = float(values[0]), float(values[1]), float(values[2])
    if len(values) >= 4:
        w = float(values[3])
    else:
        # API < 18 sends only the vector part; like SensorManager.getQuaternionFromVector, w >= 0.
        w = math.sqrt(max(0.0, 1.0 - (x * x + y * y + z * z)))
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError("rotation vector has no direction")
    return (x / n, y / n, z / n, w / n)


def accel_mag_quat(accel: Sequence[float], mag: Sequence[float]) -> tuple[float, float, float, float] | None:
    """R_mag_phone as a quaternion (x, y, z, w) from the accelerometer (m/s^2, "up" at rest) and the magnetic
    field (uT), both in the phone frame, as SensorManager.getRotationMatrix builds it: rows east = B x A,
    north = A x east, up = A. None when the two are (nearly) parallel or in free fall."""
    ax, ay, az = (float(v) for v in accel[:3])
    bx, by, bz = (float(v) for v in mag[:3])
    na = math.sqrt(ax * ax + ay * ay + az * az)
    hx, hy, hz = by * az - bz * ay, bz * ax - bx * az, bx * ay - by * ax
    nh = math.sqrt(hx * hx + hy * hy + hz * hz)
    if na < 0.1 * 9.80665 or nh < 0.1:  # free fall, or the field along gravity (at a magnetic pole)
        return None
    ax, ay, az = ax / na, ay / na, az / na
    hx, hy, hz = hx / nh, hy / nh, hz / nh
    mx, my, mz = ay * hz - az * hy, az * hx - ax * hz, ax * hy - ay * hx
    r = np.array([[hx, hy, hz], [mx, my, mz], [ax, ay, az]])
    return quat_from_matrix(r)


def _rotate_cov(r: np.ndarray, var_xyz: tuple[float, float, float]) -> Mat3:
    # C_base = R C_phone R^T; diagonal in the phone frame need not stay diagonal in base_link.
    c = r @ np.diag(var_xyz) @ r.T
    return _mat3(c)


class ImuConverter:
    """Turns phone-frame readings into base_link `ImuParts`s, grouping readings taken at the same moment."""

    def __init__(self, config: ImuConfig) -> None:
        """Precompute rotations from `config`."""
        self._cfg = config
        q_bp = mount_rotation(config.mount)
        self._r_bp_m = matrix_from_quat(q_bp)
        # The same matrix as Python floats, row by row, for vector_to_base (three readings out of four): the
        # products and sums are the same IEEE double operations as on numpy scalars, without their overhead.
        self._r_rows = tuple(tuple(float(v) for v in row) for row in self._r_bp_m)
        self._q_em = declination_rotation(config.declination_rad)
        self._q_pb = quat_conjugate(q_bp)
        v = config.angular_velocity_var_rps2
        self._gyro_cov = _rotate_cov(self._r_bp_m, (v, v, v))
        a = config.linear_accel_var_mps2
        self._accel_cov = _rotate_cov(self._r_bp_m, (a, a, a))
        self._open: list[_Group] = []  # incomplete samples, oldest first
        self._newest_key = -math.inf
        self.expected_parts = config.expected_parts
        self._period: dict[str, float] = {}  # part -> its sampling period (device s), from its own stamps
        self._last_key: dict[str, float] = {}
        # game rotation vector alignment: the last two game quaternions and the magnetometer reading waiting
        # for them (device keys), and the yaw a (rad) that turns the game frame into the magnetic one,
        # q_mag_phone = Rz(a) q_game_phone
        self._game_q: list[tuple[float, tuple[float, float, float, float]]] = []
        self._game_mag: tuple[float, Vec3] | None = None
        self._game_yaw: float | None = None
        self._game_yaw_key = -math.inf

    # --- pure conversions --------------------------------------------------------------------------------

    def vector_to_base(self, xyz: Sequence[float]) -> Vec3:
        """Phone-frame vector (any unit) -> the same vector in base_link."""
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = self._r_rows
        x, y, z = float(xyz[0]), float(xyz[1]), float(xyz[2])
        return (m00 * x + m01 * y + m02 * z, m10 * x + m11 * y + m12 * z, m20 * x + m21 * y + m22 * z)

    def orientation_enu(self, rv_values: Sequence[float]) -> tuple[float, float, float, float]:
        """Android rotation vector -> base_link orientation in true-north ENU, quaternion (x, y, z, w)."""
        # q_enu_base = q_enu_mag * q_mag_phone * q_phone_base; plain arithmetic, as this runs per message.
        return self._enu_from_mag_phone(rotation_vector_to_quat(rv_values))

    def _enu_from_mag_phone(self, q_mag_phone: tuple[float, float, float, float]) -> tuple[
        float, float, float, float
    ]:
        q = quat_multiply(quat_multiply(self._q_em, q_mag_phone), self._q_pb)
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        sign = -1.0 if q[3] < 0.0 else 1.0  # one canonical sign keeps recorded logs diffable
        f = sign / n
        return (q[0] * f, q[1] * f, q[2] * f, q[3] * f)

    def orientation_cov(self, heading_accuracy_rad: float | None, status: int | None = None) -> Mat3:
        """Orientation covariance (rad^2, ENU axes), widened by the phone's heading accuracy when worse and
        when Android's accuracy status (SENSOR_STATUS_*) says unreliable (0) or no contact (-1)."""
        vr, vp, vy = self._cfg.orientation_var_rad2
        if status is not None and status <= 0:
            vy = max(vy, self._cfg.unreliable_yaw_var_rad2)
        if (
            self._cfg.use_heading_accuracy
            and heading_accuracy_rad is not None
            and math.isfinite(heading_accuracy_rad)
            and heading_accuracy_rad > 0.0
        ):
            vy = max(vy, (heading_accuracy_rad / R68_PER_SIGMA_1D) ** 2)
        return _diag(vr, vp, vy)

    # --- grouping ----------------------------------------------------------------------------------------

    def on_accelerometer(self, t: float, device_t_s: float, xyz: Sequence[float]) -> list[ImuParts]:
        """Accelerometer (m/s^2, gravity included) at laptop time t -> samples completed by it."""
        g = self._group(t, device_t_s, "linear_accel")
        g.accel = self.vector_to_base(xyz)
        g.accel_phone = (float(xyz[0]), float(xyz[1]), float(xyz[2]))
        return self._emit_ready()

    def on_gyroscope(self, t: float, device_t_s: float, xyz: Sequence[float]) -> list[ImuParts]:
        """Gyroscope (rad/s) at laptop time t -> samples completed by it."""
        g = self._group(t, device_t_s, "angular_velocity")
        g.gyro = self.vector_to_base(xyz)
        return self._emit_ready()

    def on_magnetometer(self, t: float, device_t_s: float, xyz: Sequence[float]) -> list[ImuParts]:
        """Magnetic field (uT, phone frame) at laptop time t -> samples completed by it. Used for the heading
        only on a phone with no rotation vector: paired with the accelerometer, a tilt-compensated compass."""
        g = self._group(t, device_t_s, "magnetic")
        g.mag_phone = (float(xyz[0]), float(xyz[1]), float(xyz[2]))
        return self._emit_ready()

    def on_rotation_vector(
        self,
        t: float,
        device_t_s: float,
        values: Sequence[float],
        heading_accuracy_rad: float | None = None,
        status: int | None = None,
    ) -> list[ImuParts]:
        """Rotation vector at laptop time t -> samples completed by it; a degenerate vector is dropped."""
        try:
            q = self.orientation_enu(values)
        except ValueError:
            return []
        g = self._group(t, device_t_s, "orientation")
        g.q = q
        g.q_cov = self.orientation_cov(heading_accuracy_rad, status)
        return self._emit_ready()

    def on_game_rotation_vector(
        self, t: float, device_t_s: float, values: Sequence[float], status: int | None = None
    ) -> list[ImuParts]:
        """Game rotation vector (no north) at laptop time t -> samples completed by it. Its orientation is
        given once the magnetometer (`on_game_magnetometer`) has aligned its yaw with magnetic north; before
        that the sample carries no orientation."""
        try:
            q_game = rotation_vector_to_quat(values)
        except ValueError:
            return []
        key = device_t_s if math.isfinite(device_t_s) else t
        self._game_q = [*self._game_q[-1:], (key, q_game)]
        self._align_game()
        g = self._group(t, device_t_s, "orientation")
        if self._game_yaw is not None:
            g.q = self._enu_from_mag_phone(quat_multiply(quat_about_z(self._game_yaw), q_game))
            vr, vp, vy = self._cfg.orientation_var_rad2
            if status is not None and status <= 0:
                vy = max(vy, self._cfg.unreliable_yaw_var_rad2)
            g.q_cov = _diag(vr, vp, max(vy, self._cfg.accel_mag_var_rad2))
        return self._emit_ready()

    def on_game_magnetometer(self, t: float, device_t_s: float, xyz: Sequence[float]) -> list[ImuParts]:
        """Magnetic field (uT, phone frame) that aligns the game rotation vector's yaw with magnetic north; it is
        not part of a sample itself."""
        key = device_t_s if math.isfinite(device_t_s) else t
        self._game_mag = (key, (float(xyz[0]), float(xyz[1]), float(xyz[2])))
        self._align_game()
        return []

    def reset_game_alignment(self) -> None:
        """Forget the game rotation vector's yaw reference: Android starts a new one whenever the sensor is
        enabled again (a new connection, the app restarted)."""
        self._game_q, self._game_mag, self._game_yaw, self._game_yaw_key = [], None, None, -math.inf

    @property
    def game_yaw_rad(self) -> float | None:
        """The game rotation vector's yaw reference from magnetic north (rad, CCW), None until aligned."""
        return self._game_yaw

    def _align_game(self) -> None:
        """The waiting magnetometer reading, seen through the game orientation at its own time (interpolated
        between the game readings around it), updates the yaw reference. Taking the game reading nearest in
        time instead would bias the reference by whatever the rover turned between the two readings."""
        if not self._game_q or self._game_mag is None:
            return
        km, b = self._game_mag
        kq, q = self._game_q[-1]
        if kq < km:
            return  # wait for the game reading after it
        self._game_mag = None
        if len(self._game_q) < 2:
            return  # from before the game vector started
        k0, q0 = self._game_q[0]
        if k0 <= km and kq - k0 <= 2.0 * self._cfg.max_pair_s:
            q_at = q if kq == k0 else quat_slerp(q0, q, (km - k0) / (kq - k0))
        elif km < k0 and k0 - km <= self._cfg.max_pair_s:
            q_at = q0  # a late magnetometer reading (older than both): the nearest game reading
        else:
            return  # no game orientation near it
        # b_game = R_game_phone b_phone: tilt-compensated by the game vector's gravity-referenced roll and
        # pitch (not by the accelerometer, which feels the rover's own accelerations).
        bx, by, _ = rotate(q_at, b)
        if math.hypot(bx, by) < 1.0:
            return  # no horizontal field to speak of (near a magnetic pole, or a saturated sensor)
        # magnetic north lies along (bx, by) in the game frame and along +y in the magnetic one:
        # Rz(a) turns azimuth atan2(by, bx) into pi/2.
        a = math.pi / 2.0 - math.atan2(by, bx)
        if self._game_yaw is None:
            self._game_yaw = math.remainder(a, math.tau)
        else:
            k = min(1.0, max(0.0, km - self._game_yaw_key) / self._cfg.game_align_tau_s)
            self._game_yaw = math.remainder(self._game_yaw + k * math.remainder(a - self._game_yaw, math.tau),
                                            math.tau)
        self._game_yaw_key = km

    def flush(self) -> list[ImuParts]:
        """Emit every held sample, complete or not (call on disconnect or when readings stopped)."""
        out = [self._sample(g) for g in self._open]
        self._open = []
        return out

    def period_s(self, part: str) -> float | None:
        """The sampling period (s) of one part, estimated from its own device stamps; None until known."""
        return self._period.get(part)

    def hold_now_s(self) -> float:
        """How long (device s) an incomplete sample now waits for its other parts."""
        # The longest known period of the expected parts, at least hold_s (runs at every reading: no lists).
        hold = self._cfg.hold_s
        period = self._period
        for p in self.expected_parts:
            v = period.get(p)
            if v is not None and v > hold:
                hold = v
        return min(self._cfg.max_pair_s, hold)

    def _learn_period(self, part: str, key: float) -> None:
        last = self._last_key.get(part)
        self._last_key[part] = key
        if last is None:
            return
        dt = key - last
        if not 0.0 < dt <= self._cfg.max_pair_s:
            return  # a repeat, a gap or a clock jump: says nothing about the rate
        old = self._period.get(part)
        # Smoothed, so that one lost reading (a doubled interval) does not double the pairing window.
        self._period[part] = dt if old is None else old + 0.2 * (dt - old)

    def _window(self, part: str, g: _Group) -> float:
        # Pair within the shortest period among the readings involved: a reading joins the moment of a
        # faster sensor only if it is that sensor's nearest reading.
        # (Runs for every open sample at every reading: a loop, not lists.)
        period = self._period
        shortest = period.get(part)
        if shortest is None:
            return self._cfg.group_window_s
        for p in g.parts:
            v = period.get(p)
            if v is None:
                return self._cfg.group_window_s
            if v < shortest:
                shortest = v
        return min(self._cfg.max_pair_s, max(self._cfg.group_window_s, 0.999 * shortest))

    def _group(self, t: float, device_t_s: float, part: str) -> _Group:
        key = device_t_s if math.isfinite(device_t_s) else t
        self._learn_period(part, key)
        self._newest_key = max(self._newest_key, key)
        best: _Group | None = None
        for g in self._open:
            if part in g.parts or abs(g.key - key) > self._window(part, g):
                continue
            if best is None or abs(g.key - key) < abs(best.key - key):
                best = g
        if best is not None:
            best.parts.add(part)
            if part == "orientation":
                best.t, best.device_t_s = t, device_t_s  # a sample is stamped at its orientation's own time
            return best
        g = _Group(key=key, t=t, device_t_s=device_t_s, parts={part})
        self._open.append(g)
        self._open.sort(key=lambda x: x.key)
        return g

    def _emit_ready(self) -> list[ImuParts]:
        expected = self.expected_parts
        horizon = self._newest_key - self.hold_now_s()
        ready = [g for g in self._open if expected <= g.parts or g.key < horizon]
        if len(self._open) - len(ready) > _MAX_OPEN_GROUPS:
            ready = self._open[: len(self._open) - _MAX_OPEN_GROUPS]
        if not ready:
            return []
        self._open = [g for g in self._open if g not in ready]
        return [self._sample(g) for g in ready]

    def _sample(self, g: _Group) -> ImuParts:
        if g.q is None and g.accel_phone is not None and g.mag_phone is not None:
            q = accel_mag_quat(g.accel_phone, g.mag_phone)
            if q is not None:
                g.q = self._enu_from_mag_phone(q)
                a = self._cfg.accel_mag_var_rad2
                g.q_cov = _diag(a, a, max(a, self._cfg.orientation_var_rad2[2]))
        return ImuParts(
            t=g.t,
            orientation_xyzw=g.q,
            orientation_cov=g.q_cov,
            angular_velocity_rps=g.gyro,
            angular_velocity_cov=self._gyro_cov if g.gyro is not None else None,
            linear_accel_mps2=g.accel,
            linear_accel_cov=self._accel_cov if g.accel is not None else None,
            device_t_s=g.device_t_s,
        )


_MAX_OPEN_GROUPS = 16


@dataclass(slots=True, eq=False)
class _Group:
    """Readings of one moment collected so far."""

    key: float  # device time (s), or laptop time when the device gave none
    t: float
    device_t_s: float
    parts: set[str]
    q: tuple[float, float, float, float] | None = None
    q_cov: Mat3 | None = None
    gyro: Vec3 | None = None
    accel: Vec3 | None = None
    accel_phone: Vec3 | None = None
    mag_phone: Vec3 | None = None


# --- GPS ---------------------------------------------------------------------------------------------------


def _floor_var(sigma_m: float, cfg: GpsConfig) -> float:
    s = max(sigma_m, cfg.min_sigma_m)
    return s * s


def cov_from_accuracy(accuracy_m: float, vertical_accuracy_m: float | None, cfg: GpsConfig) -> Mat3:
    """ENU covariance (m^2) from Android's 68 % horizontal radius and optional 68 % vertical accuracy."""
    if not (math.isfinite(accuracy_m) and accuracy_m > 0.0):
        sigma_h = cfg.fallback_sigma_m
    else:
        sigma_h = accuracy_m / R68_PER_SIGMA_2D
    if vertical_accuracy_m is not None and math.isfinite(vertical_accuracy_m) and vertical_accuracy_m > 0.0:
        sigma_v = vertical_accuracy_m / R68_PER_SIGMA_1D
    else:
        sigma_v = cfg.vertical_sigma_factor * sigma_h
    vh = _floor_var(sigma_h, cfg)
    return _diag(vh, vh, _floor_var(sigma_v, cfg))


def cov_from_hdop(hdop: float, cfg: GpsConfig) -> Mat3:
    """ENU covariance (m^2) from HDOP x UERE: DRMS = HDOP * UERE split equally over east and north."""
    sigma_h = hdop * cfg.uere_m / math.sqrt(2.0)
    vh = _floor_var(sigma_h, cfg)
    return _diag(vh, vh, _floor_var(cfg.vertical_sigma_factor * sigma_h, cfg))


def cov_from_gst(
    std_lat_m: float,
    std_lon_m: float,
    std_alt_m: float | None,
    std_major_m: float | None = None,
    std_minor_m: float | None = None,
    orient_deg: float | None = None,
    cfg: GpsConfig | None = None,
) -> Mat3:
    """ENU covariance (m^2) from NMEA GST: the error ellipse when given (orientation from true north), else
    the latitude/longitude sigmas."""
    cfg = cfg or GpsConfig()
    if (
        std_major_m is not None
        and std_minor_m is not None
        and orient_deg is not None
        and std_major_m > 0.0
        and std_minor_m > 0.0
    ):
        # Semi-major axis at azimuth theta (clockwise from north): unit vector u = (sin theta, cos theta) in
        # (east, north); C = s_maj^2 u u^T + s_min^2 v v^T with v perpendicular to u.
        th = math.radians(orient_deg)
        u = np.array([math.sin(th), math.cos(th)])
        v = np.array([math.cos(th), -math.sin(th)])
        c2 = _floor_var(std_major_m, cfg) * np.outer(u, u) + _floor_var(std_minor_m, cfg) * np.outer(v, v)
        cee, cen, cnn = float(c2[0, 0]), float(c2[0, 1]), float(c2[1, 1])
        sigma_h = math.sqrt((cee + cnn) / 2.0)
    else:
        cee, cen, cnn = _floor_var(std_lon_m, cfg), 0.0, _floor_var(std_lat_m, cfg)
        sigma_h = math.sqrt((cee + cnn) / 2.0)
    if std_alt_m is not None and std_alt_m > 0.0:
        cuu = _floor_var(std_alt_m, cfg)
    else:
        cuu = _floor_var(cfg.vertical_sigma_factor * sigma_h, cfg)
    return (cee, cen, 0.0, cen, cnn, 0.0, 0.0, 0.0, cuu)


def accuracy_from_cov(cov: Mat3) -> float:
    """68 % horizontal radius (m) equivalent to an ENU covariance, comparable with Android's `accuracy`."""
    return R68_PER_SIGMA_2D * math.sqrt(max(0.0, (cov[0] + cov[4]) / 2.0))


def valid_position(lat_deg: float, lon_deg: float) -> bool:
    """True for a finite position on the globe that is not the (0, 0) 'no fix' sentinel."""
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
        return False
    if abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0:
        return False
    return not (lat_deg == 0.0 and lon_deg == 0.0)


def gps_fix_from_location(
    t: float,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    accuracy_m: float | None,
    cfg: GpsConfig,
    *,
    vertical_accuracy_m: float | None = None,
    speed_mps: float | None = None,
    bearing_deg: float | None = None,
    utc_ms: int | None = None,
    source: str = "phone",
) -> FixValues | None:
    """Android Location fields (ellipsoidal alt, 68 % radius accuracy, m; NaN altitude: unknown) -> the fix's
    values, None if unusable."""
    if not valid_position(lat_deg, lon_deg):
        return None
    acc = accuracy_m if accuracy_m is not None else math.nan
    cov = cov_from_accuracy(acc, vertical_accuracy_m, cfg)
    reported = accuracy_from_cov(cov)
    if reported > cfg.max_accuracy_m:
        return None
    return FixValues(
        t=t,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        alt_m=alt_m if math.isfinite(alt_m) else math.nan,
        accuracy_m=reported,
        cov_enu_m2=cov,
        source=source,
        utc_s=utc_ms / 1000.0 if utc_ms is not None else math.nan,
        speed_mps=speed_mps if speed_mps is not None else math.nan,
        bearing_deg=bearing_deg if bearing_deg is not None else math.nan,
    )


# --- plausibility of successive fixes -----------------------------------------------------------------------

EARTH_RADIUS_M = 6371008.8  # mean radius (IUGG): a great-circle distance good to 0.5 %, plenty for a gate


def great_circle_m(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    """Haversine distance (m) between two positions on the mean-radius sphere."""
    p1, p2 = math.radians(lat1_deg), math.radians(lat2_deg)
    dp, dl = p2 - p1, math.radians(lon2_deg - lon1_deg)
    h = math.sin(dp / 2.0) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2.0) ** 2
    return 2.0 * EARTH_RADIUS_M * math.asin(math.sqrt(min(1.0, h)))


@dataclass(frozen=True, slots=True)
class FixGateConfig:
    """How far a fix may be from the last accepted one: max_speed * dt + slack + factor * both accuracies."""

    max_speed_mps: float = 50.0  # generous for a rover; also covers being carried in a car between sessions
    slack_m: float = 100.0
    accuracy_factor: float = 3.0
    max_accuracy_credit_m: float = 500.0  # a fix claiming a worse accuracy gets no wider gate for it
    # This many consecutive rejected fixes that agree with each other move the anchor to them: the first fix
    # may itself have been the outlier (a phone's cached position from its last session, far away).
    reanchor_fixes: int = 5


class FixGate:
    """Rejects fixes implausibly far from the previous accepted one given the elapsed time; the first fix is
    accepted anywhere on Earth."""

    def __init__(self, config: FixGateConfig | None = None) -> None:
        """No anchor yet: the next fix is accepted."""
        self.config = config or FixGateConfig()
        self.rejected = 0
        self._anchor: PositionFix | None = None
        self._candidates: list[PositionFix] = []

    def _reachable(self, a: PositionFix, b: PositionFix) -> bool:
        cfg = self.config
        acc = sum(min(f.accuracy_m, cfg.max_accuracy_credit_m) if math.isfinite(f.accuracy_m) else 0.0
                  for f in (a, b))
        allowed = cfg.max_speed_mps * abs(b.t - a.t) + cfg.slack_m + cfg.accuracy_factor * acc
        return great_circle_m(a.lat_deg, a.lon_deg, b.lat_deg, b.lon_deg) <= allowed

    def accept(self, fix: PositionFix) -> bool:
        """True if the fix is plausible after the accepted ones (it becomes the anchor); False counts it."""
        if self._anchor is None or self._reachable(self._anchor, fix):
            self._anchor = fix
            self._candidates.clear()
            return True
        if self._candidates and not self._reachable(self._candidates[-1], fix):
            self._candidates.clear()
        self._candidates.append(fix)
        if len(self._candidates) >= self.config.reanchor_fixes:
            self._anchor = fix
            self._candidates.clear()
            return True
        self.rejected += 1
        return False
