"""Sensor readings -> EKF Measurements (robot_localization's ros_filter prepareTwist/preparePose/prepareAcceleration).

Each helper returns a Measurement whose vector and covariance are full 15-state sized with an update mask;
only the masked entries matter. Mounting transforms turn sensor-frame data into base_link data: twist with
the lever arm, IMU orientation, angular velocity and linear acceleration (gravity removed using orientation).
Pose sources support robot_localization's differential and relative modes. NaN/inf values are passed through
and left out by the filter; variance floors are applied by the filter (EkfParams.variance_floor).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roverd.core.filter_common import STATE_SIZE, FloatArray, Gate, StateMember

_MASK_EPS = 1e-6  # a rotated mask row longer than this marks the variable as measured (ros_filter.cpp)
_VEC_SHAPE = (STATE_SIZE,)
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO3_ARRAY = np.zeros(3)
_ZERO3_ARRAY.flags.writeable = False  # shared: convert() only reads (and copies) positions
_COV_SHAPE = (STATE_SIZE, STATE_SIZE)


@dataclass(frozen=True, eq=False)
class Measurement:
    """One timestamped measurement: 15-vector, 15x15 covariance, 15-bool update mask and its gate."""

    t: float
    vector: FloatArray
    covariance: FloatArray
    update_mask: tuple[bool, ...]
    mahalanobis_threshold: float = math.inf  # a probability for Gate.CHI2, sigmas for Gate.SIGMA
    gate: Gate = Gate.CHI2
    source: str = ""

    def __post_init__(self) -> None:
        if self.vector.shape != _VEC_SHAPE or self.covariance.shape != _COV_SHAPE:
            raise ValueError("Measurement needs a 15-vector and a 15x15 covariance")
        if len(self.update_mask) != STATE_SIZE:
            raise ValueError("Measurement needs a 15-entry update mask")
        thr = self.mahalanobis_threshold
        if thr != math.inf and self.gate is Gate.CHI2 and not 0.0 < thr <= 1.0:
            # a sigma value (say 3) given as a probability would silently disable the gate
            raise ValueError(f"a chi2 gate threshold is a probability in (0, 1] or inf, got {thr}")


@dataclass(frozen=True)
class Mounting:
    """A rigid transform parent -> child in m and rad (for sensors: base_link -> sensor frame, REP-103)."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def rotation(self) -> FloatArray:
        """3x3 rotation taking child-frame vectors into the parent frame."""
        return rpy_to_matrix(self.roll_rad, self.pitch_rad, self.yaw_rad)

    def translation(self) -> FloatArray:
        """Child origin in the parent frame (m)."""
        return np.array([self.x_m, self.y_m, self.z_m])

    @property
    def is_identity(self) -> bool:
        """True for the identity transform (no offset, no rotation): helpers then skip the rotations."""
        return not (self.x_m or self.y_m or self.z_m or self.roll_rad or self.pitch_rad or self.yaw_rad)


class DifferentialCovariance(Enum):
    """Covariance of a differential-mode velocity built from two poses dt seconds apart."""

    RL = "rl"  # robot_localization parity: (P_prev + P_cur) * dt
    PROPAGATED = "propagated"  # first-order propagation: (P_prev + P_cur) / dt^2


def rpy_to_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Rotation matrix Rz(yaw) Ry(pitch) Rx(roll) (tf2 setRPY convention)."""
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    sy, cy = math.sin(yaw_rad), math.cos(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(rot: FloatArray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of a rotation matrix, inverse of rpy_to_matrix."""
    pitch = math.asin(max(-1.0, min(1.0, -float(rot[2, 0]))))
    roll = math.atan2(float(rot[2, 1]), float(rot[2, 2]))
    yaw = math.atan2(float(rot[1, 0]), float(rot[0, 0]))
    return roll, pitch, yaw


def _quat_parts(q_xyzw: ArrayLike) -> tuple[float, float, float, float, float] | None:
    """(x, y, z, w, s = 2 / |q|^2) of a quaternion, s = 0 for all zeros (the formulas then give the identity,
    as ros_filter takes it); None when non-finite."""
    if isinstance(q_xyzw, tuple) and len(q_xyzw) == 4:
        # the bus messages' form: no array round trip (nor a generator: this runs per IMU sample)
        x, y, z, w = float(q_xyzw[0]), float(q_xyzw[1]), float(q_xyzw[2]), float(q_xyzw[3])
    else:
        x, y, z, w = np.asarray(q_xyzw, dtype=np.float64).reshape(4).tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(w)):
        return None
    n2 = x * x + y * y + z * z + w * w
    return x, y, z, w, (2.0 / n2 if n2 else 0.0)


def quat_to_matrix(q_xyzw: ArrayLike) -> FloatArray | None:
    """Rotation matrix of a quaternion (x, y, z, w); all-zero -> identity (ros_filter), non-finite -> None."""
    parts = _quat_parts(q_xyzw)
    if parts is None:
        return None
    x, y, z, w, s = parts
    # the unit quaternion's matrix, normalized as tf2 does (written out: scipy's Rotation costs ~10x more)
    return np.array([
        [1.0 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1.0 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1.0 - s * (x * x + y * y)],
    ])


def _quat_rpy(q_xyzw: ArrayLike) -> tuple[float, float, float]:
    """matrix_to_rpy(quat_to_matrix(q)) without the matrix (the same arithmetic); NaNs for a non-finite q."""
    parts = _quat_parts(q_xyzw)
    if parts is None:
        return math.nan, math.nan, math.nan
    x, y, z, w, s = parts
    pitch = math.asin(max(-1.0, min(1.0, -(s * (x * z - y * w)))))
    roll = math.atan2(s * (y * z + x * w), 1.0 - s * (x * x + y * y))
    yaw = math.atan2(s * (x * y + z * w), 1.0 - s * (y * y + z * z))
    return roll, pitch, yaw


def _block_flat(start: int) -> NDArray[np.intp]:
    idx = np.arange(start, start + 3)
    return (idx[:, None] * STATE_SIZE + idx[None, :]).ravel()


_BLOCK_RPY = _block_flat(3)
_BLOCK_ANGULAR = _block_flat(9)


def _put_block(cov: FloatArray, flat: NDArray[np.intp], values: ArrayLike) -> None:
    """Write a 3x3 covariance (9 values row-major, or 3x3) into the 15x15 at flat indices."""
    cov.put(flat, values if isinstance(values, tuple) and len(values) == 9 else np.asarray(values).reshape(9))


_MASKS: dict[tuple[bool, ...], tuple[bool, ...]] = {}


def config_mask(config: Sequence[bool]) -> tuple[bool, ...]:
    """A robot_localization 15-bool sensor config (x y z roll pitch yaw vx .. vyaw ax ay az) as a mask."""
    key = config if type(config) is tuple else tuple(config)
    mask = _MASKS.get(key)
    if mask is None:
        # a handful of distinct configs per process: converted once (this runs per measurement)
        if len(key) != STATE_SIZE:
            raise ValueError(f"sensor config needs 15 booleans, got {len(key)}")
        mask = _MASKS[key] = tuple(bool(v) for v in key)
    return mask


def _rotate_mask(rot: FloatArray, mask3: Sequence[bool]) -> list[bool]:
    rotated = rot * np.asarray(mask3, dtype=np.float64)  # R @ diag(mask)
    return [bool(v) for v in np.linalg.norm(rotated, axis=1) >= _MASK_EPS]


def _block2(rot: FloatArray) -> FloatArray:
    out = np.zeros((6, 6))
    out[:3, :3] = rot
    out[3:, 3:] = rot
    return out


def _cov(values: ArrayLike, size: int) -> FloatArray:
    if type(values) is np.ndarray and values.shape == (size, size) and values.dtype == np.float64:
        return values  # callers only read it: no copy
    return np.array(values, dtype=np.float64).reshape(size, size)


@lru_cache(maxsize=256)
def _twist_mask(cfg: tuple[bool, ...]) -> tuple[bool, ...]:
    return (False,) * 6 + cfg[6:12] + (False,) * 3


def twist_measurement(
    t: float,
    linear_mps: ArrayLike,
    angular_rps: ArrayLike,
    covariance: ArrayLike,
    config: Sequence[bool],
    *,
    mounting: Mounting = Mounting(),
    state_angular_rps: ArrayLike = (0.0, 0.0, 0.0),
    threshold: float = math.inf,
    gate: Gate = Gate.CHI2,
    source: str = "",
) -> Measurement:
    """A sensor-frame twist (m/s, rad/s, 6x6 cov) as a base_link twist measurement at time t (s)."""
    cfg = config_mask(config)
    if mounting.is_identity:
        # base_link is the sensor frame: no rotation and no lever arm (the common wheel-odometry case)
        vector = np.zeros(STATE_SIZE)
        vector[6:9] = linear_mps
        vector[9:12] = angular_rps
        cov = np.zeros((STATE_SIZE, STATE_SIZE))
        cov[6:12, 6:12] = _cov(covariance, 6)
        return Measurement(t, vector, cov, _twist_mask(cfg), threshold, gate, source)
    rot = mounting.rotation()
    lin = np.asarray(linear_mps, dtype=np.float64).reshape(3)
    ang = np.asarray(angular_rps, dtype=np.float64).reshape(3)
    omega = np.asarray(state_angular_rps, dtype=np.float64).reshape(3)
    # v_base = R v_sensor - w x p: remove the velocity the lever arm p adds when the body turns (uses the
    # filter's angular velocity, as prepareTwist does).
    lin_b = rot @ lin + np.cross(mounting.translation(), omega)
    ang_b = rot @ ang
    mask = [False] * STATE_SIZE
    mask[6:9] = _rotate_mask(rot, cfg[6:9])
    mask[9:12] = _rotate_mask(rot, cfg[9:12])
    b = _block2(rot)
    vector = np.zeros(STATE_SIZE)
    vector[6:9] = lin_b
    vector[9:12] = ang_b
    cov = np.zeros((STATE_SIZE, STATE_SIZE))
    cov[6:12, 6:12] = b @ _cov(covariance, 6) @ b.T
    return Measurement(t, vector, cov, tuple(mask), threshold, gate, source)


# flat indices of the twist variances (vx ... vyaw) in a 15x15
_WHEEL_DIAG = np.arange(StateMember.VX, StateMember.VYAW + 1) * (STATE_SIZE + 1)


def wheel_twist_measurement(t: float, vx_mps: float, vyaw_rps: float, var_vx: float, var_vyaw: float,
                            config: Sequence[bool], *, threshold: float = math.inf, gate: Gate = Gate.CHI2,
                            source: str = "") -> Measurement:
    """A skid steer's wheel twist in base_link (no mounting): vx and vyaw, vy = 0 with the variance of vx (it
    does not slide sideways on purpose), vz, vroll and vpitch 0 with variance 1e-6.

    Equal to twist_measurement of that twist and its diagonal 6x6 covariance (tests/test_fusion_fast_paths.py),
    written out because it runs for every wheel sample of every engine, where the 6x6 and the slices cost
    more than the entries themselves.
    """
    vector = np.zeros(STATE_SIZE)
    vector[StateMember.VX] = vx_mps
    vector[StateMember.VYAW] = vyaw_rps
    cov = np.zeros((STATE_SIZE, STATE_SIZE))
    cov.put(_WHEEL_DIAG, (var_vx, var_vx, 1e-6, 1e-6, 1e-6, var_vyaw))
    return Measurement(t, vector, cov, _twist_mask(config_mask(config)), threshold, gate, source)


# A rover whose motors are off, some time after they went off: every velocity and acceleration is zero.
# Sigmas: 0.1 m/s and 0.3 rad/s (a wheel still spinning down, e.g. 0.3 m/s one 0.1 s motor time constant
# after neutral is 0.11 m/s), 1 m/s^2 (that spin-down decelerates at about v / tau). Fused repeatedly while the
# wheels stay silent, they pull the estimate to rest within a few steps without claiming more than that.
STANDSTILL_VARIANCES: tuple[float, ...] = (0.01, 0.01, 0.01, 0.09, 0.09, 0.09, 1.0, 1.0, 1.0)
_STANDSTILL_MASK = (False,) * 6 + (True,) * 9


def standstill_measurement(t: float, source: str = "standstill") -> Measurement:
    """Zero twist and acceleration at time t (s): the rover is at rest (STANDSTILL_VARIANCES)."""
    cov = np.zeros((STATE_SIZE, STATE_SIZE))
    cov[6:, 6:] = np.diag(STANDSTILL_VARIANCES)
    return Measurement(t, np.zeros(STATE_SIZE), cov, _STANDSTILL_MASK, source=source)


def position_measurement(
    t: float,
    position_m: ArrayLike,
    covariance: ArrayLike,
    config: Sequence[bool],
    *,
    threshold: float = math.inf,
    gate: Gate = Gate.CHI2,
    source: str = "",
) -> Measurement:
    """A world-frame position (m, 3x3 cov), e.g. GPS already in the map frame, as a measurement at t (s)."""
    cfg = config_mask(config)
    vector = np.zeros(STATE_SIZE)
    vector[0:3] = np.asarray(position_m, dtype=np.float64).reshape(3)
    cov = np.zeros((STATE_SIZE, STATE_SIZE))
    cov[0:3, 0:3] = _cov(covariance, 3)
    mask = [False] * STATE_SIZE
    mask[0:3] = cfg[0:3]
    return Measurement(t, vector, cov, tuple(mask), threshold, gate, source)


@dataclass(frozen=True)
class PoseParams:
    """A pose source: its 15-bool config, the transform world <- its frame, and its fusion modes."""

    config: tuple[bool, ...]
    frame: Mounting = Mounting()  # pose of the sensor's world frame in the filter's world frame
    differential: bool = False
    relative: bool = False
    threshold: float = math.inf  # pose_rejection_threshold
    gate: Gate = Gate.CHI2
    differential_covariance: DifferentialCovariance = DifferentialCovariance.RL
    source: str = "pose"

    def __post_init__(self) -> None:
        config_mask(self.config)


class _PoseCore:
    """preparePose: mask and covariance rotation, IMU mounting, differential and relative modes."""

    def __init__(self, params: PoseParams, imu_mounting: Mounting | None) -> None:
        self._p = params
        self._imu_mounting = imu_mounting
        self._relative = params.relative and not params.differential  # differential wins, as in ros_filter
        self._initial: tuple[FloatArray, FloatArray] | None = None
        self._prev: tuple[float, FloatArray, FloatArray, FloatArray] | None = None
        # Everything that depends only on the parameters, computed once (convert runs per measurement).
        cfg = config_mask(params.config)
        self._mount_rot: FloatArray | None = None
        self._mount_identity = imu_mounting is None or imu_mounting.is_identity
        if imu_mounting is not None:
            # IMU orientation is reported in a world frame; only the mounting yaw re-labels roll/pitch, so the
            # mask and covariance turn by the yaw alone (preparePose imu_data branch).
            self._mount_rot = imu_mounting.rotation()
            rot_cov = rpy_to_matrix(0.0, 0.0, imu_mounting.yaw_rad)
            self._target = Mounting()
        elif params.differential:
            # A change of world frame cancels in prev^-1 * cur, so differential data is not transformed.
            rot_cov = np.eye(3)
            self._target = Mounting()
        else:
            rot_cov = params.frame.rotation()
            self._target = params.frame
        mask = [False] * STATE_SIZE
        mask[0:3] = _rotate_mask(rot_cov, cfg[0:3])
        mask[3:6] = _rotate_mask(rot_cov, cfg[3:6])
        self._mask = tuple(mask)
        self.mask = self._mask  # the update mask of the pose measurements this source makes
        self._b = _block2(rot_cov)
        self._b_identity = bool(np.array_equal(rot_cov, np.eye(3)))
        self._t_rot = self._target.rotation()
        self._t_identity = self._target.is_identity

    def reset(self) -> None:
        """Forget the first (relative) and previous (differential) poses."""
        self._initial = None
        self._prev = None

    def convert(
        self, t: float, position_m: FloatArray, rot: FloatArray | None, covariance: FloatArray
    ) -> Measurement | None:
        p = self._p
        if self._mount_rot is not None and rot is not None and not self._mount_identity:
            # R_world_base = R_world_imu R_base_imu^T (ros_filter subtracts RPY offsets; same for small tilts)
            rot = rot @ self._mount_rot.T
        mask = self._mask
        b = self._b
        cov_rot = covariance if self._b_identity else b @ covariance @ b.T
        pos = position_m

        if p.differential:
            if rot is None or not np.all(np.isfinite(pos)):
                return None
            prev = self._prev
            self._prev = (t, pos.copy(), rot.copy(), covariance.copy())
            if prev is None:
                return None
            t0, pos0, rot0, cov0 = prev
            dt = t - t0
            if dt <= 0.0:
                return None
            # delta = prev^-1 * cur, in the previous pose's frame (the body frame for odometry-like sources)
            d_rot = rot0.T @ rot
            d_pos = rot0.T @ (pos - pos0)
            r, pi, y = matrix_to_rpy(d_rot)
            cov_sum = cov_rot + b @ cov0 @ b.T
            if p.differential_covariance is DifferentialCovariance.RL:
                cov_twist = cov_sum * dt
            else:
                cov_twist = cov_sum / (dt * dt)
            twist_cfg = (False,) * 6 + mask[0:6] + (False,) * 3
            return twist_measurement(
                t, d_pos / dt, np.array([r, pi, y]) / dt, cov_twist, twist_cfg,
                threshold=p.threshold, gate=p.gate, source=p.source,
            )

        if self._relative and rot is not None and np.all(np.isfinite(pos)):
            if self._initial is None:
                self._initial = (pos.copy(), rot.copy())
            pos0, rot0 = self._initial
            pos = rot0.T @ (pos - pos0)
            rot = rot0.T @ rot
        vector = np.zeros(STATE_SIZE)
        if self._t_identity:
            vector[0:3] = pos
            world_rot = rot
        else:
            t_rot = self._t_rot
            vector[0:3] = t_rot @ pos + self._target.translation()
            world_rot = None if rot is None else t_rot @ rot
        if world_rot is None:
            vector[3:6] = np.nan
        else:
            vector[3:6] = matrix_to_rpy(world_rot)
        cov = np.zeros((STATE_SIZE, STATE_SIZE))
        cov[0:6, 0:6] = cov_rot
        return Measurement(t, vector, cov, self._mask, p.threshold, p.gate, p.source)


class PoseSensor:
    """A pose source (odometry pose, GPS-derived pose, visual odometry) with differential/relative modes."""

    def __init__(self, params: PoseParams) -> None:
        self._core = _PoseCore(params, None)

    def reset(self) -> None:
        """Forget the first (relative) and previous (differential) poses."""
        self._core.reset()

    def measurement(
        self, t: float, position_m: ArrayLike, orientation_xyzw: ArrayLike, covariance: ArrayLike
    ) -> Measurement | None:
        """Pose at t (s): position (m), quaternion (x, y, z, w), 6x6 covariance; None while differential primes."""
        return self._core.convert(
            t, np.asarray(position_m, dtype=np.float64).reshape(3), quat_to_matrix(orientation_xyzw),
            _cov(covariance, 6),
        )


@dataclass(frozen=True)
class ImuParams:
    """An IMU source: 15-bool config, base_link -> imu mounting, gravity removal, thresholds and modes."""

    config: tuple[bool, ...]
    mounting: Mounting = Mounting()
    remove_gravitational_acceleration: bool = False
    gravitational_acceleration_mps2: float = 9.80665
    # also subtract the centripetal term w x (w x p) of a lever arm p (ros_filter leaves it as a todo)
    lever_arm_acceleration: bool = True
    differential: bool = False
    relative: bool = False
    pose_rejection_threshold: float = math.inf
    twist_rejection_threshold: float = math.inf
    linear_acceleration_rejection_threshold: float = math.inf
    gate: Gate = Gate.CHI2
    differential_covariance: DifferentialCovariance = DifferentialCovariance.RL
    source: str = "imu"

    def __post_init__(self) -> None:
        config_mask(self.config)


def _absent(cov: ArrayLike | None) -> bool:
    # sensor_msgs/Imu: a first covariance entry of -1 means the field is not provided
    if cov is None:
        return True
    if isinstance(cov, tuple) and cov:
        first = float(cov[0])
    else:
        first = float(np.asarray(cov, dtype=np.float64).reshape(-1)[0])
    return abs(first + 1.0) < 1e-9


class ImuSensor:
    """An IMU's orientation, angular velocity and linear acceleration as up to three measurements."""

    def __init__(self, params: ImuParams) -> None:
        self._p = params
        cfg = config_mask(params.config)
        pose_params = PoseParams(
            config=cfg, differential=params.differential, relative=params.relative,
            threshold=params.pose_rejection_threshold, gate=params.gate,
            differential_covariance=params.differential_covariance, source=params.source,
        )
        self._orientation = _PoseCore(pose_params, params.mounting)
        self._twist_cfg = (False,) * 9 + cfg[9:12] + (False,) * 3
        self._use_pose = any(cfg[3:6])
        self._use_twist = any(cfg[9:12])
        self._use_accel = any(cfg[12:15])
        # One joint update per sample needs no gate on any part; identity mounting and the absolute mode make
        # the conversion a copy, done directly below (equal to converting apart and merge_measurements).
        self._joint = math.inf == params.pose_rejection_threshold == params.twist_rejection_threshold \
            == params.linear_acceleration_rejection_threshold
        self._direct = self._joint and params.mounting.is_identity and not params.differential \
            and not params.relative
        self._pose_mask = self._orientation.mask
        # their bit sets, for merged() (a lookup keyed by the 15-tuple hashes it at every sample)
        self._pose_bits = _mask_info(self._pose_mask)[0]
        self._twist_bits = _mask_info(self._twist_cfg)[0]
        # what every acceleration sample needs of the (frozen) parameters, computed once
        self._mount_rot = params.mounting.rotation()
        self._accel_mask = (False,) * 12 + tuple(_rotate_mask(self._mount_rot, params.config[12:15]))
        self._g = params.gravitational_acceleration_mps2
        self._rotated = bool(params.mounting.roll_rad or params.mounting.pitch_rad or params.mounting.yaw_rad)
        lever = params.mounting.translation()
        # w x (w x p) is exactly 0 without a lever arm (the filter's w is finite): skip it then
        self._lever = lever if params.lever_arm_acceleration and lever.any() else None
        # merged() reads neither the filter state nor anything of earlier samples: its result depends on the
        # sample and these parameters alone (the fusion engines share it between filters)
        self.stateless = self._direct and not self._use_accel

    @property
    def params(self) -> ImuParams:
        """The parameters the sensor was built with."""
        return self._p

    def reset(self) -> None:
        """Forget the first (relative) and previous (differential) orientations."""
        self._orientation.reset()

    def merged(
        self,
        t: float,
        state: ArrayLike,
        *,
        orientation_xyzw: tuple[float, float, float, float] | None = None,
        orientation_covariance: ArrayLike | None = None,
        angular_velocity_rps: ArrayLike | None = None,
        angular_velocity_covariance: ArrayLike | None = None,
        linear_acceleration_mps2: ArrayLike | None = None,
        linear_acceleration_covariance: ArrayLike | None = None,
    ) -> list[Measurement]:
        """merge_measurements(measurements(...)): one joint measurement per sample when nothing is gated."""
        if not self._direct:
            return merge_measurements(self.measurements(
                t, state, orientation_xyzw=orientation_xyzw, orientation_covariance=orientation_covariance,
                angular_velocity_rps=angular_velocity_rps, angular_velocity_covariance=angular_velocity_covariance,
                linear_acceleration_mps2=linear_acceleration_mps2,
                linear_acceleration_covariance=linear_acceleration_covariance))
        vector = np.zeros(STATE_SIZE)
        cov = np.zeros((STATE_SIZE, STATE_SIZE))
        bits = 0
        rot_wi: FloatArray | None = None
        if orientation_xyzw is not None and not _absent(orientation_covariance):
            if self._use_accel:
                rot_wi = quat_to_matrix(orientation_xyzw)  # gravity removal needs the matrix
            if self._use_pose and orientation_covariance is not None:
                vector[3:6] = _quat_rpy(orientation_xyzw)
                _put_block(cov, _BLOCK_RPY, orientation_covariance)
                bits |= self._pose_bits
        if self._use_twist and angular_velocity_rps is not None and not _absent(angular_velocity_covariance):
            assert angular_velocity_covariance is not None
            vector[9:12] = angular_velocity_rps
            _put_block(cov, _BLOCK_ANGULAR, angular_velocity_covariance)
            bits |= self._twist_bits
        if self._use_accel and linear_acceleration_mps2 is not None and not _absent(
            linear_acceleration_covariance
        ):
            assert linear_acceleration_covariance is not None
            x = np.asarray(state, dtype=np.float64).reshape(STATE_SIZE)
            acc = self._acceleration(t, x, rot_wi, linear_acceleration_mps2, linear_acceleration_covariance)
            vector[12:15] = acc.vector[12:15]
            cov[12:15, 12:15] = acc.covariance[12:15, 12:15]
            bits |= _mask_info(acc.update_mask)[0]
        if not bits:
            return []
        return [Measurement(t, vector, cov, _bits_mask(bits), math.inf, self._p.gate, self._p.source)]

    def measurements(
        self,
        t: float,
        state: ArrayLike,
        *,
        orientation_xyzw: ArrayLike | None = None,
        orientation_covariance: ArrayLike | None = None,
        angular_velocity_rps: ArrayLike | None = None,
        angular_velocity_covariance: ArrayLike | None = None,
        linear_acceleration_mps2: ArrayLike | None = None,
        linear_acceleration_covariance: ArrayLike | None = None,
    ) -> list[Measurement]:
        """Measurements from one IMU sample at t (s); `state` is the filter's 15-vector (for fallbacks)."""
        p = self._p
        x = np.asarray(state, dtype=np.float64).reshape(STATE_SIZE)
        out: list[Measurement] = []
        rot_wi: FloatArray | None = None
        if orientation_xyzw is not None and not _absent(orientation_covariance):
            rot_wi = quat_to_matrix(orientation_xyzw)
            if self._use_pose and orientation_covariance is not None:
                cov6 = np.zeros((6, 6))
                cov6[3:, 3:] = _cov(orientation_covariance, 3)
                m = self._orientation.convert(t, _ZERO3_ARRAY, rot_wi, cov6)
                if m is not None:
                    out.append(m)
        if self._use_twist and angular_velocity_rps is not None and not _absent(angular_velocity_covariance):
            assert angular_velocity_covariance is not None
            cov6 = np.zeros((6, 6))
            cov6[3:, 3:] = _cov(angular_velocity_covariance, 3)
            out.append(
                twist_measurement(
                    t, _ZERO3, angular_velocity_rps, cov6, self._twist_cfg, mounting=p.mounting,
                    state_angular_rps=x[9:12], threshold=p.twist_rejection_threshold, gate=p.gate,
                    source=p.source,
                )
            )
        if self._use_accel and linear_acceleration_mps2 is not None and not _absent(
            linear_acceleration_covariance
        ):
            assert linear_acceleration_covariance is not None
            out.append(self._acceleration(t, x, rot_wi, linear_acceleration_mps2, linear_acceleration_covariance))
        return out

    def _acceleration(
        self, t: float, x: FloatArray, rot_wi: FloatArray | None, accel: ArrayLike, covariance: ArrayLike
    ) -> Measurement:
        """prepareAcceleration: gravity removal, mounting rotation, optional lever-arm centripetal term."""
        p = self._p
        mount_rot = self._mount_rot
        acc = np.asarray(accel, dtype=np.float64).reshape(3)
        if p.remove_gravitational_acceleration:
            if rot_wi is None:
                # no orientation in the message: use the filter's attitude, carried to the IMU frame
                rot_wi = rpy_to_matrix(float(x[3]), float(x[4]), float(x[5])) @ mount_rot
            # an accelerometer at rest reads +g up; in the IMU frame that is R_world_imu^T (0, 0, g), i.e. g times
            # the last row of R_world_imu
            acc = acc - rot_wi[2] * self._g
        # into base_link (an unrotated mounting: as it is)
        acc_b = mount_rot @ acc if self._rotated else acc
        if self._lever is not None:
            omega = x[9:12]
            acc_b = acc_b - np.cross(omega, np.cross(omega, self._lever))
        vector = np.zeros(STATE_SIZE)
        vector[12:15] = acc_b
        cov = np.zeros((STATE_SIZE, STATE_SIZE))
        cov3 = _cov(covariance, 3)
        cov[12:15, 12:15] = mount_rot @ cov3 @ mount_rot.T if self._rotated else cov3
        return Measurement(t, vector, cov, self._accel_mask, p.linear_acceleration_rejection_threshold, p.gate,
                           p.source)


_MaskInfo = tuple[int, NDArray[np.intp], NDArray[np.intp]]
_MASK_INFO: dict[tuple[bool, ...], _MaskInfo] = {}


def _mask_info(mask: tuple[bool, ...]) -> _MaskInfo:
    """(bit set, indices, flat indices of their covariance block) of a mask, computed once per distinct mask."""
    info = _MASK_INFO.get(mask)
    if info is None:
        idx = np.flatnonzero(np.array(mask, dtype=bool))
        bits = sum(1 << int(i) for i in idx)
        info = _MASK_INFO[mask] = (bits, idx, (idx[:, None] * STATE_SIZE + idx[None, :]).ravel())
    return info


def merge_measurements(ms: list[Measurement]) -> list[Measurement]:
    """Measurements of one instant with disjoint masks and no gate, as one (equal to fusing them in turn).

    With a selection H and block-diagonal R, one joint update equals the sequential ones exactly (up to
    rounding) and costs one update instead of several. Gated measurements are left apart: a joint gate
    is not the same test as one per measurement. Only the masked entries are carried over (the filter reads
    nothing else).
    """
    if len(ms) < 2:
        return ms
    first = ms[0]
    infos = [_mask_info(m.update_mask) for m in ms]
    used = 0
    for m, (bits, _, _) in zip(ms, infos, strict=True):
        if m.t != first.t or m.mahalanobis_threshold != math.inf or used & bits:
            return ms
        used |= bits
    vector = np.zeros(STATE_SIZE)
    cov = np.zeros((STATE_SIZE, STATE_SIZE))
    for m, (_, idx, flat) in zip(ms, infos, strict=True):
        vector[idx] = m.vector[idx]
        cov.put(flat, m.covariance.take(flat))
    return [Measurement(first.t, vector, cov, _bits_mask(used), math.inf, first.gate, first.source)]


@lru_cache(maxsize=1024)
def _bits_mask(bits: int) -> tuple[bool, ...]:
    return tuple(bool(bits >> i & 1) for i in range(STATE_SIZE))
