"""A scenario driven headless through the daemon's own nodes, in virtual time, faster than real time.

`roverd sim --scenario NAME --record FILE.mcap` runs this: the simulated rover's readings pass through the
real codecs (the Arduino wire format, SensorServer JSON), the Arduino and phone links' conversions (with the
phone's clock estimator), odometry, the drive node's limits and wheel PID, the sonar node and both fusion
chains, exactly as `roverd run` wires them, but stepped by hand on one `VirtualClock` that follows the
simulator's time (no event loop runs): every message, and the recording's clock anchor, is stamped on it.
Every topic is recorded, so `roverd replay` can re-run the fusion configurations on the raw inputs.

The driver follows the scenario's speed and turn-rate profile and, like the person with the joystick in the
thesis's field test, steers to keep the heading the route intends (it sees the truth heading); it does not
see position, so the loop closes only as well as the speeds are held.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roverd import config as config_mod
from roverd import params
from roverd.bus import Bus
from roverd.clock import VirtualClock
from roverd.config import Config
from roverd.links.arduino_conversion import ArduinoConversion
from roverd.links.phone_conversion import FLUSH_PERIOD_S, PhoneConversion
from roverd.messages import CmdVel
from roverd.nodes.drive import DriveNode
from roverd.nodes.fusion import FusionNode
from roverd.nodes.odometry import OdometryNode
from roverd.nodes.safety import Safety
from roverd.nodes.sonar import SonarNode
from roverd.progress import Progress
from roverd.protocol import sensorserver, wire
from roverd.record.writer import McapLogWriter, WriterSettings
from roverd.sim.arduino import BUILD_ID_SIM, FW_VERSION
from roverd.sim.phone import PhoneTiming, SensorTimeline, imu_event, location_of
from roverd.sim.scenarios import SCENARIOS, Scenario
from roverd.sim.sensors import EncoderReading, GpsReading, ImuReading, SonarReading, wrap_int32
from roverd.sim.service import build_rover, site_declination_deg
from roverd.topics import (
    ALL,
    CMD_VEL,
    MOTOR_CMD,
    SIM_TRUTH,
    SONAR_SWEEP,
)

log = logging.getLogger(__name__)

HEADING_GAIN = 1.5  # rad/s of turn per rad of heading error: a calm driver
CMD_RATE_HZ = 20.0  # the page sends at 20 Hz
TRUTH_RATE_HZ = 10.0


@dataclass
class HeadlessRun:
    """What a headless scenario produced."""

    scenario: str
    duration_s: float
    wall_s: float
    truth_start: tuple[float, float, float]
    truth_end: tuple[float, float, float]
    messages: int
    recorded: list[Path]

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall second."""
        return self.duration_s / max(self.wall_s, 1e-9)

    @property
    def truth_closure_m(self) -> float:
        """How far the truth ended from where it started, m."""
        return math.hypot(self.truth_end[0] - self.truth_start[0], self.truth_end[1] - self.truth_start[1])


@dataclass(frozen=True)
class Silence:
    """Devices that send nothing from start_s to end_s with their ports open (a pulled cable, a hung phone)."""

    start_s: float
    end_s: float
    arduino: bool = True  # no frames either way: MOTOR frames are lost too, so the firmware's watchdog stops
    phone: bool = True
    reset: bool = False  # the board reboots at end_s (a USB-powered Uno on a replugged cable): counts restart at 0

    def silent(self, device: str, t: float) -> bool:
        """True while `device` ("arduino" or "phone") sends nothing at time t (s)."""
        return getattr(self, device) and self.start_s <= t < self.end_s


END_HOLD_S = 3.0  # a scenario ends with a few seconds standing still, so the filters settle


class _Schedule:
    """A periodic deadline on the virtual clock."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.next = 0.0

    def due(self, t: float) -> bool:
        if t + 1e-9 >= self.next:
            self.next += self.period
            if self.next < t:
                self.next = t + self.period
            return True
        return False


class _BatchedRecording:
    """The recorder of a headless run: each message, with the clock's reading when it was published, is kept
    and written in batches. Encoding and chunking a run of messages in a row costs less than one at a time
    between the nodes' work, and the writer, given the same messages in the same order with the same readings,
    writes the same file: chunks close where they would have. Messages are frozen dataclasses, so a kept one
    is what was published. A batch spans at most half the writer's flush interval of the run's time, so a
    `kill -9` loses at most 1.5 flush intervals (the kept batch and the writer's open chunk), as the writer
    promises for a live recording within one."""

    BATCH = 4096  # at most this many messages kept, whatever their span

    def __init__(self, writer: McapLogWriter, clock: VirtualClock) -> None:
        self.writer = writer
        self._clock = clock
        self._kept: list[tuple[str, Any, float]] = []
        self._span_s = writer.settings.flush_interval_s / 2.0

    def listener(self, topic: str) -> Callable[[Any], None]:
        """The bus listener that keeps what `topic` publishes."""
        kept, clock = self._kept, self._clock

        def keep(msg: Any) -> None:
            now = clock.now()
            kept.append((topic, msg, now))
            if len(kept) >= self.BATCH or now - kept[0][2] >= self._span_s:
                self.write_kept()

        return keep

    def write_kept(self) -> None:
        """Write every kept message, in publication order."""
        write = self.writer.write
        for topic, msg, now in self._kept:
            try:
                write(topic, msg, now)
            except Exception:  # as the bus treats a failing listener: logged, and the run goes on
                log.exception("event=listener_failed topic=%s listener=recorder", topic)
        self._kept.clear()


def run_headless(cfg: Config, scenario: Scenario, record: str | Path | None = None,
                 speed: float | None = None, silence: Silence | None = None,
                 watch: Callable[[Bus], None] | None = None,
                 progress: Callable[[float], None] | None = None,
                 phone_timing: PhoneTiming | None = None) -> HeadlessRun:
    """Drive the scenario through the daemon's nodes on the simulator's clock; optionally record it.

    `silence` cuts devices off for a while; `watch` is called with the bus before the first step, so a caller
    can listen to any topic (sim/truth too); `progress` gets the simulated time (s) after each step, of
    scenario.duration_s + END_HOLD_S. `phone_timing`: when the phone delivers each sensor (default:
    `sim.phone_rate_hz` with the simulated phone's phases and jitter).
    """
    started = time.perf_counter()
    rover = build_rover(cfg.sim)
    clock = VirtualClock(start_s=rover.t_s)  # every stamp of the run, whoever takes it, is on this clock
    bus = Bus()
    safety = Safety(bus, clock=clock)
    odometry = OdometryNode(bus, params.odometry(cfg))
    drive = DriveNode(bus, cfg, safety, clock=clock)
    sonar = SonarNode(bus, cfg, safety)
    bus.get(SONAR_SWEEP).listen("sim_sweep", lambda c: rover.configure_sweep(
        c.min_deg, c.max_deg, c.step_deg, cfg.arduino.sweep_step_delay_ms / 1000.0))
    fusion = FusionNode(bus, cfg, compiled=True, clock=clock)  # as fast as the CPU allows, as replay
    # Raw messages go through the bus; no event loop runs, so each node's queue is pumped right after a publish
    # (the order the live tasks would handle them in), and drive and fusion are stepped on their schedules.
    phone_cfg = cfg.phone.model_copy(update={"magnetic_declination_deg": site_declination_deg(cfg.sim)})
    phone = PhoneConversion(bus, phone_cfg)  # the phone link's own conversion, fed the decoded readings below
    # The Arduino link's own conversion, fed the simulated board's frames through the wire codec below.
    arduino = ArduinoConversion(bus, cfg.arduino, port="headless")
    decoder = wire.FrameDecoder(accept=wire.DEVICE_TO_HOST)
    imu_decoder = sensorserver.SensorServerDecoder()
    timeline = SensorTimeline(phone_timing or PhoneTiming(rate_hz=cfg.sim.phone_rate_hz),
                              np.random.default_rng([cfg.sim.seed, 0x54494D45]))
    gps_decoder = sensorserver.SensorServerDecoder("android.gps")

    recording: _BatchedRecording | None = None
    if record is not None:
        log_writer = McapLogWriter(Path(record), WriterSettings(), topics=ALL, config_toml=config_mod.to_toml(cfg),
                                   clock=clock)
        recording = _BatchedRecording(log_writer, clock)
        for spec in ALL:
            bus.topic(spec.name, spec.msg_type).listen("recorder", recording.listener(spec.name))

    cmd_topic = bus.get(CMD_VEL)
    truth_topic = bus.get(SIM_TRUTH)
    motor = bus.get(MOTOR_CMD)
    last_motor_s = 0.0
    motor_timeout_s = cfg.arduino.motor_timeout_ms / 1000.0

    def on_motor(m: Any) -> None:
        nonlocal last_motor_s
        if silence is None or not silence.silent("arduino", rover.t_s):
            rover.set_motors(*arduino.motor_out(m.left, m.right))
            last_motor_s = rover.t_s

    motor.listen("sim", on_motor)
    link_down = False  # the Arduino link has reported the silence (as links.arduino does after stale_timeout_s)
    count_offset = (0, 0)  # counts at the board's reboot, so that they restart at 0 after it
    if watch is not None:
        watch(bus)

    seq = 0

    def receive(frame: wire.Frame, t: float, in_handshake: bool = False) -> None:
        """The board sends `frame` and the link converts it, received at `t` (s)."""
        nonlocal seq
        for d in decoder.feed(wire.encode(frame, seq)):
            arduino.on_frame(d.frame, t, in_handshake)
        seq = (seq + 1) & 0xFF

    def connect(t: float, reset_cause: int) -> None:
        """A session starts at `t` (s): the link hears the board's HELLO (the odometry node rebases on it)."""
        arduino.new_session()
        receive(wire.Hello(wire.PROTOCOL_VERSION, *FW_VERSION, BUILD_ID_SIM, reset_cause), t, in_handshake=True)

    booted = False  # the board boots with the rover: its HELLO comes before the first step's readings

    drive_s, fusion_s = _Schedule(cfg.drive.rate_hz), _Schedule(cfg.fusion.configs[cfg.fusion.local].frequency_hz)
    cmd_s, truth_s = _Schedule(CMD_RATE_HZ), _Schedule(TRUTH_RATE_HZ)
    flush_s = _Schedule(1.0 / FLUSH_PERIOD_S)  # the phone link's release of samples whose parts never came
    tr0 = rover.truth()
    yaw_ref = tr0.yaw_rad
    t_prev = rover.t_s
    end = scenario.duration_s + END_HOLD_S
    try:
        while rover.t_s < end:
            readings = rover.step()
            clock.advance_to(rover.t_s)
            if progress is not None:
                progress(rover.t_s)
            t = clock.now()
            yaw_ref += scenario.request(t_prev)[1] * (t - t_prev) if t_prev < scenario.duration_s else 0.0
            t_prev = t
            if not booted:
                booted = True
                connect(t, wire.RESET_POWER_ON)
            if silence is not None:
                if rover.motors != (0.0, 0.0) and t - last_motor_s >= motor_timeout_s - 1e-9:
                    rover.set_motors(0.0, 0.0)  # the firmware's watchdog: no MOTOR frame for motor_timeout_ms
                quiet = silence.silent("arduino", t)
                if quiet and not link_down and t - silence.start_s >= cfg.arduino.stale_timeout_s:
                    link_down = arduino.link_lost(t)  # the link's silence timeout ends the session
                elif link_down and not quiet:
                    link_down = False
                    if silence.reset:  # the rebooted board's HELLO; else the one answering the link's HELLO_REQUEST
                        count_offset = rover.encoder_counts()
                    connect(t, wire.RESET_POWER_ON if silence.reset else 0)
                readings = [r for r in readings if not (
                    silence.silent("arduino", t) and isinstance(r, EncoderReading | SonarReading)
                    or silence.silent("phone", t) and isinstance(r, GpsReading))]
            phone_quiet = silence is not None and silence.silent("phone", t)
            for r in readings:
                if isinstance(r, EncoderReading):
                    left = wrap_int32(r.left_ticks - count_offset[0])
                    right = wrap_int32(r.right_ticks - count_offset[1])
                    receive(wire.Encoders(int(t * 1000) & 0xFFFFFFFF, left, right, 0), t)
                    odometry.pump()
                elif isinstance(r, SonarReading):
                    left = wrap_int32(r.left_ticks - count_offset[0])
                    right = wrap_int32(r.right_ticks - count_offset[1])
                    receive(wire.Sonar(int(t * 1000) & 0xFFFFFFFF, r.angle_deg, r.echo_us, left, right), t)
                    sonar.pump()
                elif isinstance(r, ImuReading):
                    events = timeline.events(r)  # the phone's sensors sample on through a silence, and what the
                    if phone_quiet:  # phone does not send is lost, not sent when it speaks again
                        continue
                    for kind, ev in events:
                        if kind not in phone.imu_kinds:  # what the link asks the phone for
                            continue
                        text = sensorserver.encode_sensor_event(imu_event(kind, ev), multi=True)
                        reading = imu_decoder.feed(text)
                        if reading is not None:
                            phone.on_reading(reading, t)
                elif isinstance(r, GpsReading):
                    reading = gps_decoder.feed(sensorserver.encode_location(location_of(r)))
                    if reading is not None:
                        phone.on_reading(reading, t)
            if flush_s.due(t):
                phone.flush_if_idle(t)
            if cmd_s.due(t):
                v, w = scenario.request(t) if t < scenario.duration_s else (0.0, 0.0)
                truth = rover.truth()
                if t < scenario.duration_s:
                    w += HEADING_GAIN * math.remainder(yaw_ref - truth.yaw_rad, 2 * math.pi)
                cmd_topic.publish(CmdVel(t=t, linear_mps=v, angular_rps=w, source="sim"))
            if drive_s.due(t):
                drive.step(t)
            if fusion_s.due(t):
                fusion.step(t)
            if truth_s.due(t):
                truth_topic.publish(rover.truth().to_message(t))
            if speed is not None:
                ahead = t / speed - (time.perf_counter() - started)
                if ahead > 0.01:
                    time.sleep(ahead)  # paced on purpose: this runs outside any event loop
    finally:
        if recording is not None:  # a failed or interrupted run too: what was published is written, the file closed
            recording.write_kept()
            recording.writer.close()
    trN = rover.truth()
    files = list(recording.writer.paths) if recording is not None else []
    return HeadlessRun(
        scenario=scenario.name, duration_s=rover.t_s, wall_s=time.perf_counter() - started,
        truth_start=(tr0.x_m, tr0.y_m, tr0.yaw_rad), truth_end=(trN.x_m, trN.y_m, trN.yaw_rad),
        messages=sum(t.published for t in bus.topics()), recorded=files,
    )


def record_scenario(cfg: Config, name: str, path: str, speed: float | None = None, out: Any = print,
                    show_progress: bool = True) -> int:
    """`roverd sim --scenario NAME --record FILE`: run headless, record (progress on stderr), print a summary."""
    if name not in SCENARIOS:
        out(f"unknown scenario {name!r}; scenarios: {', '.join(SCENARIOS)}")
        return 2
    scenario = SCENARIOS[name]()
    bar = Progress(f"recording {name}", scenario.duration_s + END_HOLD_S, unit=" s simulated",
                   enabled=show_progress)
    try:
        run = run_headless(cfg, scenario, record=path, speed=speed, progress=bar.update)
    finally:
        bar.close()
    out(f"scenario {run.scenario}: {run.duration_s:.1f} s simulated in {run.wall_s:.1f} s "
        f"({run.real_time_factor:.0f}x real time), {run.messages} messages")
    out(f"truth: start ({run.truth_start[0]:.2f}, {run.truth_start[1]:.2f}) m, end ({run.truth_end[0]:.2f}, "
        f"{run.truth_end[1]:.2f}) m, closure {run.truth_closure_m:.2f} m")
    out(f"recorded: {', '.join(str(p) for p in run.recorded)}")
    return 0
