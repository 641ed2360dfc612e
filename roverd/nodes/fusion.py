"""Fusion: one EKF per named configuration, fed from the bus, published on fusion/local and fusion/global.

`FusionEngine` is the whole of one configuration without asyncio or a clock: messages go in with `add()`,
`step(now)` integrates what is queued in time order (late ones rewind through `FusionHistory`) and returns the
estimate. The live node calls it at `frequency_hz` with its clock; `roverd replay` calls it with
the log's time, so a replay gives exactly what the daemon would have published.

Messages are queued as they come and turned into measurements when they are fused, from the filter state at
that moment (robot_localization converts on arrival; converting in time order means the GPS datum, the IMU
gravity fallback and the lever arm all see the state at the measurement's own time). The local chain (odom
frame) and the global chain (map frame, with GPS through navsat) are separate filters, as in the thesis's
two-stage setup.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import time
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from roverd.config import Config, FusionFilterConfig, FusionSensorConfig, MountingConfig
from roverd.core.ekf import (
    RL_DEFAULT_INITIAL_COVARIANCE,
    STATE_SIZE,
    Ekf,
    EkfParams,
    Gate,
    StateMember,
    gate_threshold_sq,
)
from roverd.core.ekf2d import Ekf2d
from roverd.core.fusion_history import FusionHistory
from roverd.core.gps_model import GpsErrorModel, GpsModelParams, pseudo_fix
from roverd.core.identity_cache import IdentityCache
from roverd.core.measurement import (
    ImuParams,
    ImuSensor,
    Measurement,
    Mounting,
    position_measurement,
    standstill_measurement,
    twist_measurement,
    wheel_twist_measurement,
)
from roverd.core.navsat import NavSat, NavSatParams
from roverd.core.rejections import Rejections, reseed_offset
from roverd.core.rotations import yaw_from_quat
from roverd.core.yaw_align import YawAligner, YawAlignParams
from roverd.messages import BagOdometry, FusedState, FusionStatus, GpsFix, ImuSample, WheelOdom
from roverd.topics import FUSION_GLOBAL, FUSION_LOCAL, FUSION_STATUS, ODOM_WHEEL, PHONE_GPS, PHONE_IMU

if TYPE_CHECKING:  # the bus and the clocks import asyncio (~50 ms), which a replay of the engines never needs
    from roverd.bus import Bus
    from roverd.clock import Clock

COUNTS_LOG_PERIOD_S = 30.0  # the fusion's work (measurements, rewinds, CPU) logged this often
STATUS_PERIOD_S = 1.0  # fusion/status at most this often (and whenever its warnings change): counts for a person
STANDSTILL = "standstill"  # the source named on the zero-velocity measurements of a rover whose wheels are silent

log = logging.getLogger(__name__)

S = StateMember
Message = WheelOdom | BagOdometry | ImuSample | GpsFix
_ZERO3 = (0.0, 0.0, 0.0)
_YAW = int(S.YAW)  # a plain int indexes the per-sample tuples and arrays faster than the IntEnum member
_NO_STATE = np.zeros(STATE_SIZE)  # for conversions that do not read the filter state
_NO_STATE.flags.writeable = False
UNKNOWN_POSITION_VAR_M2 = 1e6  # map-frame position prior before the first fix: (1 km)^2, i.e. unknown


def mounting(m: MountingConfig) -> Mounting:
    """Config mounting -> core Mounting."""
    return Mounting(m.x_m, m.y_m, m.z_m, m.roll_rad, m.pitch_rad, m.yaw_rad)


def _threshold(value: float | None) -> float:
    return math.inf if value is None else value


def correlated_variance_factor(dt_s: float | None, tau_s: float) -> float:
    """Variance factor (1 + rho) / (1 - rho), rho = exp(-dt / tau), for a fix dt_s after the last one.

    N samples of a first-order Gauss-Markov error with correlation rho have a mean whose variance is that
    factor times the independent-sample value; scaling each fix's covariance by it makes the filter's
    running average of fixes as uncertain as it really is. The first fix (dt None) or tau 0: 1.
    """
    if dt_s is None or tau_s <= 0.0:
        return 1.0
    rho = math.exp(-max(dt_s, 0.0) / tau_s)
    return (1.0 + rho) / max(1.0 - rho, 1e-12)


class SharedConversions:
    """Measurements made from one message by one sensor setup, shared by the engines built together.

    The live node runs the local and the global filter, replay all three, on the same messages; a wheel twist
    or a merged IMU sample that depends on the message and the sensor's parameters alone (not on the filter
    state) is then built once (`IdentityCache`; all engines step at the same ticks, so a hit comes within a few
    messages, so `size` is small: each entry keeps a 15x15 covariance alive, and a few thousand of them crowd
    the CPU caches and keep the allocator from reusing the memory it just freed, which cost more than the
    conversions saved). A setup only one engine has (a replay worker with one configuration) is not cached:
    nothing would read the entry again.
    """

    def __init__(self, size: int = 128) -> None:
        self._cache: IdentityCache[list[Measurement]] = IdentityCache(size)
        self._setups: dict[Any, int] = {}
        self._users: list[int] = []  # per setup key: how many engines asked for it

    def key_of(self, setup: Any) -> int:
        """A small int standing for a (hashable) conversion setup: cheap to hash per message."""
        key = self._setups.setdefault(setup, len(self._setups))
        if key == len(self._users):
            self._users.append(0)
        self._users[key] += 1
        return key

    def get(self, msg: Message, key: int) -> list[Measurement] | None:
        """The measurements cached for this message object and setup key, or None."""
        return self._cache.get(msg, key) if self._users[key] > 1 else None

    def put(self, msg: Message, key: int, measurements: list[Measurement]) -> None:
        """Cache what this message made for this setup key (when another engine shares the setup)."""
        if self._users[key] > 1:
            self._cache.put(msg, key, measurements)


class FusionEngine:
    """One named fusion configuration: its filter, its sensors and (for the map frame) its navsat."""

    def __init__(self, name: str, cfg: FusionFilterConfig, config: Config,
                 shared: SharedConversions | None = None, compiled: bool = False, native: bool = False) -> None:
        """compiled: the filter's compiled kernels (replay's choice: the planar one's ahead-of-time module when
        built, else numba's), else numpy; native: the planar filter's ahead-of-time module when it is built,
        never numba (the live daemon's choice). See Ekf2d and Ekf."""
        self.name = name
        self._shared = shared if shared is not None else SharedConversions()
        self.cfg = cfg
        self.frame = cfg.world_frame
        self.gate = Gate.SIGMA if cfg.rejection_threshold_kind == "sigma" else Gate.CHI2
        kwargs: dict[str, Any] = {"two_d_mode": cfg.two_d_mode,
                                  "dynamic_process_noise_covariance": cfg.dynamic_process_noise_covariance}
        if cfg.process_noise_covariance is not None:
            kwargs["process_noise_covariance"] = tuple(cfg.process_noise_covariance)
        nav = config.fusion.navsat
        has_gps = any(s.kind == "gps" for s in cfg.sensors.values())
        if cfg.initial_estimate_covariance is not None:
            kwargs["initial_estimate_covariance"] = tuple(cfg.initial_estimate_covariance)
        elif has_gps and nav.uncertain_datum and nav.datum is None:
            # Where the robot is in the map frame is unknown until the first fix; a large prior lets that fix
            # (fused like the others) leave its own error as the position variance instead of pinning it.
            p0 = list(RL_DEFAULT_INITIAL_COVARIANCE)
            p0[S.X] = p0[S.Y] = UNKNOWN_POSITION_VAR_M2
            kwargs["initial_estimate_covariance"] = tuple(p0)
        params = EkfParams(**kwargs)
        self.filter: Ekf | Ekf2d = (Ekf2d(params, compiled, native) if cfg.two_d_mode
                                    else Ekf(params, compiled))
        self.history = FusionHistory(self.filter, cfg.history_length_s) if cfg.smooth_lagged_data else None
        self.sensors: dict[str, FusionSensorConfig] = dict(cfg.sensors)
        self._mountings = {n: mounting(sc.mounting) for n, sc in self.sensors.items()}
        self._configs = {n: tuple(sc.config) for n, sc in self.sensors.items()}
        self._sources = frozenset(sc.source for sc in self.sensors.values())
        self._readers: dict[str, list[str]] = {}  # topic -> the sensors reading it, in config order
        for n, sc in self.sensors.items():
            self._readers.setdefault(sc.source, []).append(n)
        self.imu: dict[str, ImuSensor] = {
            n: ImuSensor(ImuParams(
                tuple(s.config), mounting=mounting(s.mounting),
                remove_gravitational_acceleration=s.remove_gravitational_acceleration,
                gravitational_acceleration_mps2=config.fusion.gravitational_acceleration_mps2,
                differential=s.differential, relative=s.relative,
                pose_rejection_threshold=_threshold(s.pose_rejection_threshold),
                twist_rejection_threshold=_threshold(s.twist_rejection_threshold),
                linear_acceleration_rejection_threshold=_threshold(s.linear_acceleration_rejection_threshold),
                gate=self.gate, source=n))
            for n, s in self.sensors.items() if s.kind == "imu"
        }
        # what a shareable conversion depends on besides the message (SharedConversions)
        self._conversion_keys: dict[str, int] = {
            n: self._shared.key_of(
                ("twist", self._configs[n], _threshold(s.twist_rejection_threshold), self.gate, n)
                if s.kind == "odometry" else ("imu", self.imu[n].params, n) if s.kind == "imu" else (s.kind, n))
            for n, s in self.sensors.items()}
        self.navsat: NavSat | None = None
        self.gps_correlation_s = nav.gps_error_correlation_s
        # the fused fixes' variance: learned online, or a fixed model (white + Gauss-Markov, or the fix's own)
        self.gps_model: GpsErrorModel | None = None
        if has_gps and nav.gps_error_model == "learned":
            self.gps_model = GpsErrorModel()
        elif has_gps and nav.gps_bias_sigma_m is not None:  # a known receiver: a bank of one
            self.gps_model = GpsErrorModel(GpsModelParams(
                white_sigmas_m=(nav.gps_white_sigma_m,), bias_sigmas_m=(nav.gps_bias_sigma_m,),
                taus_s=(max(nav.gps_error_correlation_s, 1e-3),),
                odometry_drifts_m2_per_s=(nav.odometry_drift_m2_per_s,)))
        self._dr = [0.0, 0.0]  # dead reckoning in the map frame's axes (m), what the GPS model measures against
        self._dr_t: float | None = None
        self._dr_v = 0.0
        self._dr_yaw: float | None = None
        self._start_var: float | None = None  # white-noise variance of the fixes' mean that placed the map (m^2)
        # Each fused fix moves the map position at once; the published estimate takes that step in over
        # gps_smoothing_s (exponentially), so the track has no jumps. The filter itself is not delayed.
        self._smoothing_s = nav.gps_smoothing_s
        self._bleed = [0.0, 0.0]  # correction (m) still to be taken in at _bleed_t
        self._bleed_t: float | None = None
        self._last_fix_t: float | None = None
        self._datum_window_s = 0.0 if nav.datum is not None else nav.datum_window_s
        self._datum_t0: float | None = None  # time of the fix that set the datum, while it is being refined
        self._datum_residuals: list[np.ndarray] = []
        self._datum_fixes: list[GpsFix] = []
        # Heading alignment: the IMUs whose absolute yaw the map filter fuses get the fitted offset added, so
        # the map frame is ENU; navsat then needs no offset of its own. A configured datum keeps
        # navsat_transform's semantics (its yaw and the configured offsets taken as true).
        prior = nav.magnetic_declination_rad + nav.yaw_offset_rad
        yaw_imus = [n for n, sc in self.sensors.items() if sc.kind == "imu" and sc.config[S.YAW]
                    and not sc.differential and not sc.relative]
        self.aligner: YawAligner | None = None
        self.heading_offset_rad: float | None = prior if has_gps else None
        if has_gps and nav.align_heading and nav.datum is None and yaw_imus and self.frame == "map":
            self.aligner = YawAligner(YawAlignParams(
                prior_rad=prior, prior_sigma_rad=nav.heading_prior_sigma_rad,
                prior_probability=nav.heading_prior_probability, window_m=nav.heading_window_m,
                min_distance_m=nav.heading_min_distance_m, aligned_sigma_rad=nav.heading_aligned_sigma_rad))
            self.heading_offset_rad = self.aligner.offset_rad
            if not self.aligner.aligned:
                self._datum_window_s = 0.0  # the alignment's fit places the map
        self._yaw_imus = frozenset(yaw_imus) if self.aligner is not None else frozenset()
        self._raw_yaw: float | None = None  # the corrected IMUs' latest base_link yaw in their own reference
        self._datum_xy = (0.0, 0.0)  # the robot's map position at the datum fix (m)
        if has_gps:
            own_offsets = self.aligner is None
            self.navsat = NavSat(NavSatParams(
                magnetic_declination_rad=nav.magnetic_declination_rad if own_offsets else 0.0,
                yaw_offset_rad=nav.yaw_offset_rad if own_offsets else 0.0,
                zero_altitude=nav.zero_altitude, antenna=mounting(nav.antenna),
                use_local_cartesian=nav.use_local_cartesian, datum=nav.datum))
            if nav.datum is not None:
                lat, lon, yaw = nav.datum
                self.navsat.set_datum(lat, lon, yaw)
        self._queue: list[tuple[float, int, str, Message]] = []
        self._seq = itertools.count()
        # the latest IMU orientation (x, y, z, w); its yaw is taken only when the datum is set, not per sample
        self._last_imu_quat: tuple[float, float, float, float] | None = None
        self._last_measurement_t: float | None = None
        self.accepted = 0
        self.rejected = 0
        self.rejections = Rejections({n: "fixes" if sc.kind == "gps" else "measurements"
                                      for n, sc in self.sensors.items()}, config.fusion.rejected_warning_s)
        self.fix_log: list[tuple[float, float, float, bool]] | None = None  # (t, lat, lon, fused) when a list
        self._reseed_after_s = nav.reseed_after_s
        self._refused_fixes: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t, fix - state, R) xy
        self.reseeds = 0  # times the map position was re-seeded from refused fixes
        # Silence: when each sensor last sent something, and how long without makes it silent.
        self._silence_s = [(n, sc.silence_s) for n, sc in self.sensors.items()]
        self._last_seen: dict[str, float] = {}
        # The wheels whose silence means stopped motors: our firmware's (its watchdog), not a bag's robot.
        wheels = [n for n, sc in self.sensors.items() if sc.kind == "odometry" and sc.source == ODOM_WHEEL.name]
        self._wheels = wheels if cfg.stop_when_wheels_silent else []
        self._stop_after_s = min((self.sensors[n].silence_s for n in wheels), default=math.inf)
        self._odometry = [n for n, sc in self.sensors.items() if sc.kind == "odometry"]
        self._standstill_t: float | None = None  # time of the last zero-velocity measurement fused
        self.standstills = 0  # zero-velocity measurements fused while the wheels were silent

    # -- input --

    def sources(self) -> frozenset[str]:
        """The bus topics this configuration reads."""
        return self._sources

    def add(self, topic: str, msg: Message, seen: bool = False) -> None:
        """Queue one message for every sensor that reads its topic (nothing is fused until step).

        seen: the sensor counts as heard from at msg.t now (silence, staleness), not when step fuses it; a
        step that holds measurements back (step's lag_s) needs that so its silence does not lag too.
        """
        last_seen = self._last_seen
        for name in self._readers.get(topic, ()):
            heapq.heappush(self._queue, (msg.t, next(self._seq), name, msg))
            if seen and msg.t > last_seen.get(name, -math.inf):
                last_seen[name] = msg.t

    def _omega(self, name: str) -> tuple[float, float, float] | np.ndarray:
        """The filter's angular velocity, for a lever arm (identity mountings need none: skip the copy)."""
        return _ZERO3 if self._mountings[name].is_identity else self.filter.state[9:12]

    def _measurements(self, name: str, s: FusionSensorConfig, msg: Message) -> list[Measurement]:
        config = self._configs[name]
        if s.kind == "odometry" and isinstance(msg, WheelOdom):
            # Without a lever arm the twist depends on the message alone: one conversion for all engines.
            key = self._conversion_keys[name] if self._mountings[name].is_identity else None
            if key is not None:
                made = self._shared.get(msg, key)
                if made is None:
                    # A skid steer does not slide sideways on purpose: vy = 0 with the same variance as vx.
                    made = [wheel_twist_measurement(msg.t, msg.vx_mps, msg.vyaw_rps, msg.var_vx, msg.var_vyaw,
                                                    config, threshold=_threshold(s.twist_rejection_threshold),
                                                    gate=self.gate, source=name)]
                    self._shared.put(msg, key, made)
            else:
                cov = np.zeros((6, 6))
                cov.flat[::7] = (msg.var_vx, msg.var_vx, 1e-6, 1e-6, 1e-6, msg.var_vyaw)
                made = [twist_measurement(msg.t, (msg.vx_mps, 0.0, 0.0), (0.0, 0.0, msg.vyaw_rps), cov, config,
                                          mounting=self._mountings[name], state_angular_rps=self._omega(name),
                                          threshold=_threshold(s.twist_rejection_threshold), gate=self.gate,
                                          source=name)]
            if self.aligner is not None and self._raw_yaw is not None:
                self.aligner.add_motion(msg.t, msg.vx_mps, self._raw_yaw)
            if self.gps_model is not None:
                self._dead_reckon(msg.t, msg.vx_mps)
            return made
        if s.kind == "odometry" and isinstance(msg, BagOdometry):
            if self.aligner is not None and self._raw_yaw is not None:
                self.aligner.add_motion(msg.t, msg.linear_mps[0], self._raw_yaw)
            if self.gps_model is not None:
                self._dead_reckon(msg.t, msg.linear_mps[0])
            # nav_msgs/Odometry: the twist in child_frame_id with its full 6x6 covariance.
            return [twist_measurement(msg.t, msg.linear_mps, msg.angular_rps, np.reshape(msg.twist_cov, (6, 6)),
                                      config, mounting=self._mountings[name], state_angular_rps=self._omega(name),
                                      threshold=_threshold(s.twist_rejection_threshold), gate=self.gate,
                                      source=name)]
        if s.kind == "imu" and isinstance(msg, ImuSample):
            if msg.orientation_xyzw is not None:
                self._last_imu_quat = msg.orientation_xyzw
            sensor = self.imu[name]
            imu_key = self._conversion_keys[name] if sensor.stateless else None
            made = self._shared.get(msg, imu_key) if imu_key is not None else None
            if made is None:
                # orientation and angular velocity of one sample: one joint update (equal, and half the cost)
                made = sensor.merged(
                    msg.t, _NO_STATE if sensor.stateless else self.filter.state,
                    orientation_xyzw=msg.orientation_xyzw, orientation_covariance=msg.orientation_cov,
                    angular_velocity_rps=msg.angular_velocity_rps,
                    angular_velocity_covariance=msg.angular_velocity_cov,
                    linear_acceleration_mps2=msg.linear_accel_mps2,
                    linear_acceleration_covariance=msg.linear_accel_cov)
                if imu_key is not None:
                    self._shared.put(msg, imu_key, made)
            if name in self._yaw_imus:
                return self._corrected(made)
            return made
        if s.kind == "gps" and isinstance(msg, GpsFix) and self.navsat is not None:
            return self._gps(name, s, msg, self.filter.state)
        return []

    def _dead_reckon(self, t: float, v_forward_mps: float) -> None:
        """Advance the GPS model's dead reckoning: the last forward speed along the map yaw of then."""
        if self._dr_t is not None and self._dr_yaw is not None and t > self._dr_t:
            d = self._dr_v * (t - self._dr_t)
            self._dr[0] += d * math.cos(self._dr_yaw)
            self._dr[1] += d * math.sin(self._dr_yaw)
        if self._dr_t is None or t >= self._dr_t:
            self._dr_t, self._dr_v = t, v_forward_mps
            # the map yaw: the aligned IMU's (cheap), else the filter's (a configured heading)
            if self.aligner is not None:
                self._dr_yaw = None if self._raw_yaw is None else self._raw_yaw + self.aligner.offset_rad
            elif self.filter.initialized:
                self._dr_yaw = float(self.filter.state[S.YAW])

    def _fused_fix(self, t: float, pos: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The position and covariance a fix is fused with: its errors are correlated in time.

        Learned or known (white + Gauss-Markov) model: the pseudo-fix that puts the filter's position where
        the model's bank has the robot (dead reckoning + its offset), as uncertain as the bank says. Else the
        fix's own covariance widened by the correlation factor of gps_error_correlation_s.
        """
        if self.gps_model is None:
            dt = None if self._last_fix_t is None else t - self._last_fix_t
            return pos, cov * correlated_variance_factor(dt, self.gps_correlation_s)
        x, p = self.filter.state, self.filter.covariance
        prior = 0.5 * float(p[S.X, S.X] + p[S.Y, S.Y])
        # the bank starts where the filter is (the datum or the heading fit placed it), not from nothing
        start_var = self._start_var if self._start_var is not None else prior
        model, aligner = self.gps_model, self.aligner
        model.begin((float(x[S.X]) - self._dr[0], float(x[S.Y]) - self._dr[1]), start_var)
        if aligner is not None and aligner.aligned and not model.heading_on:
            # From here the bank refines the known heading offset with the GPS error it models (the window's
            # fit alone takes a wandering bias for a rotation): its error turns every dead-reckoned step.
            heading_var = aligner.start_variance()
            model.begin_heading(heading_var, aligner.lever_m())
            aligner.refine(0.0, heading_var)
        ox, oy, target_var = model.fuse(t, (float(pos[0]) - self._dr[0], float(pos[1]) - self._dr[1]),
                                        (self._dr[0], self._dr[1]))
        if not math.isfinite(target_var):
            return pos, cov * UNKNOWN_POSITION_VAR_M2  # out of order: as good as no fix
        if aligner is not None and model.heading_on:
            # the bank's estimate turns the heading from now on (the IMU yaw the map fuses, dead reckoning)
            delta, heading_var = model.take_heading()
            aligner.refine(delta, heading_var)
            self.heading_offset_rad = aligner.offset_rad
        zx, zy, var, raised = pseudo_fix((float(x[S.X]), float(x[S.Y])), prior,
                                         (self._dr[0] + ox, self._dr[1] + oy), target_var)
        # The pseudo-fix places the position only: its covariance with the other states is cleared first (the
        # map position does not enter the motion model, so nothing is lost for prediction), or the jump to the
        # bank's estimate would also turn the velocity and yaw and the track would drift off between fixes.
        # A filter surer than the bank (its process noise grew the variance less than the GPS error's
        # correlation keeps it) has its position variance raised to `raised`.
        k = math.sqrt(raised / max(prior, 1e-12)) if raised > prior else 1.0
        xy = p[np.ix_([S.X, S.Y], [S.X, S.Y])] * (k * k)
        p[[S.X, S.Y], :] = 0.0
        p[:, [S.X, S.Y]] = 0.0
        p[np.ix_([S.X, S.Y], [S.X, S.Y])] = xy
        self.filter.set_state(x, p, self.filter.last_time if self.filter.last_time is not None else t)
        if self.history is not None:
            self.history.amend()  # a late measurement's rewind replays the pseudo-fix from this state
        out = cov.copy()
        horizontal = 0.5 * (cov[0, 0] + cov[1, 1])
        out[:2, :2] = np.eye(2) * var
        out[2, :2] = out[:2, 2] = 0.0
        out[2, 2] = cov[2, 2] * var / max(horizontal, 1e-12)  # the vertical as much wider as the horizontal
        z = pos.copy()
        z[0], z[1] = zx, zy
        if self._smoothing_s > 0.0:
            k = 0.0 if self._bleed_t is None else math.exp(-max(t - self._bleed_t, 0.0) / self._smoothing_s)
            jump = (self._dr[0] + ox - float(x[S.X]), self._dr[1] + oy - float(x[S.Y]))
            self._bleed = [k * self._bleed[0] + jump[0], k * self._bleed[1] + jump[1]]
            self._bleed_t = t
        return z, out

    def _corrected(self, made: list[Measurement]) -> list[Measurement]:
        """IMU measurements with the heading offset added to their yaw (the map frame is then ENU)."""
        out = []
        offset = self.heading_offset_rad or 0.0
        for m in made:
            if m.update_mask[_YAW]:
                self._raw_yaw = float(m.vector[_YAW])
                if offset:
                    # a copy: the measurement may be shared with engines that fuse the IMU's own yaw
                    v = m.vector.copy()
                    v[_YAW] += offset
                    m = Measurement(m.t, v, m.covariance, m.update_mask, m.mahalanobis_threshold, m.gate, m.source)
            out.append(m)
        return out

    def _aligned_pose(self, name: str, fix: GpsFix, config: Sequence[bool], z_m: float, prior_rad: float,
                      state: np.ndarray) -> Measurement:
        """The pose once the heading is known: dead reckoning turned about the datum by the offset's change.

        The map then keeps its start where it was (the datum point), and is moved, as the datum window does,
        so that the fixes land where the fit put the robot: the map does not jump by the first fix's error.
        """
        assert self.aligner is not None and self.navsat is not None and self._raw_yaw is not None
        fitted = self.aligner.position_now()
        assert fitted is not None
        turn = self.aligner.offset_rad - prior_rad
        c, sn = math.cos(turn), math.sin(turn)
        ox, oy = self._datum_xy
        dx, dy = float(state[S.X]) - ox, float(state[S.Y]) - oy
        x, y = ox + c * dx - sn * dy, oy + sn * dx + c * dy
        self.navsat.shift_map((x - fitted[0], y - fitted[1], 0.0))
        vector = np.zeros(STATE_SIZE)
        vector[S.X], vector[S.Y], vector[S.Z] = x, y, z_m
        vector[S.YAW] = self._raw_yaw + self.aligner.offset_rad
        cov = np.zeros((STATE_SIZE, STATE_SIZE))
        cov[0:3, 0:3] = self.navsat.covariance_to_map(np.asarray(fix.cov_enu_m2).reshape(3, 3))
        # the yaw is set, not weighed: the filter's is the prior's, off by whatever the fit found
        cov[S.YAW, S.YAW] = 1e-6
        mask = [bool(v) for v in config[:3]] + [False] * (STATE_SIZE - 3)
        mask[S.YAW] = True
        return Measurement(fix.t, vector, cov, tuple(mask), math.inf, self.gate, name)

    def _gps(self, name: str, s: FusionSensorConfig, fix: GpsFix, state: np.ndarray) -> list[Measurement]:
        assert self.navsat is not None
        if not self.navsat.ready:
            if not self.filter.initialized:
                return []  # the datum needs the robot's pose in the map frame: wait for the first odometry
            # navsat_transform: the first good fix, the robot's map pose then, and the IMU heading fix the map.
            # With alignment the filter's yaw is already ENU (the offset is in its IMU yaw): no rotation.
            quat = self._last_imu_quat
            imu_yaw = yaw_from_quat(quat) if quat is not None else float(state[S.YAW])
            if self.aligner is not None:
                imu_yaw = float(state[S.YAW])
                self._datum_xy = (float(state[S.X]), float(state[S.Y]))
            # an unknown altitude (NaN) stays unknown: the first fix with one gives the datum its altitude
            self.navsat.set_datum_from_fix(fix.lat_deg, fix.lon_deg, fix.alt_m,
                                           (float(state[S.X]), float(state[S.Y]), 0.0), float(state[S.YAW]),
                                           imu_yaw)
            log.info("event=navsat_datum config=%s lat=%.7f lon=%.7f", self.name, fix.lat_deg, fix.lon_deg)
            if self._datum_window_s > 0.0:
                self._datum_t0 = fix.t
        rpy = (float(state[S.ROLL]), float(state[S.PITCH]), float(state[S.YAW]))
        if math.isfinite(fix.alt_m) and not self.navsat.altitude_known:
            self.navsat.set_datum_altitude(fix.lat_deg, fix.lon_deg, fix.alt_m, float(state[S.Z]), rpy)
        pos = self.navsat.geodetic_to_map(fix.lat_deg, fix.lon_deg, fix.alt_m, rpy)
        config: Sequence[bool] = s.config
        if not math.isfinite(float(pos[2])):
            # no measured altitude: z is not fused (a placeholder keeps the vector finite)
            pos[2] = float(state[S.Z])
            config = tuple(v and i != S.Z for i, v in enumerate(s.config))
        if self.aligner is not None:
            prior = self.aligner.offset_rad
            known = self.aligner.add_fix(float(pos[0]), float(pos[1]))
            self.heading_offset_rad = self.aligner.offset_rad
            if not self.aligner.aligned:
                # A fix through a wrong rotation would pull the map the wrong way: none is fused until then.
                return []
            if known and self._raw_yaw is not None and self.aligner.fit is not None:
                log.info("event=heading_aligned config=%s offset_deg=%.1f sigma_deg=%.1f travelled_m=%.1f",
                         self.name, math.degrees(self.aligner.offset_rad), math.degrees(self.aligner.sigma_rad),
                         self.aligner.travelled_m)
                self._last_fix_t = fix.t
                if self.fix_log is not None:
                    self.fix_log.append((fix.t, fix.lat_deg, fix.lon_deg, True))
                fit = self.aligner.fit
                self._start_var = fit.residual_sigma_m**2 / max(fit.inliers, 1)  # the fit's translation
                if self.gps_model is not None:
                    self.aligner.refined = True  # the bank refines the offset from the next fix (_fused_fix)
                return [self._aligned_pose(name, fix, config, float(pos[2]), prior, state)]
        if self._datum_t0 is not None:
            # Refining the datum: where each fix lands relative to where odometry and IMU put the robot. Over
            # a short drive that dead reckoning is good to decimetres, so the median of these offsets is the
            # first fix's error with the white noise (and any outlier) averaged out; the map then moves by it.
            self._datum_residuals.append(pos - np.array([state[S.X], state[S.Y], pos[2]]))
            self._datum_fixes.append(fix)
            if fix.t - self._datum_t0 < self._datum_window_s:
                return []
            residuals = np.array(self._datum_residuals)
            offset = np.median(residuals, axis=0)
            # the median of n: pi/2 times the variance of their mean (the residuals' own spread)
            self._start_var = 0.5 * math.pi * float(np.var(residuals[:, :2], axis=0).mean()) / len(residuals)
            self.navsat.shift_map(-offset)
            threshold = _threshold(s.pose_rejection_threshold)
            outlier = np.zeros(len(residuals), dtype=bool)
            if threshold != math.inf:
                # the window's outliers: far from the median by the gate on the fix's own covariance
                c = np.asarray(fix.cov_enu_m2).reshape(3, 3)[:2, :2]
                dev = residuals[:, :2] - offset[:2]
                d2 = np.einsum("ij,ij->i", dev @ np.linalg.inv(c), dev)
                outlier = d2 >= gate_threshold_sq(self.gate, threshold, 2)
                self.rejected += int(np.count_nonzero(outlier))
            # the window's other fixes made the datum: they count as fused (this last one is counted below)
            earlier = outlier[:-1]
            refused = int(np.count_nonzero(earlier))
            if refused:
                self.rejections.rejected(name, fix.t, refused)
            self.rejections.fused(name, fix.t, len(earlier) - refused)
            if self.fix_log is not None:
                self.fix_log.extend((f.t, f.lat_deg, f.lon_deg, not bad)
                                    for f, bad in zip(self._datum_fixes[:-1], earlier.tolist(), strict=True))
            log.info("event=navsat_datum_refined config=%s fixes=%d shift_x=%.2f shift_y=%.2f", self.name,
                     len(self._datum_residuals), -offset[0], -offset[1])
            self._datum_t0 = None
            self._datum_residuals = []
            self._datum_fixes = []
            # The robot is now where dead reckoning has it in the refined map, as uncertain as a fix (the
            # median keeps the slowly varying part of the GPS error): fuse that, not this one fix, which
            # would put its own white error back into the map pose.
            pos = np.array([state[S.X], state[S.Y], pos[2] - offset[2]])
        cov = self.navsat.covariance_to_map(np.asarray(fix.cov_enu_m2).reshape(3, 3))
        dims = [i for i in (S.X, S.Y, S.Z) if config[i] and not (i == S.Z and self.cfg.two_d_mode)]
        threshold = _threshold(s.pose_rejection_threshold)
        if dims and threshold != math.inf:
            # Gate on the fix's own covariance (an outlier is far from where this fix should be), before the
            # covariance is widened for correlation below, which would let outliers through.
            d = np.array(dims)
            y = pos[d] - state[d]
            innov = self.filter.covariance[np.ix_(d, d)] + cov[np.ix_(d, d)]
            if float(y @ np.linalg.solve(innov, y)) >= gate_threshold_sq(self.gate, threshold, len(dims)):
                if not self._reseeded(name, fix.t, pos, cov, state, gate_threshold_sq(self.gate, threshold, 2)):
                    self._refuse(name, fix)
                    return []
        self._refused_fixes.clear()  # this fix is fused: the streak, if any, is over
        fused_pos, fused_cov = self._fused_fix(fix.t, pos, cov)
        self._last_fix_t = fix.t
        if self.fix_log is not None:
            self.fix_log.append((fix.t, fix.lat_deg, fix.lon_deg, True))
        return [position_measurement(fix.t, fused_pos, fused_cov, config, gate=self.gate, source=name)]

    def _refuse(self, name: str, fix: GpsFix) -> None:
        """Count a fix the gate refused."""
        self.rejected += 1
        if self.fix_log is not None:
            self.fix_log.append((fix.t, fix.lat_deg, fix.lon_deg, False))
        self._count(name, fix.t, False)

    def _count(self, name: str, t: float, fused: bool) -> None:
        """Tally one measurement of sensor name; log when a long rejection streak starts and when it ends."""
        if fused:
            if self.rejections.fused(name, t):
                log.info("event=fusion_rejecting_ended config=%s sensor=%s", self.name, name)
        elif self.rejections.rejected(name, t):
            tally = self.rejections.tallies[name]
            log.warning("event=fusion_rejecting config=%s sensor=%s in_a_row=%d streak_s=%.1f: %s", self.name, name,
                        tally.in_a_row, tally.streak_s, tally.line(name))

    def _reseeded(self, name: str, t: float, pos: np.ndarray, cov: np.ndarray, state: np.ndarray,
                  gate_sq: float) -> bool:
        """Re-seed the map position from the fixes refused over the last reseed_after_s; True if it did.

        GPS refused for reseed_after_s in a row, and those fixes agreed on where a filter sure of itself is
        wrong (`reseed_offset`): the position moves by their median offset and takes the last fix's covariance.
        """
        if self._reseed_after_s <= 0.0:
            return False
        window = self._refused_fixes
        window.append((t, pos[:2] - state[:2], cov[:2, :2]))
        while window[0][0] < t - self._reseed_after_s:
            window.popleft()
        tally = self.rejections.tallies[name]
        # this fix is not counted yet: a streak starts at the last fused fix, or here if none was
        start = tally.streak_t0 if tally.in_a_row else tally.fused_t if math.isfinite(tally.fused_t) else t
        if t - start < self._reseed_after_s:
            return False
        p = self.filter.covariance
        median = reseed_offset(np.array([w[1] for w in window]), np.array([w[2] for w in window]), p[:2, :2],
                               gate_sq)
        if median is None:
            return False
        n = len(window)
        x = self.filter.state
        x[S.X] += median[0]
        x[S.Y] += median[1]
        p[[S.X, S.Y], :] = 0.0
        p[:, [S.X, S.Y]] = 0.0
        p[np.ix_([S.X, S.Y], [S.X, S.Y])] = cov[:2, :2]
        self.filter.set_state(x, p, self.filter.last_time if self.filter.last_time is not None else t)
        if self.history is not None:
            self.history = FusionHistory(self.filter, self.cfg.history_length_s)  # no rewinding past the re-seed
        self.reseeds += 1
        if self.gps_model is not None:
            self.gps_model.shift()
        window.clear()
        log.warning("event=gps_reseed config=%s fixes=%d shift_x=%.2f shift_y=%.2f: the map position was refused "
                    "by GPS for %.0f s; re-seeded from the fixes", self.name, n, median[0], median[1],
                    t - start)
        return True

    # -- integration --

    def step(self, now: float, lag_s: float = 0.0) -> FusedState | None:
        """Fuse everything queued up to `now - lag_s` in time order; the estimate at `now` (None before any data).

        lag_s > 0 (with predict_to_current_time) holds the newest measurements back that long, so ones that
        arrive a little late still come before them in time order instead of rewinding the filter; the
        estimate is the filter predicted from there to now. 0: everything queued up to now is fused.
        """
        last_seen = self._last_seen
        tallies = self.rejections.tallies
        horizon = now - lag_s if lag_s > 0.0 and self.cfg.predict_to_current_time else now
        while self._queue and self._queue[0][0] <= horizon:
            t_msg, _, name, msg = heapq.heappop(self._queue)
            if t_msg > last_seen.get(name, -math.inf):
                last_seen[name] = t_msg
            tally = tallies[name]
            for m in self._measurements(name, self.sensors[name], msg):
                ok = self._fuse(m)
                if ok:
                    self.accepted += 1
                else:
                    self.rejected += 1
                if ok and not tally.in_a_row:  # the common case, inline: the step runs at every message
                    tally.fused += 1
                    tally.fused_t = m.t
                else:
                    self._count(name, m.t, ok)
        if not self.filter.initialized:
            return None
        stopped = self._stop_if_wheels_silent(horizon)
        t = self.filter.last_time or now
        stale = self._last_measurement_t is None or horizon - self._last_measurement_t > self.cfg.sensor_timeout_s
        if (self.cfg.predict_to_current_time or stale) and now > t:
            # Predict a copy to now so the published estimate is current, without disturbing the filter's
            # own time (late measurements then rewind from where the data really is).
            xs, (p00, p01, p10, p11, pyaw) = self.filter.estimate(now)
            t = now
        else:
            xs, (p00, p01, p10, p11, pyaw) = self.filter.estimate(None)
        px, py = float(xs[S.X]), float(xs[S.Y])
        if self._smoothing_s > 0.0 and self._bleed_t is not None:
            # the GPS corrections not yet bled in (see _fused_fix), so the published track has no steps
            k = math.exp(-max(t - self._bleed_t, 0.0) / self._smoothing_s)
            px -= k * self._bleed[0]
            py -= k * self._bleed[1]
        lat = lon = None
        if self.navsat is not None and self.navsat.ready:
            lat, lon, _ = self.navsat.map_to_geodetic((px, py, 0.0))
        # positional: FusedState's field order (t, frame, config, x, y, z, yaw, vx, vy, vyaw, cov_xy, var_yaw,
        # roll, pitch, lat, lon); a third cheaper than keywords at 30 Hz per configuration
        silent = tuple(n for n, after_s in self._silence_s if not now - last_seen.get(n, -math.inf) <= after_s)
        if self._odometry:
            stale = stopped or all(n in silent for n in self._odometry)
        else:
            stale = len(silent) == len(self._silence_s)
        return FusedState(t, self.frame, self.name, px, py, xs[S.Z], xs[S.YAW], xs[S.VX], xs[S.VY],
                          xs[S.VYAW], ((p00, p01), (p10, p11)), pyaw, xs[S.ROLL], xs[S.PITCH], lat, lon, stale,
                          silent, self.aligned, self.heading_offset_rad)

    def _fuse(self, m: Measurement) -> bool:
        ok = self.history.process(m) if self.history is not None else self.filter.process(m)
        self._last_measurement_t = m.t
        return ok

    def _stop_if_wheels_silent(self, now: float) -> bool:
        """Hold the estimate at rest while every wheel sensor is silent at `now`; True while it does.

        robot_localization keeps predicting with the last velocity, and nothing else measures it, so a silent
        Arduino (a pulled cable) made the estimate drive on at 0.3 m/s (faster, with the acceleration state)
        while the rover stood: the firmware's watchdog neutralises the motors motor_timeout_ms after the last
        MOTOR frame, and the drive node commands zero without wheel speeds. After silent_after_s the rover is
        at rest: zero velocity and acceleration are fused then, and at every step while the silence lasts,
        so the estimate neither moves nor builds up the velocity variance (and the position's correlation with
        it) whose correction made the estimate jump when the wheels came back.
        """
        if not self._wheels:
            return False
        seen = [self._last_seen[n] for n in self._wheels if n in self._last_seen]
        if not seen:
            return False  # never driven: nothing to stop
        rest_t = max(seen) + self._stop_after_s
        if not now > rest_t:
            return False
        # the first one at the moment the rover is known to stand (independent of the step phase), then now
        first = self._standstill_t is None or self._standstill_t < rest_t
        for t in (rest_t, now) if first else (now,):
            self._fuse(standstill_measurement(t, STANDSTILL))
            self.standstills += 1
            self._standstill_t = t
        return True

    def status_rows(self) -> list[tuple[str, int, int, float]]:
        """(sensor, fused, rejected, rejected_streak_s) per sensor, in configuration order."""
        return [(n, t.fused, t.rejected, t.streak_s) for n, t in self.rejections.tallies.items()]

    @property
    def aligned(self) -> bool | None:
        """Map frame: whether the heading is known (configured, or fitted); None for an odom-frame filter."""
        if self.navsat is None:
            return None
        return True if self.aligner is None else self.aligner.aligned

    @property
    def state_size(self) -> int:
        """15: the robot_localization state."""
        return STATE_SIZE


def build_engines(config: Config, names: list[str] | None = None,
                  compiled: bool = False, native: bool = False) -> dict[str, FusionEngine]:
    """An engine per named configuration (all of them by default); compiled and native as FusionEngine's."""
    chosen = names or list(config.fusion.configs)
    unknown = [n for n in chosen if n not in config.fusion.configs]
    if unknown:
        raise KeyError(f"unknown fusion configuration(s) {unknown}; have {sorted(config.fusion.configs)}")
    shared = SharedConversions()
    return {n: FusionEngine(n, config.fusion.configs[n], config, shared, compiled, native) for n in chosen}


class ArrivalLag:
    """How long to hold measurements back so that most arrive before the filter passes their time.

    Per topic, the latest LATENCY_SAMPLES arrival latencies (clock time at arrival - the message's stamp);
    `lag_s` is the largest per-topic LATENCY_QUANTILE of them that is within max_s. A topic later than
    max_s is left out: waiting for it would delay every estimate, so its data rewinds the filter instead.
    Recomputed every `update` (the node's status period); 0 until a topic has enough samples.
    """

    LATENCY_SAMPLES = 256  # ~5 s of a 50 Hz sensor
    LATENCY_QUANTILE = 0.95
    MIN_SAMPLES = 20

    def __init__(self, max_s: float) -> None:
        self.max_s = max_s
        self.lag_s = 0.0
        self._latencies: dict[str, deque[float]] = {}
        self.quantiles: dict[str, float] = {}  # topic -> its latest latency quantile (s), for a person
        self.medians: dict[str, float] = {}  # topic -> its latest median latency (s), for a person

    def arrived(self, topic: str, latency_s: float) -> None:
        """One message of topic arrived latency_s after its stamp."""
        window = self._latencies.get(topic)
        if window is None:
            window = self._latencies[topic] = deque(maxlen=self.LATENCY_SAMPLES)
        window.append(latency_s)

    def update(self) -> float:
        """Recompute and return lag_s from the samples so far."""
        lag = 0.0
        for topic, window in self._latencies.items():
            if len(window) < self.MIN_SAMPLES:
                continue
            ordered = sorted(window)
            q = ordered[min(int(self.LATENCY_QUANTILE * len(ordered)), len(ordered) - 1)]
            self.quantiles[topic] = q
            self.medians[topic] = ordered[len(ordered) // 2]
            if q <= self.max_s:
                lag = max(lag, q)
        self.lag_s = max(lag, 0.0)
        return self.lag_s


class FusionNode:
    """The live fusion: the local and the global configuration, stepped at their frequency.

    On the wall clock the engines fuse with a lag (ArrivalLag, at most fusion.live_lag_max_s): measurements
    are held back until the other sensors' data of the same time has arrived, fused in time order, and the
    published estimate is the filter predicted to now. On a virtual clock (a headless scenario) messages
    arrive at their stamps and nothing is held back, so the run equals a replay of its recording.
    """

    def __init__(self, bus: Bus, config: Config, compiled: bool = False, clock: Clock | None = None,
                 lagged: bool | None = None, native: bool = True) -> None:
        """compiled and native as FusionEngine's: the daemon runs the planar filter's ahead-of-time kernels when
        they are built (else numpy), a headless scenario asks for compiled ones (numba's when those are not).

        clock: the monotonic clock by default. lagged: fuse with the arrival lag; None: when the clock is not a
        VirtualClock.
        """
        from roverd.clock import MONOTONIC, VirtualClock  # here: see TYPE_CHECKING above

        if clock is None:
            clock = MONOTONIC
        self.clock = clock
        f = config.fusion
        self._live = not isinstance(clock, VirtualClock)
        if lagged is None:
            lagged = self._live
        self.lag = ArrivalLag(f.live_lag_max_s) if lagged and f.live_lag_max_s > 0.0 else None
        names = [f.local] + ([f.global_name] if f.global_name and f.global_name != f.local else [])
        self.engines = build_engines(config, names, compiled, native)
        self.local = self.engines[f.local]
        self.global_ = self.engines.get(f.global_name) if f.global_name else None
        self._out_local = bus.get(FUSION_LOCAL)
        self._out_global = bus.get(FUSION_GLOBAL)
        self._out_status = bus.get(FUSION_STATUS)
        self._status_t = -math.inf
        self.cpu_s = 0.0  # this thread's CPU time in step (s), the bus listeners of its publications included
        self._counts_t: float | None = None
        self._counts: tuple[int, int, int, int, float] = (0, 0, 0, 0, 0.0)
        self._warned: tuple[tuple[str, str], ...] = ()  # (configuration, sensor) of the streaks reported
        self._unlisten = [
            bus.get(ODOM_WHEEL).listen("fusion", lambda m: self._add(ODOM_WHEEL.name, m)),
            bus.get(PHONE_IMU).listen("fusion", lambda m: self._add(PHONE_IMU.name, m)),
            bus.get(PHONE_GPS).listen("fusion", lambda m: self._add(PHONE_GPS.name, m)),
        ]

    def _add(self, topic: str, msg: Message) -> None:
        lag = self.lag
        if lag is not None:
            lag.arrived(topic, self.clock.now() - msg.t)
        for engine in self.engines.values():
            if topic in engine.sources():
                engine.add(topic, msg, seen=lag is not None)

    @property
    def lag_s(self) -> float:
        """How long (s) the engines currently hold measurements back (0: not lagged)."""
        return self.lag.lag_s if self.lag is not None else 0.0

    def counts(self) -> tuple[int, int, int, int]:
        """(measurements fused or refused, filter corrections incl. rewinds' replays, rewinds, measurements
        older than the history) over the live configurations."""
        measurements = corrections = rewinds = uncovered = 0
        for e in self.engines.values():
            measurements += e.accepted + e.rejected
            corrections += e.accepted + e.rejected
            if e.history is not None:
                corrections += e.history.replayed
                rewinds += e.history.rewinds
                uncovered += e.history.uncovered
        return measurements, corrections, rewinds, uncovered

    def _log_counts(self, now: float) -> None:
        """Every COUNTS_LOG_PERIOD_S: the fusion's work over the period, for a person tuning the lag."""
        if self._counts_t is None:
            self._counts_t, self._counts = now, (*self.counts(), self.cpu_s)
            return
        dt = now - self._counts_t
        if dt < COUNTS_LOG_PERIOD_S:
            return
        counts = (*self.counts(), self.cpu_s)
        m, c, r, u, cpu = (b - a for a, b in zip(self._counts, counts, strict=True))
        self._counts_t, self._counts = now, counts
        lag = self.lag
        p95 = ",".join(f"{k}:{v:.3f}" for k, v in lag.quantiles.items()) if lag else ""
        p50 = ",".join(f"{k}:{v:.3f}" for k, v in lag.medians.items()) if lag else ""
        log.info("event=fusion_counts period_s=%.1f lag_s=%.3f measurements=%d corrections=%d rewinds=%d "
                 "uncovered=%d cpu_pct=%.2f latency_p50_s=%s latency_p95_s=%s", dt, self.lag_s, m, c, r, u,
                 100.0 * cpu / dt, p50 or "-", p95 or "-")

    def step(self, now: float) -> None:
        """Integrate and publish both chains at time `now`."""
        cpu0 = time.thread_time()
        self._step(now)
        self.cpu_s += time.thread_time() - cpu0
        if self._live:
            self._log_counts(now)

    def _step(self, now: float) -> None:
        lag_s = self.lag_s
        est = self.local.step(now, lag_s)
        if est is not None:
            self._out_local.publish(est)
        if self.global_ is not None:
            g = self.global_.step(now, lag_s)
            if g is not None:
                self._out_global.publish(g)
        self._publish_status(now)

    def _publish_status(self, now: float) -> None:
        """fusion/status every STATUS_PERIOD_S, and at once when a sensor starts or stops being refused."""
        warned = tuple((n, s) for n, e in self.engines.items() for s, t in e.rejections.tallies.items() if t.warned)
        if now - self._status_t < STATUS_PERIOD_S and warned == self._warned:
            return
        self._status_t, self._warned = now, warned
        if self.lag is not None:
            self.lag.update()
        warnings = tuple(w for e in self.engines.values() for w in e.rejections.warnings())
        rows = [(name, *row) for name, e in self.engines.items() for row in e.status_rows()]
        self._out_status.publish(FusionStatus(
            now, tuple(r[0] for r in rows), tuple(r[1] for r in rows), tuple(r[2] for r in rows),
            tuple(r[3] for r in rows), tuple(r[4] for r in rows), warnings,
            sum(e.reseeds for e in self.engines.values()),
            tuple((n, m.white_sigma_m, m.bias_sigma_m, m.tau_s, m.fixes) for n, e in self.engines.items()
                  if e.gps_model is not None for m in (e.gps_model.learned(),))))

    async def run(self) -> None:
        """Step at the local configuration's frequency."""
        period = 1.0 / self.local.cfg.frequency_hz
        clock = self.clock
        next_tick = clock.now()
        while True:
            self.step(clock.now())
            next_tick += period
            if next_tick < clock.now() - period:
                next_tick = clock.now()
            await clock.sleep(max(next_tick - clock.now(), 0.0))

    def close(self) -> None:
        """Stop listening."""
        for unlisten in self._unlisten:
            unlisten()
