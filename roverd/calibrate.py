"""`roverd calibrate motors|ticks|track|pid`: check the wiring, measure odometry and wheel-loop constants, print TOML.

Each command runs the daemon's components as `roverd run` assembles them (`wiring.build`: the real serial link,
odometry, drive, sonar and fusion nodes; the simulator behind a pseudo-terminal with --sim; no HTTP API) in a
`ServiceGroup` with one calibration procedure as its job, stops them in the daemon's stages (motors first) and
prints the result with a config snippet. Nothing is written to the config file: paste the snippet in. The
procedures read the time from the components' clock, so tests run them on virtual time.

- motors: with the wheels off the ground and the drive node disabled, spin each side forward alone (bounded duty
  and time, raw drive/motor_cmd), read both encoders, and tell per side whether the motor and the encoder run
  forward; which way the wheels really turned comes from the simulator's truth, or is asked afterwards.
- ticks: drive straight about --distance-m under the drive node (cmd/vel source "auto"), stop, and divide each
  wheel's counts by the distance that wheel really rolled. The distance is the straight line between start and
  end (tape, --measured-m, stdin; GPS fixes averaged at both ends; or the simulator's truth); the phone's yaw
  change turns that chord into the arc and splits it between the wheels, so a slightly curved run is fine.
- track: spin in place --turns times; the phone's unwrapped yaw against the yaw the wheels imply with the
  geometric track gives the skid multiplier.
- pid: with the drive node disabled, an Astrom-Hagglund relay experiment on each wheel (raw drive/motor_cmd),
  then SIMC gains from it, verified by a 0 -> 0.5 m/s step through a drive node with the new gains.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import math
import statistics
import sys
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from roverd import config as config_mod
from roverd import logs, wiring
from roverd.bus import Bus
from roverd.clock import MONOTONIC, Clock
from roverd.config import Config
from roverd.core.autotune import RelayExperiment, RelayParams, RelayResult, tune_from_relay
from roverd.core.kinematics import sinc_half
from roverd.core.odometry import OdometryParams
from roverd.core.pid import PidGains
from roverd.core.rotations import yaw_from_quat
from roverd.host import RunOptions, ServiceFailed, ServiceGroup
from roverd.messages import ArduinoStatus, CmdVel, EncoderTicks, GpsFix, ImuSample, MotorCmd, SimTruth, WheelOdom
from roverd.nodes.drive import DriveNode
from roverd.nodes.odometry import RawOdometry
from roverd.nodes.safety import Safety
from roverd.progress import Progress, shown_at
from roverd.runtime import Runtime
from roverd.topics import (
    ARDUINO_ENCODERS,
    ARDUINO_STATUS,
    CMD_VEL,
    LINK_ARDUINO,
    MOTOR_CMD,
    ODOM_WHEEL,
    PHONE_GPS,
    PHONE_IMU,
    SIM_TRUTH,
)

if TYPE_CHECKING:
    from roverd.sim.service import Simulator

log = logging.getLogger(__name__)

T = TypeVar("T")
CMD_PERIOD_S = 0.05  # cmd/vel is re-sent at 20 Hz, well inside the drive node's auto timeout
STOPPED_MPS = 0.005  # both measured wheel speeds below this for STOPPED_HOLD_S: the rover stands still
STOPPED_HOLD_S = 0.4
STEP_TARGET_MPS = 0.5
STEP_BAND = 0.05  # the Done-when: within 5 % in at most 0.5 s, overshoot at most 10 %
STEP_SETTLE_MAX_S = 0.5
STEP_OVERSHOOT_MAX = 0.10


class CalibrationError(RuntimeError):
    """The calibration could not be done (no link, no phone, the rover did not move, ...)."""


# --- pure maths -------------------------------------------------------------------------------------------


def wheel_distances_from_chord(chord_m: float, dyaw_rad: float, effective_track_m: float) -> tuple[float, float]:
    """Distances rolled by (left, right) wheels, m, on a constant-curvature run of chord chord_m turning dyaw."""
    # Arc length s = chord / (sin(dyaw/2) / (dyaw/2)); the wheels roll s -+ dyaw b / 2 (b effective track).
    arc_m = chord_m / sinc_half(dyaw_rad)
    half = 0.5 * dyaw_rad * effective_track_m
    return arc_m - half, arc_m + half


def ticks_per_m(
    left_ticks: int, right_ticks: int, chord_m: float, dyaw_rad: float, effective_track_m: float
) -> tuple[float, float]:
    """(left, right) counts per metre from each wheel's counts over a run of chord chord_m, m, turning dyaw rad."""
    left_m, right_m = wheel_distances_from_chord(chord_m, dyaw_rad, effective_track_m)
    if left_m <= 0 or right_m <= 0 or left_ticks <= 0 or right_ticks <= 0:
        raise CalibrationError("a wheel did not roll forward: drive a longer, straighter run")
    return left_ticks / left_m, right_ticks / right_m


def skid_multiplier(left_m: float, right_m: float, yaw_change_rad: float, track_m: float) -> float:
    """Effective / geometric track from wheel distances, m, and the true yaw change, rad, of a spin."""
    # The wheels alone, on the geometric track, imply (R - L) / track; the body turned less by the multiplier.
    if abs(yaw_change_rad) < 1.0:
        raise CalibrationError(f"the rover turned only {yaw_change_rad:.2f} rad: spin at least one turn")
    return (right_m - left_m) / track_m / yaw_change_rad


@dataclass
class YawUnwrapper:
    """Accumulates a wrapped angle stream into a continuous one, rad (steps assumed below pi)."""

    value_rad: float | None = None
    _last: float | None = None

    def update(self, wrapped_rad: float) -> float:
        """Feed a wrapped angle, rad; returns the continuous angle, rad."""
        if self._last is None or self.value_rad is None:
            self.value_rad = wrapped_rad
        else:
            self.value_rad += math.remainder(wrapped_rad - self._last, math.tau)
        self._last = wrapped_rad
        return self.value_rad


@dataclass(frozen=True)
class StepMetrics:
    """A step response: when it entered and stayed in the band, its overshoot and its final value."""

    settle_s: float  # from the step to the last entry into target +- band (inf: never settled)
    overshoot: float  # (peak - target) / target, >= 0
    final_mps: float  # mean over the last quarter of the record


def step_metrics(
    t_s: Sequence[float], v_mps: Sequence[float], t0_s: float, target_mps: float, band: float = STEP_BAND
) -> StepMetrics:
    """Settling time to within band x target (s after t0_s), overshoot fraction and final value of a step."""
    pts = [(t, v) for t, v in zip(t_s, v_mps, strict=True) if t >= t0_s]
    if len(pts) < 4:
        raise CalibrationError("too few samples after the step")
    tol = band * abs(target_mps)
    outside = [i for i, (_, v) in enumerate(pts) if abs(v - target_mps) > tol]
    if not outside:
        settle = pts[0][0] - t0_s
    elif outside[-1] == len(pts) - 1:
        settle = math.inf
    else:
        settle = pts[outside[-1] + 1][0] - t0_s
    peak = max(v for _, v in pts) if target_mps > 0 else -min(v for _, v in pts)
    tail = [v for t, v in pts if t >= pts[-1][0] - 0.25 * (pts[-1][0] - t0_s)]
    return StepMetrics(settle, max(0.0, (peak - abs(target_mps)) / abs(target_mps)), statistics.fmean(tail))


def speeds_from_counts(
    log: Sequence[tuple[float, int, int, int]], left_ticks_per_m: float, right_ticks_per_m: float,
    window_s: float = 0.2,
) -> list[tuple[float, float, float]]:
    """(laptop t s, left m/s, right m/s) from (t, device_ms, left, right) counts: centred differences over window_s.

    The firmware's clock times the counts, so the serial link's delivery jitter does not enter; the laptop time
    of device time zero is the smallest receipt-minus-device time (a frame is never received before it is sent).
    """
    if len(log) < 3:
        return []
    dev = [d / 1000.0 for _, d, _, _ in log]
    offset = min(t - d for (t, _, _, _), d in zip(log, dev, strict=True))
    out = []
    half = 0.5 * window_s
    j = k = 0
    for d in dev:
        if d - dev[0] < half or dev[-1] - d < half:
            continue
        while dev[j + 1] <= d - half:
            j += 1
        while dev[k] < d + half:
            k += 1
        span = dev[k] - dev[j]
        out.append((d + offset, (log[k][2] - log[j][2]) / left_ticks_per_m / span,
                    (log[k][3] - log[j][3]) / right_ticks_per_m / span))
    return out


def geometry_snippet(left_ticks_per_m: float, right_ticks_per_m: float) -> str:
    """The [geometry] lines of a ticks calibration."""
    return f"[geometry]\nleft_ticks_per_m = {left_ticks_per_m:.2f}\nright_ticks_per_m = {right_ticks_per_m:.2f}\n"


def track_snippet(multiplier: float) -> str:
    """The [geometry] line of a track calibration."""
    return f"[geometry]\nskid_multiplier = {multiplier:.3f}\n"


def pid_snippet(g: PidGains) -> str:
    """The [drive.pid] lines of a PID calibration."""
    return (
        "[drive.pid]\n"
        f"kff = {g.kff:.4f}\nkp = {g.kp:.4f}\nki = {g.ki:.4f}\nkd = {g.kd:.4f}\n"
        f"reference_tau_s = {g.reference_tau_s:.4f}\nmeasurement_lag_s = {g.measurement_lag_s:.4f}\n"
    )


def mean_gains(gains: Sequence[PidGains]) -> PidGains:
    """One set of gains for both wheels (the config has one [drive.pid]): the mean of each term."""
    g0 = gains[0]

    def m(name: str) -> float:
        return statistics.fmean(float(getattr(g, name)) for g in gains)

    return PidGains(kff=m("kff"), kp=m("kp"), ki=m("ki"), kd=m("kd"), derivative_tau_s=g0.derivative_tau_s,
                    reference_tau_s=m("reference_tau_s"), measurement_lag_s=m("measurement_lag_s"),
                    measurement_window_s=g0.measurement_window_s, output_limit=g0.output_limit,
                    deadband=g0.deadband, stop_speed_mps=g0.stop_speed_mps)


def with_gains(cfg: Config, g: PidGains) -> Config:
    """cfg with [drive.pid] replaced by the feedback and model terms of g."""
    pid = cfg.drive.pid.model_copy(update={"kff": g.kff, "kp": g.kp, "ki": g.ki, "kd": g.kd,
                                           "reference_tau_s": g.reference_tau_s,
                                           "measurement_lag_s": g.measurement_lag_s})
    return cfg.model_copy(update={"drive": cfg.drive.model_copy(update={"pid": pid})})


def as_step(cfg: Config) -> Config:
    """cfg with the linear acceleration and jerk limits lifted, so a cmd/vel step is a wheel-target step."""
    drive = cfg.drive.model_copy(update={"max_linear_accel_mps2": 1000.0, "max_linear_jerk_mps3": None})
    return cfg.model_copy(update={"drive": drive})


def with_ticks(cfg: Config, left_ticks_per_m: float, right_ticks_per_m: float) -> Config:
    """cfg with calibrated ticks per metre."""
    geo = cfg.geometry.model_copy(update={"left_ticks_per_m": left_ticks_per_m, "right_ticks_per_m": right_ticks_per_m})
    return cfg.model_copy(update={"geometry": geo})


# --- watching the bus -------------------------------------------------------------------------------------


class Probe:
    """What the procedures read from the bus: tick totals, phone yaw, wheel speeds, truth, GPS fixes."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        # Our own unwrapping of the raw counts, by the odometry node's rule (wraps and firmware resets), with
        # default parameters: only the tick totals are read, and they do not depend on the calibration.
        self._counter = RawOdometry(OdometryParams())
        self.left_ticks = 0
        self.right_ticks = 0
        self.encoder_samples = 0
        self.odom: WheelOdom | None = None
        self.odom_log: list[tuple[float, float, float]] = []  # (t, left m/s, right m/s) while recording
        self.count_log: list[tuple[float, int, int, int]] = []  # (t, device_ms, left, right totals) while recording
        self.recording = False
        self.yaw = YawUnwrapper()
        self.gyro_yaw_rad = 0.0  # integral of the gyro's z rate, a fallback without a rotation vector
        self._gyro_t: float | None = None
        self.imu_samples = 0
        self.truth: SimTruth | None = None
        self.fixes: list[GpsFix] = []
        self.connected = asyncio.Event()
        self._unlisten = [
            bus.get(ARDUINO_ENCODERS).listen("calibrate", self._on_encoders),
            bus.get(ARDUINO_STATUS).listen("calibrate", self._on_status),
            bus.get(ODOM_WHEEL).listen("calibrate", self._on_odom),
            bus.get(PHONE_IMU).listen("calibrate", self._on_imu),
            bus.get(PHONE_GPS).listen("calibrate", self.fixes.append),
            bus.get(SIM_TRUTH).listen("calibrate", self._on_truth),
        ]

    def close(self) -> None:
        """Stop listening."""
        for u in self._unlisten:
            u()

    def _on_encoders(self, msg: EncoderTicks) -> None:
        r = self._counter.on_encoders(msg)
        self.left_ticks, self.right_ticks = r.left_ticks_total, r.right_ticks_total
        self.encoder_samples += 1
        if self.recording:
            self.count_log.append((msg.t, msg.device_ms, self.left_ticks, self.right_ticks))

    def _on_status(self, msg: ArduinoStatus) -> None:
        self._counter.on_status(msg)
        if msg.connected:
            self.connected.set()

    def _on_odom(self, msg: WheelOdom) -> None:
        self.odom = msg
        if self.recording:
            self.odom_log.append((msg.t, msg.left_mps, msg.right_mps))

    def _on_imu(self, msg: ImuSample) -> None:
        if msg.orientation_xyzw is not None:
            self.yaw.update(yaw_from_quat(msg.orientation_xyzw))
            self.imu_samples += 1
        if msg.angular_velocity_rps is not None:
            if self._gyro_t is not None and 0.0 < msg.t - self._gyro_t < 0.5:
                self.gyro_yaw_rad += msg.angular_velocity_rps[2] * (msg.t - self._gyro_t)
            self._gyro_t = msg.t

    def _on_truth(self, msg: SimTruth) -> None:
        self.truth = msg

    def phone_yaw(self) -> float | None:
        """The continuous phone yaw, rad (rotation vector; the integrated gyro if there is none)."""
        if self.yaw.value_rad is not None:
            return self.yaw.value_rad
        return self.gyro_yaw_rad if self._gyro_t is not None else None

    def stopped(self) -> bool:
        """Both measured wheel speeds are (nearly) zero."""
        o = self.odom
        return o is not None and abs(o.left_mps) < STOPPED_MPS and abs(o.right_mps) < STOPPED_MPS


async def wait_for(pred: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02,
                   clock: Clock = MONOTONIC) -> None:
    """Poll pred until it holds; CalibrationError naming `what` after timeout_s, s of clock."""
    deadline = clock.now() + timeout_s
    while not pred():
        if clock.now() > deadline:
            raise CalibrationError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        await clock.sleep(poll_s)


# --- running a procedure next to the daemon's components ----------------------------------------------------


@dataclass
class CalibrationRun:
    """What a procedure works with: the running components' bus, config, runtime and clock, and the components."""

    config: Config
    bus: Bus
    runtime: Runtime
    components: wiring.Components

    @property
    def clock(self) -> Clock:
        """The clock every component runs on (monotonic, or virtual in tests)."""
        return self.runtime.clock

    @property
    def simulator(self) -> Simulator | None:
        """The simulator behind the pty (with --sim), else None."""
        return self.components.simulator


async def run_in_daemon(
    config: Config,
    options: RunOptions,
    procedure: Callable[[CalibrationRun, Probe], Awaitable[T]],
    disabled: Sequence[str] = (),
    connect_timeout_s: float = 15.0,
) -> T:
    """Run the daemon's components (`wiring.build`, no HTTP API) with `procedure` as the job; its result.

    The components run in a ServiceGroup on options.clock: when the procedure ends (or fails) they stop in the
    daemon's stages, the motors first. Services named in `disabled` are not started.
    """
    bus = Bus()
    runtime = Runtime(config=config, bus=bus, clock=options.clock)
    host = ServiceGroup(config.shutdown, clock=options.clock, disabled=disabled)
    probe = Probe(bus)
    try:
        components = wiring.build(host, bus, config, runtime, options)
        run = CalibrationRun(config, bus, runtime, components)

        async def job() -> T:
            await wait_for(lambda: probe.connected.is_set() and probe.odom is not None, connect_timeout_s,
                           "the Arduino link and wheel odometry", clock=run.clock)
            return await procedure(run, probe)

        try:
            return await host.run(job())
        except ServiceFailed as exc:
            raise CalibrationError(f"{exc}: the calibration needs every component running") from exc
    finally:
        probe.close()


async def drive_until(
    bus: Bus, linear_mps: float, angular_rps: float, until: Callable[[], bool], timeout_s: float,
    clock: Clock = MONOTONIC,
) -> None:
    """Send cmd/vel (source auto) at 20 Hz until `until()` holds; CalibrationError after timeout_s, s."""
    topic = bus.get(CMD_VEL)
    deadline = clock.now() + timeout_s
    while not until():
        if clock.now() > deadline:
            topic.publish(CmdVel(t=clock.now(), linear_mps=0.0, angular_rps=0.0, source="auto"))
            raise CalibrationError(f"the drive did not finish within {timeout_s:.0f} s")
        topic.publish(CmdVel(t=clock.now(), linear_mps=linear_mps, angular_rps=angular_rps, source="auto"))
        await clock.sleep(CMD_PERIOD_S)


async def stop_and_settle(bus: Bus, probe: Probe, timeout_s: float = 10.0, clock: Clock = MONOTONIC) -> None:
    """Command zero (source auto) until the wheels have stood still for STOPPED_HOLD_S, plus a truth refresh."""
    still_since: list[float] = []

    def settled() -> bool:
        now = clock.now()
        if not probe.stopped():
            still_since.clear()
            return False
        if not still_since:
            still_since.append(now)
        return now - still_since[0] >= STOPPED_HOLD_S

    await drive_until(bus, 0.0, 0.0, settled, timeout_s, clock)


# --- ticks ------------------------------------------------------------------------------------------------

MeasureFn = Callable[[CalibrationRun, Probe, Literal["start", "end"]], Awaitable[tuple[float, float] | None]]


@dataclass(frozen=True)
class TicksResult:
    """A ticks calibration: per-wheel counts per metre and what they came from."""

    left_ticks_per_m: float
    right_ticks_per_m: float
    left_ticks: int
    right_ticks: int
    chord_m: float
    dyaw_rad: float


def truth_position(probe: Probe) -> tuple[float, float]:
    """The simulator's true position (m, m) in its world frame."""
    if probe.truth is None:
        raise CalibrationError("no sim/truth: --sim measures with the simulator's truth only")
    return probe.truth.x_m, probe.truth.y_m


async def gps_position(probe: Probe, average_s: float, clock: Clock = MONOTONIC) -> tuple[float, float]:
    """Mean of the GPS fixes over average_s, s, standing still, as (lat deg, lon deg)."""
    start = len(probe.fixes)
    await clock.sleep(average_s)
    fixes = probe.fixes[start:]
    if len(fixes) < 3:
        raise CalibrationError(f"only {len(fixes)} GPS fixes in {average_s:.0f} s")
    # The median per axis resists the occasional outlier fix better than the mean.
    return statistics.median(f.lat_deg for f in fixes), statistics.median(f.lon_deg for f in fixes)


def geodesic_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Distance, m, between two (lat deg, lon deg) points on WGS84."""
    from pyproj import Geod

    return float(Geod(ellps="WGS84").inv(a[1], a[0], b[1], b[0])[2])


@dataclass(frozen=True)
class StraightRun:
    """One straight drive: counts, phone yaw change, the measured chord (if measured here) and odometry's."""

    left_ticks: int
    right_ticks: int
    dyaw_rad: float
    chord_m: float | None  # straight-line distance from the simulator's truth or GPS; None: ask the user
    odom_chord_m: float  # the same as the daemon's odom/wheel pose saw it


async def drive_straight(
    daemon: CalibrationRun,
    probe: Probe,
    distance_m: float = 10.0,
    speed_mps: float = 0.4,
    source: Literal["sim", "gps", "given"] = "given",
    gps_average_s: float = 30.0,
    progress: Progress | None = None,
) -> StraightRun:
    """Drive straight about distance_m, m, at speed_mps, m/s (cmd/vel auto) and stop; what was measured.

    progress, if given, follows the metres driven (of distance_m) and is closed when the rover stops.
    """
    bus, cfg, clock = daemon.bus, daemon.config, daemon.clock
    await stop_and_settle(bus, probe, clock=clock)
    start: tuple[float, float] | None = None
    if source == "sim":
        start = truth_position(probe)
    elif source == "gps":
        start = await gps_position(probe, gps_average_s, clock)
    yaw0, l0, r0 = probe.phone_yaw(), probe.left_ticks, probe.right_ticks
    assert probe.odom is not None
    o0 = probe.odom
    nominal = 0.5 * (cfg.geometry.ticks_per_m("left") + cfg.geometry.ticks_per_m("right"))
    # Stop early by the distance the drive node's stop ramp and the motor lag still roll.
    braking_m = speed_mps**2 / (2.0 * cfg.drive.max_linear_accel_mps2) + 0.1 * speed_mps

    def far_enough() -> bool:
        driven_m = 0.5 * (probe.left_ticks - l0 + probe.right_ticks - r0) / nominal
        if progress is not None:
            progress.update(driven_m)
        return driven_m >= distance_m - braking_m

    await drive_until(bus, speed_mps, 0.0, far_enough, timeout_s=5.0 * distance_m / speed_mps + 10.0, clock=clock)
    await stop_and_settle(bus, probe, clock=clock)
    if progress is not None:
        progress.close()
    await clock.sleep(0.25)  # the truth is published at 10 Hz: let it catch up with the stop
    yaw1 = probe.phone_yaw()
    dyaw = 0.0 if yaw0 is None or yaw1 is None else yaw1 - yaw0
    if yaw0 is None:
        log.warning("event=calibrate_no_phone_yaw action=assume_straight")
    chord: float | None = None
    if source == "sim" and start is not None:
        x, y = truth_position(probe)
        chord = math.hypot(x - start[0], y - start[1])
    elif source == "gps" and start is not None:
        chord = geodesic_m(start, await gps_position(probe, gps_average_s, clock))
    o1 = probe.odom
    return StraightRun(probe.left_ticks - l0, probe.right_ticks - r0, dyaw, chord,
                       math.hypot(o1.x_m - o0.x_m, o1.y_m - o0.y_m))


def ticks_result(cfg: Config, left: int, right: int, dyaw_rad: float, chord_m: float) -> TicksResult:
    """Counts per metre from a ticks drive and its measured chord, with the configured effective track."""
    b = cfg.geometry.track_m * cfg.geometry.skid_multiplier
    lt, rt = ticks_per_m(left, right, chord_m, dyaw_rad, b)
    return TicksResult(lt, rt, left, right, chord_m, dyaw_rad)


# --- track ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackResult:
    """A track calibration: the skid multiplier and the yaw changes it came from."""

    skid_multiplier: float
    phone_yaw_rad: float
    wheel_yaw_rad: float  # (R - L) / geometric track


async def calibrate_track(daemon: CalibrationRun, probe: Probe, turns: float = 3.0,
                          rate_rps: float = 1.0) -> TrackResult:
    """Spin in place `turns` times at rate_rps, rad/s (as commanded); phone yaw vs wheels -> multiplier."""
    bus, cfg, clock = daemon.bus, daemon.config, daemon.clock
    await wait_for(lambda: probe.phone_yaw() is not None, 10.0, "the phone's orientation (phone/imu)", clock=clock)
    await stop_and_settle(bus, probe, clock=clock)
    yaw0 = probe.phone_yaw()
    l0, r0 = probe.left_ticks, probe.right_ticks
    assert yaw0 is not None
    goal = turns * math.tau
    # The phone's yaw is the body's: stop when it has turned enough, less what the stop ramp still turns.
    coast = rate_rps**2 / (2.0 * cfg.drive.max_angular_accel_rps2)

    def turned() -> bool:
        y = probe.phone_yaw()
        return y is not None and abs(y - yaw0) >= goal - coast

    await drive_until(bus, 0.0, rate_rps, turned, timeout_s=4.0 * goal / rate_rps + 10.0, clock=clock)
    await stop_and_settle(bus, probe, clock=clock)
    yaw1 = probe.phone_yaw()
    assert yaw1 is not None
    g = cfg.geometry
    left_m = (probe.left_ticks - l0) / g.ticks_per_m("left")
    right_m = (probe.right_ticks - r0) / g.ticks_per_m("right")
    mult = skid_multiplier(left_m, right_m, yaw1 - yaw0, g.track_m)
    return TrackResult(mult, yaw1 - yaw0, (right_m - left_m) / g.track_m)


# --- pid --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PidResult:
    """A relay auto-tune: per-wheel experiments and gains, the gains for the config, and the verification."""

    relays: dict[str, RelayResult]
    wheel_gains: dict[str, PidGains]
    gains: PidGains
    step: dict[str, StepMetrics] = field(default_factory=dict)

    @property
    def meets_step_spec(self) -> bool:
        """Every verified wheel settles within 5 % in 0.5 s with at most 10 % overshoot."""
        return bool(self.step) and all(
            m.settle_s <= STEP_SETTLE_MAX_S and m.overshoot <= STEP_OVERSHOOT_MAX
            for w, m in self.step.items() if w in ("left", "right")
        )


async def relay_autotune(
    daemon: CalibrationRun, probe: Probe, wheels: Sequence[str] = ("left", "right"),
    relay: RelayParams | None = None,
) -> dict[str, RelayResult]:
    """Relay experiments on the given wheels at once, publishing drive/motor_cmd directly (drive node off)."""
    cfg = daemon.config
    relay = relay or RelayParams(bias=min(0.9, max(0.25, cfg.drive.pid.kff * 0.5)), cycles=12)
    experiments = {w: RelayExperiment(relay) for w in wheels}
    motor = daemon.bus.get(MOTOR_CMD)
    period = 1.0 / cfg.drive.rate_hz
    held: dict[str, float] = {}
    recent: dict[str, list[float]] = {w: [] for w in wheels}
    clock = daemon.clock
    last = clock.now()
    next_tick = last
    try:
        while not all(e.done for e in experiments.values()):
            now = clock.now()
            dt, last = max(now - last, 1e-4), now
            o = probe.odom
            if o is None or now - o.t > 0.3:
                raise CalibrationError("no wheel speeds during the relay experiment")
            cmd = {"left": 0.0, "right": 0.0}
            for w, e in experiments.items():
                if e.done:
                    # Keep a finished wheel rolling at its mean command so the rover does not pivot.
                    cmd[w] = held.setdefault(w, statistics.fmean(recent[w][-50:]) if recent[w] else 0.0)
                else:
                    cmd[w] = e.step(o.left_mps if w == "left" else o.right_mps, dt)
                    recent[w].append(cmd[w])
            motor.publish(MotorCmd(t=now, left=cmd["left"], right=cmd["right"]))
            next_tick += period
            await clock.sleep(max(next_tick - clock.now(), 0.0))
    finally:
        motor.publish(MotorCmd(t=clock.now(), left=0.0, right=0.0))
    # Let the wheels stop with zeros flowing (the link repeats the last command only while it is fresh).
    deadline = clock.now() + 5.0
    while not probe.stopped() and clock.now() < deadline:
        motor.publish(MotorCmd(t=clock.now(), left=0.0, right=0.0))
        await clock.sleep(period)
    return {w: e.result(deadband=cfg.drive.pid.deadband, measurement_window_s=cfg.odometry.velocity_window_s)
            for w, e in experiments.items()}


async def step_response(
    daemon: CalibrationRun, probe: Probe, target_mps: float = STEP_TARGET_MPS, hold_s: float = 2.0,
    config: Config | None = None,
) -> dict[str, StepMetrics]:
    """Step cmd/vel 0 -> target_mps, m/s, for hold_s, s; settling and overshoot of each measured wheel speed.

    With `config`, a drive node with that config runs for the step (the daemon's own must be disabled).
    """
    bus, clock = daemon.bus, daemon.clock
    node_task: asyncio.Task[None] | None = None
    if config is not None:
        safety = daemon.runtime.safety or Safety(bus, clock=clock)
        node = DriveNode(bus, config, safety, daemon.runtime, clock=clock)
        node_task = asyncio.create_task(node.run(), name="calibrate_drive")
    try:
        await stop_and_settle(bus, probe, clock=clock)
        probe.odom_log.clear()
        probe.count_log.clear()
        probe.recording = True
        t0 = clock.now()
        await drive_until(bus, target_mps, 0.0, lambda: clock.now() - t0 >= hold_s, hold_s + 5.0, clock)
        probe.recording = False
        await stop_and_settle(bus, probe, clock=clock)
    finally:
        probe.recording = False
        if node_task is not None:
            node_task.cancel()
            await asyncio.gather(node_task, return_exceptions=True)
            node.close()
    # Judged on the wheel speeds the encoder counts give on the firmware's clock (odom/wheel's own estimate
    # carries the serial delivery jitter, several percent over its 0.1 s window); odom/wheel's is kept too.
    g = (config or daemon.config).geometry
    speeds = speeds_from_counts(probe.count_log, g.ticks_per_m("left"), g.ticks_per_m("right"))
    out: dict[str, StepMetrics] = {}
    for name, rows in (("", speeds), ("odom_", probe.odom_log)):
        rows = [r for r in rows if r[0] <= t0 + hold_s]
        t = [r[0] for r in rows]
        out[name + "left"] = step_metrics(t, [r[1] for r in rows], t0, target_mps)
        out[name + "right"] = step_metrics(t, [r[2] for r in rows], t0, target_mps)
    return out


async def calibrate_pid(daemon: CalibrationRun, probe: Probe, wheel: str = "both",
                        verify: bool = True) -> PidResult:
    """Relay auto-tune, SIMC gains, and (verify) a step with them; run with the drive node disabled."""
    wheels = ("left", "right") if wheel == "both" else (wheel,)
    relays = await relay_autotune(daemon, probe, wheels)
    cfg = daemon.config
    wheel_gains = {
        w: tune_from_relay(r, "simc", deadband=cfg.drive.pid.deadband) for w, r in relays.items()
    }
    gains = mean_gains(list(wheel_gains.values()))
    # Judged as the Done-when's step of the wheel target (the acceleration limit would only add its ramp).
    step = await step_response(daemon, probe, config=as_step(with_gains(cfg, gains))) if verify else {}
    return PidResult(relays, wheel_gains, gains, step)


# --- motors -----------------------------------------------------------------------------------------------

MOTOR_DUTY_MAX = 0.5  # the most `calibrate motors` will command: half speed, wheels in the air
MOTOR_SPIN_MAX_S = 3.0
MOTOR_MIN_COUNTS = 20  # a tenth of a wheel turn: fewer counts in a spin is "did not count"
MOTOR_STALE_S = 0.3  # no encoder counts for this long during a spin: stop (the link reports silence as well)
MOTOR_PAUSE_S = 1.0  # standing still between the two sides, so whoever watches can tell them apart
MOTOR_SETTLE_S = 3.0  # the wheels must stand still within this before a spin, and after it
SIM_STILL_MPS = 0.01  # the simulator's true wheel speed below this: the wheel did not turn
Side = Literal["left", "right"]
Observed = Literal["forward", "backward", "still"]
WIRING = {"left": "Sabertooth S1 on pin 5, encoder A/B on pins 3/7",
          "right": "Sabertooth S2 on pin 6, encoder A/B on pins 2/4"}


@dataclass(frozen=True)
class SideSpin:
    """One side spun forward alone: the counts of both encoders and what the wheels were seen to do."""

    side: Side
    duty: float
    duration_s: float
    own_counts: int  # this side's encoder, as the link publishes it (configured inversions applied)
    other_counts: int  # the other side's encoder over the same spin
    observed: Observed | None  # the simulator's truth or the watcher's answer; None: nobody said


@dataclass(frozen=True)
class SideVerdict:
    """What a spin says about one side: each part's direction and the config keys that fix it."""

    side: Side
    motor_reversed: bool | None  # None: not known from this spin
    encoder_reversed: bool | None
    problem: str | None  # a fault no config key fixes, or what is still unknown; None: this side is right
    changes: dict[str, bool] = field(default_factory=dict)  # arduino.KEY -> new value

    @property
    def ok(self) -> bool:
        """Motor and encoder both run forward with a forward command, as configured."""
        return self.problem is None and not self.changes


def judge_spin(spin: SideSpin, invert_motor: bool, invert_encoder: bool) -> SideVerdict:
    """The verdict on one side from its spin and the side's current arduino.invert_* values."""
    side, other = spin.side, ("right" if spin.side == "left" else "left")
    own, cross = abs(spin.own_counts) >= MOTOR_MIN_COUNTS, abs(spin.other_counts) >= MOTOR_MIN_COUNTS
    seen = spin.observed
    motor_key, encoder_key = f"invert_{side}_motor", f"invert_{side}_encoder"
    if not own:
        if cross:
            return SideVerdict(side, None, None, (
                f"only the {other} encoder counted ({spin.other_counts:+d}) while the {side} motor ran: the motor "
                f"wires (S1/S2 or M1/M2) or the encoder cables are swapped between the sides; if the {other} "
                f"wheels turned, swap the motors, else swap the encoders ({WIRING[side]})"))
        if seen in ("forward", "backward"):
            return SideVerdict(side, seen == "backward", None, (
                f"the {side} wheels turned {seen} but the {side} encoder counted {spin.own_counts:+d}: check its "
                f"5 V, ground and A/B wires ({WIRING[side]})"))
        return SideVerdict(side, None, None, (
            f"the {side} encoder counted {spin.own_counts:+d}{' and the wheels did not turn' if seen else ''}: "
            f"check the battery, the Sabertooth's DIP switches and its {WIRING[side].split(',')[0]}, and the "
            "common ground between the Sabertooth and the Arduino"))
    counts_forward = spin.own_counts > 0
    if seen == "still":
        return SideVerdict(side, None, None, (
            f"the {side} encoder counted {spin.own_counts:+d} although the wheels did not turn: noise on the "
            f"encoder wires ({WIRING[side]}), or the wheels are not the ones you watched"))
    cross_note = (f"; the {other} encoder also counted {spin.other_counts:+d}: are the wheels off the ground?"
                  if cross else "")
    if seen is None:
        if counts_forward:
            return SideVerdict(side, None, None, (
                f"the {side} encoder counts up with a forward command: motor and encoder are either both right "
                f"or both reversed; watch the wheels to tell{cross_note}"))
        return SideVerdict(side, None, None, (
            f"the {side} encoder counts down with a forward command: the motor or the encoder is reversed. If the "
            f"wheels turned backward set arduino.{motor_key} = {str(not invert_motor).lower()}, if forward "
            f"arduino.{encoder_key} = {str(not invert_encoder).lower()}{cross_note}"))
    motor_reversed = seen == "backward"
    # The count follows the wheel: up while it turns forward, when the encoder is right.
    encoder_reversed = counts_forward != (seen == "forward")
    changes = {}
    if motor_reversed:
        changes[motor_key] = not invert_motor
    if encoder_reversed:
        changes[encoder_key] = not invert_encoder
    return SideVerdict(side, motor_reversed, encoder_reversed, cross_note.lstrip("; ") or None, changes)


def motors_snippet(cfg: Config, verdicts: Sequence[SideVerdict]) -> str:
    """The [arduino] invert lines with the verdicts' changes applied to the current values."""
    a = cfg.arduino
    values = {k: getattr(a, k) for k in ("invert_left_motor", "invert_right_motor", "invert_left_encoder",
                                         "invert_right_encoder")}
    for v in verdicts:
        values.update(v.changes)
    return "[arduino]\n" + "".join(f"{k} = {str(val).lower()}\n" for k, val in values.items())


def _truth_wheel_mps(probe: Probe, side: Side) -> float | None:
    """The simulator's true wheel speed, m/s (None without the simulator)."""
    if probe.truth is None:
        return None
    return dict(probe.truth.extra).get(f"wheel_{side}_mps")


async def _hold_zero(bus: Bus, probe: Probe, period_s: float, hold_s: float, timeout_s: float,
                     clock: Clock = MONOTONIC) -> bool:
    """Publish zero motor commands until the wheels have stood still for hold_s (True) or timeout_s passed."""
    motor = bus.get(MOTOR_CMD)
    deadline = clock.now() + timeout_s
    still_since: float | None = None
    while clock.now() < deadline:
        now = clock.now()
        motor.publish(MotorCmd(t=now, left=0.0, right=0.0))
        if probe.stopped():
            still_since = now if still_since is None else still_since
            if now - still_since >= hold_s:
                return True
        else:
            still_since = None
        await clock.sleep(period_s)
    return False


async def spin_side(
    bus: Bus, probe: Probe, side: Side, duty: float, duration_s: float, rate_hz: float,
    doubt: Callable[[], str | None], max_speed_mps: float, clock: Clock = MONOTONIC,
) -> SideSpin:
    """Command one side forward at duty (0..MOTOR_DUTY_MAX) for duration_s, s, the other at zero; then zero.

    Stops at once, with CalibrationError, on any doubt: doubt() names one (e-stop, link down), the encoder
    counts stop for MOTOR_STALE_S, or a wheel reads faster than max_speed_mps. Zero is commanded on every exit.
    """
    if not 0.0 < duty <= MOTOR_DUTY_MAX or not 0.0 < duration_s <= MOTOR_SPIN_MAX_S:
        raise CalibrationError(f"duty must be in (0, {MOTOR_DUTY_MAX}] and the spin in (0, {MOTOR_SPIN_MAX_S}] s")
    motor = bus.get(MOTOR_CMD)
    period = 1.0 / rate_hz
    if not await _hold_zero(bus, probe, period, STOPPED_HOLD_S, MOTOR_SETTLE_S, clock):
        raise CalibrationError(f"the wheels did not stand still within {MOTOR_SETTLE_S:.0f} s before the spin")
    l0, r0 = probe.left_ticks, probe.right_ticks
    true_sum, true_n = 0.0, 0
    cmd = (duty, 0.0) if side == "left" else (0.0, duty)
    t0 = clock.now()
    try:
        while (now := clock.now()) - t0 < duration_s:
            reason = doubt()
            o = probe.odom
            if reason is None and (o is None or now - o.t > MOTOR_STALE_S):
                reason = f"no encoder counts for {MOTOR_STALE_S} s"
            if reason is None and o is not None and max(abs(o.left_mps), abs(o.right_mps)) > max_speed_mps:
                reason = (f"a wheel reads {max(abs(o.left_mps), abs(o.right_mps)):.2f} m/s, faster than the motors "
                          f"can turn it ({max_speed_mps:.2f} m/s): encoder noise, or geometry.counts_per_rev is wrong")
            if reason is not None:
                raise CalibrationError(f"stopped the {side} spin: {reason}")
            motor.publish(MotorCmd(t=now, left=cmd[0], right=cmd[1]))
            v = _truth_wheel_mps(probe, side)
            if v is not None:
                true_sum, true_n = true_sum + v, true_n + 1
            await clock.sleep(period)
    finally:
        motor.publish(MotorCmd(t=clock.now(), left=0.0, right=0.0))
    # Counted until the wheels stand still again: the coast is part of what the encoder saw.
    await _hold_zero(bus, probe, period, STOPPED_HOLD_S, MOTOR_SETTLE_S, clock)
    own, other = probe.left_ticks - l0, probe.right_ticks - r0
    if side == "right":
        own, other = other, own
    observed: Observed | None = None
    if true_n:
        mean = true_sum / true_n
        observed = "still" if abs(mean) < SIM_STILL_MPS else ("forward" if mean > 0 else "backward")
    return SideSpin(side, duty, duration_s, own, other, observed)


async def calibrate_motors(daemon: CalibrationRun, probe: Probe, duty: float = 0.25,
                           duration_s: float = 1.5) -> list[SideSpin]:
    """Spin the left side, then the right, forward alone (drive node disabled); the counts of each spin."""
    cfg, clock = daemon.config, daemon.clock
    runtime = daemon.runtime

    def doubt() -> str | None:
        if runtime.safety is not None and runtime.safety.estop:
            return "the e-stop is engaged"
        health = daemon.bus.get(LINK_ARDUINO).last
        if health is None or not health.connected:
            return "the Arduino link is down"
        return None

    # A wheel in the air turns at most max_wheel_speed_mps at full duty; twice that is not a wheel.
    max_speed = 2.0 * cfg.geometry.max_wheel_speed_mps
    spins = []
    sides: tuple[Side, Side] = ("left", "right")
    budget_s = 2 * (duration_s + 2 * MOTOR_SETTLE_S + MOTOR_PAUSE_S) + 5.0
    try:
        async with asyncio.timeout(budget_s):
            for i, side in enumerate(sides):
                if i:
                    await _hold_zero(daemon.bus, probe, 1.0 / cfg.drive.rate_hz, MOTOR_PAUSE_S, MOTOR_PAUSE_S, clock)
                print(f"spinning the {side.upper()} wheels forward: {duty:.0%} for {duration_s:g} s", file=sys.stderr)
                spins.append(await spin_side(daemon.bus, probe, side, duty, duration_s, cfg.drive.rate_hz, doubt,
                                             max_speed, clock))
    except TimeoutError:
        raise CalibrationError(f"the motor check did not finish within {budget_s:.0f} s") from None
    finally:
        daemon.bus.get(MOTOR_CMD).publish(MotorCmd(t=clock.now(), left=0.0, right=0.0))
    return spins


# --- command line -----------------------------------------------------------------------------------------


def _options(args: argparse.Namespace, cfg: Config) -> RunOptions:
    sim = bool(args.sim) or (args.serial is None and args.config is None)
    return RunOptions(sim=sim, serial=None if sim else (args.serial or cfg.arduino.port),
                      phone_urls=tuple(cfg.phone.urls))


def _load(args: argparse.Namespace, realtime: bool = False) -> Config:
    overrides: dict[str, Any] = {}
    if args.phone:
        overrides["phone.urls"] = list(args.phone)
    if realtime:
        overrides["sim.speed_factor"] = 1.0  # loop timing is measured: the simulator must run in real time
    try:
        cfg = config_mod.load(args.config, overrides=overrides)
    except config_mod.ConfigError as err:
        for line in err.lines:
            print(f"config error: {line}", file=sys.stderr)
        raise SystemExit(2) from None
    logs.setup(args.log_level or "warning")
    return cfg


def _ask_distance() -> float:
    while True:
        try:
            text = input("How far did the rover travel, in metres? ")
        except EOFError:
            raise CalibrationError("no distance given (stdin closed); use --measured-m") from None
        try:
            value = float(text.strip())
        except ValueError:
            print("please type a number of metres, e.g. 9.87")
            continue
        if value > 0:
            return value
        print("the distance must be > 0")


def cmd_ticks(args: argparse.Namespace) -> int:
    """roverd calibrate ticks."""
    cfg = _load(args)
    opts = _options(args, cfg)
    source: Literal["sim", "gps", "given"] = "gps" if args.gps else ("sim" if opts.sim and args.measured_m is None
                                                                        else "given")

    bar = Progress("calibrate ticks: driving", args.distance_m, unit=" m", enabled=shown_at(args.log_level))

    async def proc(d: CalibrationRun, p: Probe) -> StraightRun:
        return await drive_straight(d, p, args.distance_m, args.speed_mps, source, args.gps_average_s, bar)

    run = asyncio.run(run_in_daemon(cfg, opts, proc))
    left, right, dyaw, chord = run.left_ticks, run.right_ticks, run.dyaw_rad, run.chord_m
    if chord is None:
        chord = args.measured_m if args.measured_m is not None else _ask_distance()
    r = ticks_result(cfg, left, right, dyaw, chord)
    print(f"drove {chord:.3f} m (straight line, from {source}), turned {math.degrees(dyaw):.2f} deg; "
          f"counts left {left}, right {right}")
    print(f"left_ticks_per_m = {r.left_ticks_per_m:.2f}  right_ticks_per_m = {r.right_ticks_per_m:.2f}  "
          f"(nominal {cfg.geometry.counts_per_rev / (math.pi * cfg.geometry.wheel_diameter_m):.2f})")
    print(geometry_snippet(r.left_ticks_per_m, r.right_ticks_per_m), end="")
    return 0


def cmd_track(args: argparse.Namespace) -> int:
    """roverd calibrate track."""
    cfg = _load(args)

    async def proc(d: CalibrationRun, p: Probe) -> TrackResult:
        return await calibrate_track(d, p, args.turns, args.rate_rps)

    r = asyncio.run(run_in_daemon(cfg, _options(args, cfg), proc))
    print(f"phone yaw {math.degrees(r.phone_yaw_rad):.1f} deg, wheels on the {cfg.geometry.track_m:.3f} m track "
          f"{math.degrees(r.wheel_yaw_rad):.1f} deg")
    print(f"skid_multiplier = {r.skid_multiplier:.3f}")
    print(track_snippet(r.skid_multiplier), end="")
    return 0


def cmd_pid(args: argparse.Namespace) -> int:
    """roverd calibrate pid."""
    cfg = _load(args, realtime=True)

    async def proc(d: CalibrationRun, p: Probe) -> PidResult:
        return await calibrate_pid(d, p, args.wheel, verify=not args.no_verify)

    r = asyncio.run(run_in_daemon(cfg, _options(args, cfg), proc, disabled=("drive",)))
    for w, rel in r.relays.items():
        g = r.wheel_gains[w]
        print(f"{w}: Tu {rel.period_s:.3f} s, a {rel.amplitude_mps:.3f} m/s, Ku {rel.ultimate_gain:.2f}, "
              f"K {rel.static_gain_mps:.3f} m/s per unit, tau {rel.model_tau_s:.3f} s, delay {rel.model_delay_s:.3f} s"
              f" -> kff {g.kff:.3f} kp {g.kp:.3f} ki {g.ki:.3f}")
    for w, m in r.step.items():
        print(f"step 0 -> {STEP_TARGET_MPS} m/s, {w}: within {STEP_BAND:.0%} after {m.settle_s:.3f} s, "
              f"overshoot {m.overshoot:.1%}, final {m.final_mps:.3f} m/s")
    if r.step and not r.meets_step_spec:
        print("warning: the verification step misses the 0.5 s / 10 % spec", file=sys.stderr)
    print(pid_snippet(r.gains), end="")
    return 0 if not r.step or r.meets_step_spec else 1


def _ask_observed(side: str) -> Observed | None:
    """Ask on stdin which way a side's wheels turned; None when stdin is closed or the answer is '?'."""
    answers: dict[str, Observed | None] = {"f": "forward", "b": "backward", "n": "still", "?": None}
    while True:
        try:
            text = input(f"Which way did the {side.upper()} wheels turn: forward, backward, not at all, or "
                         "don't know? [f/b/n/?] ")
        except EOFError:
            return None
        key = text.strip().lower()[:1]
        if key in answers:
            return answers[key]
        print("please type f, b, n or ?")


def _confirm_lifted() -> None:
    print("Put the rover on a box so that no wheel touches the ground, and keep clear of the wheels. Each side "
          "spins forward briefly, left first; watch which way each turns. Ctrl-C stops the motors.")
    try:
        input("Press Enter when the wheels are off the ground: ")
    except EOFError:
        print()
        raise CalibrationError("no confirmation (stdin closed): lift the wheels, then run with --yes") from None


def report_motors(cfg: Config, spins: Sequence[SideSpin], source: str) -> tuple[list[SideVerdict], str]:
    """The verdicts on both sides and the report: one block per side, then the [arduino] lines."""
    a = cfg.arduino
    verdicts = [judge_spin(s, getattr(a, f"invert_{s.side}_motor"), getattr(a, f"invert_{s.side}_encoder"))
                for s in spins]
    lines = []
    for s, v in zip(spins, verdicts, strict=True):
        seen = "not known" if s.observed is None else {"forward": "turned forward", "backward": "turned backward",
                                                       "still": "did not turn"}[s.observed]
        lines.append(f"{s.side:<5} ({WIRING[s.side]}): forward at {s.duty:.0%} for {s.duration_s:g} s -> encoder "
                     f"{s.own_counts:+d} counts (other side {s.other_counts:+d}); the wheels {seen} ({source})")
        motor = {None: "unknown", True: "REVERSED", False: "forward"}[v.motor_reversed]
        encoder = {None: "unknown", True: "REVERSED", False: "counts up going forward"}[v.encoder_reversed]
        lines.append(f"      motor: {motor}; encoder: {encoder}")
        for key, value in v.changes.items():
            lines.append(f"      fix: arduino.{key} = {str(value).lower()}")
        if v.problem:
            lines.append(f"      {'note' if v.changes or v.motor_reversed is not None else 'problem'}: {v.problem}")
        if v.ok:
            lines.append("      ok: nothing to change")
    return verdicts, "\n".join(lines) + "\n"


def cmd_motors(args: argparse.Namespace) -> int:
    """roverd calibrate motors: exit 0 when both sides are right as configured, 1 when something must change."""
    if not 0.0 < args.duty <= MOTOR_DUTY_MAX:
        print(f"--duty must be in (0, {MOTOR_DUTY_MAX}] (a fraction of full speed)", file=sys.stderr)
        return 2
    if not 0.0 < args.spin_s <= MOTOR_SPIN_MAX_S:
        print(f"--spin-s must be in (0, {MOTOR_SPIN_MAX_S}] s", file=sys.stderr)
        return 2
    cfg = _load(args)
    opts = _options(args, cfg)
    if not opts.sim and not args.yes:
        _confirm_lifted()

    async def proc(d: CalibrationRun, p: Probe) -> list[SideSpin]:
        return await calibrate_motors(d, p, args.duty, args.spin_s)

    spins = asyncio.run(run_in_daemon(cfg, opts, proc, disabled=("drive",)))
    source = "simulator"
    if not opts.sim:
        source = "as you saw them"
        spins = [dataclasses.replace(s, observed=_ask_observed(s.side)) for s in spins]
    verdicts, text = report_motors(cfg, spins, source)
    print(text, end="")
    if any(v.changes for v in verdicts):
        print("Paste into the config ([arduino] section), or swap the named wires and keep the config as it is:")
    print(motors_snippet(cfg, verdicts), end="")
    return 0 if all(v.ok for v in verdicts) else 1
