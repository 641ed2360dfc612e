"""The phone's readings -> `phone/imu` and `phone/gps`, stamped on the laptop's clock; no sockets.

`PhoneConversion` is everything the phone link does with a reading once it is decoded: it maps the phone's
elapsedRealtimeNanos onto the laptop's clock (`ClockSync`, min-filtered), pairs the per-sensor readings into
base_link IMU samples (`roverd.core.phone.ImuConverter`), follows the heading fallback chain for the sensors
the phone lacks, rate-limits and gates the GPS fixes, publishes the messages and counts them in `PhoneStats`.
`links.phone.PhoneLink` feeds it from its sockets; a headless scenario (`sim/headless.py`) feeds it the
simulated phone's readings directly, so both convert with the same code. Receipt times are arguments: it
reads no clock itself.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

from roverd.bus import Bus
from roverd.config import PhoneConfig
from roverd.core.clocksync import ClockSync
from roverd.core.phone import FixGate, FixGateConfig, GpsConfig, ImuConfig, ImuConverter, ImuParts, PhoneMount
from roverd.messages import GpsFix, ImuSample
from roverd.protocol import sensorserver
from roverd.protocol.sensorserver import LocationReading, SensorKind, SensorReading
from roverd.topics import PHONE_GPS, PHONE_IMU

log = logging.getLogger(__name__)

RATE_KINDS: tuple[SensorKind, ...] = ("accelerometer", "gyroscope")
IMU_KINDS: tuple[SensorKind, ...] = (*RATE_KINDS, "rotation_vector")  # what a full phone is asked
# Where the heading comes from (links.phone.orientation_source) and the sensors it needs, best first. AOSP fuses
# the rotation vector from the gyroscope, accelerometer and magnetometer. The game rotation vector (gyroscope and
# accelerometer) has roll and pitch as good but no north: the magnetometer aligns its yaw. A phone without a
# gyroscope has neither; it offers the geomagnetic rotation vector (accelerometer + magnetometer), and failing
# that roverd builds the same tilt-compensated compass itself.
HEADING_SOURCES: tuple[tuple[str, tuple[SensorKind, ...]], ...] = (
    ("rotation_vector", ("rotation_vector",)),
    ("game_rotation_vector+magnetometer", ("game_rotation_vector", "magnetic_field")),
    ("geomagnetic_rotation_vector", ("geomagnetic_rotation_vector",)),
    ("accelerometer+magnetometer", ("accelerometer", "magnetic_field")),
)
FLUSH_PERIOD_S = 0.05  # how often a link releases IMU samples whose other parts never came (flush_if_idle)
PART_OF_KIND: dict[SensorKind, str] = {
    "accelerometer": "linear_accel", "gyroscope": "angular_velocity", "rotation_vector": "orientation",
    "geomagnetic_rotation_vector": "orientation", "game_rotation_vector": "orientation"}


class RateBudget:
    """Token bucket: `rate_per_s` units per second, at most `burst` saved up; `now` is passed in."""

    def __init__(self, rate_per_s: float, burst: float | None = None) -> None:
        """Full at the start: a normal stream's first burst is never cut."""
        self.rate_per_s = rate_per_s
        self.burst = burst if burst is not None else rate_per_s
        self._tokens = self.burst
        self._t: float | None = None

    def available(self, now: float) -> int:
        """Whole units that may be spent at laptop time `now` (s)."""
        if self._t is not None and now > self._t:
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate_per_s)
        if self._t is None or now > self._t:
            self._t = now
        return int(self._tokens)

    def take(self, now: float, units: float = 1.0) -> bool:
        """Spend `units` if they are available at `now`; False (nothing spent) otherwise."""
        if self.available(now) < units:
            return False
        self._tokens -= units
        return True

    def spend(self, units: float) -> None:
        """Spend units already checked with `available`."""
        self._tokens -= units


def imu_config(cfg: PhoneConfig) -> ImuConfig:
    """The conversion parameters from the phone config."""
    o = cfg.orientation_var_rad2
    return ImuConfig(
        mount=PhoneMount(tuple(math.radians(a) for a in cfg.mount_rpy_deg)),  # type: ignore[arg-type]
        declination_rad=math.radians(cfg.magnetic_declination_deg),
        orientation_var_rad2=(o, o, o),
        angular_velocity_var_rps2=cfg.angular_velocity_var_rad2ps2,
        linear_accel_var_mps2=cfg.linear_accel_var_m2ps4,
    )


def gps_config(cfg: PhoneConfig) -> GpsConfig:
    """The GPS covariance model from the phone config."""
    return GpsConfig(uere_m=cfg.gps_uere_m)


@dataclass
class PhoneStats:
    """Counters of all phone streams together (the state document's links.phone)."""

    streams: dict[str, bool] = field(default_factory=dict)
    imu_samples: int = 0
    gps_fixes: int = 0
    rejected: int = 0
    overrun: int = 0  # messages, lines or datagrams dropped unread: queue full or over the rate budget
    refused_senders: int = 0  # UDP datagrams from senders outside ?from=
    reconnects: int = 0

    def export(self, out: dict[str, Any], clock: ClockSync | None) -> None:
        """Write the public view into `out` (PhoneLink.out, published as link/phone)."""
        out.update(connected=any(self.streams.values()), configured=bool(self.streams),
                   imu_samples=self.imu_samples, gps_fixes=self.gps_fixes, rejected=self.rejected,
                   overrun=self.overrun, refused_senders=self.refused_senders,
                   reconnects=self.reconnects, streams=dict(self.streams))
        if clock is not None:
            s = clock.stats()
            out.update(clock_locked=s.locked, clock_jitter_p50_ms=round(s.jitter_p50_s * 1e3, 2),
                       clock_jitter_p99_ms=round(s.jitter_p99_s * 1e3, 2), clock_skew_ppm=round(s.skew_ppm, 1))


class PhoneConversion:
    """One phone's decoded readings -> ImuSample and GpsFix on the bus, counted in `stats`."""

    def __init__(self, bus: Bus, config: PhoneConfig, stats: PhoneStats | None = None) -> None:
        """`stats`: the counters to add to (a link's, shared with what it counts itself); new ones if None."""
        self.config = config
        self.stats = stats if stats is not None else PhoneStats()
        self.converter = ImuConverter(imu_config(config))
        self.gps_cfg = gps_config(config)
        self.clock = ClockSync()  # the phone's clock, mapped onto the laptop's
        self.gate = FixGate(FixGateConfig(max_speed_mps=config.gps_max_speed_mps))
        self.last_reading_t = -math.inf  # laptop time of the last IMU reading, s
        self._fix_budget = RateBudget(config.max_gps_fixes_per_s)
        self._imu = bus.get(PHONE_IMU)
        self._gps = bus.get(PHONE_GPS)
        self._missing: list[SensorKind] = []  # the phone lacks these, in the order it said so
        self._imu_kinds: list[SensorKind] = list(IMU_KINDS)

    # -- readings in, messages out --

    def on_reading(self, reading: SensorReading | LocationReading, now: float) -> None:
        """Convert one decoded reading received at laptop time `now` (s)."""
        if isinstance(reading, LocationReading):
            dev = reading.device_t_s
            # A fix arrives long after it was taken: map its time, but do not let it steer the estimator.
            t = self.clock.stamp(dev, now) if dev is not None and self.clock.locked else now
            self.publish_fix(sensorserver.fix_from_location(reading, t, self.gps_cfg), now)
            return
        self.last_reading_t = now
        dev_t = reading.device_t_s
        t = self.clock.update(dev_t, now)
        if reading.kind == "accelerometer":
            self._publish_imu(self.converter.on_accelerometer(t, dev_t, reading.xyz))
        elif reading.kind == "gyroscope":
            self._publish_imu(self.converter.on_gyroscope(t, dev_t, reading.xyz))
        elif reading.kind in sensorserver.ROTATION_VECTORS:
            self._publish_imu(self.converter.on_rotation_vector(
                t, dev_t, reading.values, reading.heading_accuracy_rad, reading.accuracy))
        elif reading.kind == "game_rotation_vector":
            self._publish_imu(self.converter.on_game_rotation_vector(t, dev_t, reading.values, reading.accuracy))
        elif reading.kind == "magnetic_field":
            source = self.orientation_source
            if source == "game_rotation_vector+magnetometer":
                self._publish_imu(self.converter.on_game_magnetometer(t, dev_t, reading.xyz))
            elif source == "accelerometer+magnetometer":
                self._publish_imu(self.converter.on_magnetometer(t, dev_t, reading.xyz))
            # Otherwise it is decoded and counted but not fused: the rotation vector already uses it.

    def publish_fix(self, fix: GpsFix | None, now: float) -> None:
        """Publish a fix received at `now` (s) unless over the fix budget (overrun) or implausible (rejected)."""
        if fix is None:
            return
        if not self._fix_budget.take(now):
            self.stats.overrun += 1
            return
        if not self.gate.accept(fix):
            self.stats.rejected += 1
            log.debug("event=phone_rejected reason=implausible_jump lat=%.6f lon=%.6f", fix.lat_deg, fix.lon_deg)
            return
        self._gps.publish(fix)
        self.stats.gps_fixes += 1

    def flush(self) -> None:
        """Publish every sample still waiting for parts, as it is."""
        self._publish_imu(self.converter.flush())

    def flush_if_idle(self, now: float, min_idle_s: float = FLUSH_PERIOD_S) -> None:
        """Flush when no IMU reading came for min_idle_s, or for the converter's hold if that is longer: at a
        slow rate (5 Hz) the next reading is normal a whole period away."""
        if now - self.last_reading_t > max(min_idle_s, self.converter.hold_now_s()):
            self.flush()

    def stream_lost(self, app_restarted: bool = False) -> None:
        """A stream ended: flush, and forget the phone clock's offset (the app may come back with another).
        `app_restarted`: the IMU socket ended, so a re-enabled game rotation vector has a new reference too."""
        self.flush()
        self.clock.reset()
        if app_restarted:
            self.converter.reset_game_alignment()

    def _publish_imu(self, samples: list[ImuParts]) -> None:
        for s in samples:
            self._imu.publish(ImuSample(*s))  # ImuParts has ImuSample's fields, in its order
        self.stats.imu_samples += len(samples)

    # -- the heading fallback chain --

    @property
    def missing(self) -> tuple[SensorKind, ...]:
        """The sensors the phone said it lacks, in that order."""
        return tuple(self._missing)

    @property
    def imu_kinds(self) -> tuple[SensorKind, ...]:
        """The sensors to ask the phone for: the rate sensors it has, and those of the best heading source it
        has; empty when it has none of them."""
        return tuple(self._imu_kinds)

    @property
    def orientation_source(self) -> str | None:
        """Where the phone's heading comes from now: "rotation_vector", "game_rotation_vector+magnetometer",
        "geomagnetic_rotation_vector", "accelerometer+magnetometer", or None (the phone gives none)."""
        return next((name for name, needs in HEADING_SOURCES if not set(needs) & set(self._missing)), None)

    def sensor_missing(self, kind: SensorKind) -> bool:
        """The phone has no `kind`: fall back to what it has; False (nothing changed) if it was not asked for."""
        if kind not in self._imu_kinds:
            return False
        self._missing.append(kind)
        self._update_expected_parts()
        return True

    def ask_for_everything(self) -> None:
        """Forget what the phone lacked (the app may come back on another phone, or with its sensors)."""
        self._missing = []
        self._update_expected_parts()

    def _update_expected_parts(self) -> None:
        """The request and the sample's parts for what the phone has."""
        kinds = [k for k in RATE_KINDS if k not in self._missing]
        source = self.orientation_source
        for k in dict(HEADING_SOURCES).get(source or "", ()):
            if k not in kinds:
                kinds.append(k)
        self._imu_kinds = kinds
        parts = {PART_OF_KIND[k] for k in kinds if k in PART_OF_KIND}
        if source == "accelerometer+magnetometer":
            parts.add("magnetic")  # the magnetometer is part of the sample: the compass is built per sample
        self.converter.expected_parts = frozenset(parts)
