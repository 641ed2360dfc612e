"""`roverd replay`: a recorded drive through every named fusion configuration, in virtual time.

The raw inputs of a roverd recording (encoder counts, Arduino status, phone IMU and GPS) go through the same
odometry and fusion code as on the rover, stepped at each configuration's frequency on the log's own clock:
the same log gives the same numbers on every run. ROS bags (rosbags library, no ROS needed) bring
nav_msgs/Odometry as `bag/odom`, sensor_msgs/Imu and NavSatFix.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import multiprocessing
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from roverd import params
from roverd.config import Config
from roverd.core.navsat import NavSat, NavSatParams
from roverd.core.rotations import yaw_from_quat
from roverd.messages import ArduinoStatus, BagOdometry, EncoderTicks, FusedState, GpsFix, ImuSample, SimTruth
from roverd.nodes.fusion import FusionEngine, build_engines
from roverd.nodes.odometry import RawOdometry, to_message
from roverd.progress import Progress, shown_at
from roverd.record.reader import ReadReport, log_files, log_span_s, read_log
from roverd.record.rosbag import BAG_TOPIC_TYPES, BagReport, import_reader, is_rosbag, read_bag
from roverd.record.scan import MCAP_MAGIC

RAW_TOPICS = ("arduino/encoders", "arduino/status", "phone/imu", "phone/gps", "sim/truth", "bag/odom")


@dataclass
class Track:
    """One configuration's published estimates over the log, and what it did with each sensor's data."""

    name: str
    frame: str
    states: list[FusedState] = field(default_factory=list)
    sensors: dict[str, tuple[int, int]] = field(default_factory=dict)  # sensor -> (fused, rejected)
    fixes: list[tuple[float, float, float, bool]] = field(default_factory=list)  # (t, lat, lon, fused) per fix
    reseeds: int = 0  # times GPS re-seeded its map position
    gps_model: dict[str, Any] | None = None  # the learned GPS error model at the end (LearnedGpsModel.as_dict)

    def gps_counts(self) -> tuple[int, int] | None:
        """(fused, rejected) fixes over its GPS sensors; None when it reads no GPS."""
        if not self.fixes and self.frame != "map":
            return None
        fused = sum(1 for f in self.fixes if f[3])
        return fused, len(self.fixes) - fused

    @property
    def final(self) -> FusedState:
        """The last published estimate."""
        return self.states[-1]

    def path_length_m(self) -> float:
        """Length of the estimated path, m."""
        s = self.states
        return sum(math.hypot(b.x_m - a.x_m, b.y_m - a.y_m) for a, b in zip(s, s[1:], strict=False))

    def loop_closure_xy(self) -> tuple[float, float]:
        """Final minus first estimated position (x, y), m: zero for a perfect estimate of a closed loop."""
        return self.final.x_m - self.states[0].x_m, self.final.y_m - self.states[0].y_m


@dataclass
class ReplayResult:
    """Everything a replay produced."""

    log: str
    duration_s: float
    tracks: dict[str, Track]
    fixes: list[GpsFix]
    truth: list[SimTruth]
    first_imu_yaw: float | None
    messages: int
    wall_s: float
    recovered: bool = False  # an MCAP file without its index (a killed writer's), read to its last whole record
    damage: str | None = None  # what ended the read early, if anything: the messages before it were replayed
    navsat: dict[str, NavSat] = field(default_factory=dict)  # each map-frame configuration's datum
    jobs: int = 1  # processes the configurations ran in
    utc_offset_s: float = 0.0  # UTC (Unix s) = t + this
    utc_source: str = "none"  # where utc_offset_s comes from: "gps", "recording", "bag" or "none" (t as is)

    def utc(self, t: float) -> str:
        """ISO 8601 UTC of log time t, to the millisecond."""
        when = datetime.fromtimestamp(t + self.utc_offset_s, UTC)
        return when.isoformat(timespec="milliseconds").replace("+00:00", "Z")

    def errors(self, name: str, every_s: float = 1.0) -> list[tuple[float, float, float, float]]:
        """(t, error x, error y, NEES) against the truth about every every_s seconds (empty without truth).

        Odom-frame estimates are aligned to the truth at their first pose (their frame starts there); map-frame
        ones are compared with the truth's lat/lon put through the configuration's own datum, so the datum's
        error counts. NEES = e' P^-1 e of the 2D position (2 degrees of freedom).
        """
        track = self.tracks[name]
        nav = self.navsat.get(name)
        if not self.truth or not track.states or (track.frame == "map" and (nav is None or not nav.ready)):
            return []
        first = track.states[0]
        t0 = nearest_truth(self.truth, first.t)
        dyaw = t0.yaw_rad - first.yaw_rad
        c, s = math.cos(dyaw), math.sin(dyaw)
        out: list[tuple[float, float, float, float]] = []
        next_t = -math.inf
        for st in track.states:
            if st.t < next_t:
                continue
            next_t = st.t + every_s
            tr = nearest_truth(self.truth, st.t)
            p = np.array(st.cov_xy)
            if track.frame == "map":
                assert nav is not None
                if tr.lat_deg is None or tr.lon_deg is None:
                    continue
                tx, ty, _ = nav.geodetic_to_map(tr.lat_deg, tr.lon_deg, 0.0)
                e = np.array([tx - st.x_m, ty - st.y_m])
            else:
                dx, dy = st.x_m - first.x_m, st.y_m - first.y_m
                ex = tr.x_m - (t0.x_m + c * dx - s * dy)
                ey = tr.y_m - (t0.y_m + s * dx + c * dy)
                rot = np.array([[c, -s], [s, c]])
                p = rot @ p @ rot.T
                e = np.array([ex, ey])
            try:
                nees = float(e @ np.linalg.solve(p, e))
            except np.linalg.LinAlgError:
                nees = math.inf
            out.append((st.t, float(e[0]), float(e[1]), nees))
        return out

    def true_final_error_m(self, name: str) -> float | None:
        """|estimate - truth| at the end after aligning the estimate's start pose to the truth's, m."""
        track = self.tracks[name]
        if not self.truth or not track.states:
            return None
        a = align(track.states[0], nearest_truth(self.truth, track.states[0].t))
        final = track.final
        tr = nearest_truth(self.truth, final.t)
        x, y = a(final.x_m, final.y_m)
        return math.hypot(x - tr.x_m, y - tr.y_m)

    def to_json(self) -> dict[str, Any]:
        """The DESIGN.md `replay --json` document."""
        out: dict[str, Any] = {"log": self.log, "duration_s": round(self.duration_s, 3), "fusion": {}}
        for name, track in self.tracks.items():
            if not track.states:
                out["fusion"][name] = None
                continue
            f = track.final
            final: dict[str, float] = {"x": f.x_m, "y": f.y_m, "z": f.z_m, "yaw": f.yaw_rad}
            if f.lat_deg is not None and f.lon_deg is not None:
                final.update(lat=f.lat_deg, lon=f.lon_deg)
            lx, ly = track.loop_closure_xy()
            entry: dict[str, Any] = {
                "frame": track.frame,
                "final": final,
                "final_cov_xy": [list(f.cov_xy[0]), list(f.cov_xy[1])],
                "path_length_m": track.path_length_m(),
                "loop_closure_m": math.hypot(lx, ly),
                "loop_closure_xy_m": [lx, ly],
                "sensors": {n: {"fused": f_, "rejected": r_} for n, (f_, r_) in track.sensors.items()},
            }
            if track.frame == "map":
                entry["gps_reseeds"] = track.reseeds
                entry["aligned"] = bool(f.aligned)
                entry["heading_offset_rad"] = f.heading_offset_rad
                entry["gps_model"] = track.gps_model
            true_err = self.true_final_error_m(name)
            if true_err is not None:
                entry["true_final_error_m"] = true_err
            out["fusion"][name] = entry
        return out


def nearest_truth(truth: list[SimTruth], t: float) -> SimTruth:
    """The truth sample closest in time to t (the list is time-ordered)."""
    lo, hi = 0, len(truth) - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if truth[mid].t < t:
            lo = mid + 1
        else:
            hi = mid
    if lo > 0 and abs(truth[lo - 1].t - t) < abs(truth[lo].t - t):
        lo -= 1
    return truth[lo]


def align(est: FusedState, truth: SimTruth) -> Callable[[float, float], tuple[float, float]]:
    """The rigid transform taking the estimate's frame to the truth's, matching one pose pair."""
    dyaw = truth.yaw_rad - est.yaw_rad
    c, s = math.cos(dyaw), math.sin(dyaw)

    def apply(x: float, y: float) -> tuple[float, float]:
        dx, dy = x - est.x_m, y - est.y_m
        return truth.x_m + c * dx - s * dy, truth.y_m + s * dx + c * dy

    return apply


def _messages(path: str, config: Config, report: ReadReport | BagReport) -> Iterator[tuple[str, Any]]:
    if is_rosbag(path):
        assert isinstance(report, BagReport)
        topic_map = dict(config.replay.topic_map) or None
        yield from read_bag(path, topic_map, report=report)
    else:
        assert isinstance(report, ReadReport)
        yield from read_log(path, RAW_TOPICS, report=report, types=BAG_TOPIC_TYPES)


def replay(path: str, config: Config, names: list[str] | None = None,
           progress: TextIO | None = None, jobs: int | None = None, compiled: bool = True) -> ReplayResult:
    """Run the log through the chosen fusion configurations (default: all) and collect their estimates.

    The configurations are independent, so with `jobs` > 1 (default: config replay.jobs; 0 = one per CPU)
    they are split over forked processes that each read the log: the result is the same as in one process.
    compiled: the filters through numba (FusionEngine's); False runs the numpy reference paths (benches, tests).

    The cyclic garbage collector is off while it runs (and back as it was after): a replay allocates millions
    of short-lived objects and makes no cycles worth collecting, and the collections they trigger cost a
    tenth of its time; a forked worker inherits the setting.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        return _replay_all(path, config, names, progress, jobs, compiled)
    finally:
        if enabled:
            gc.enable()


def _replay_all(path: str, config: Config, names: list[str] | None, progress: TextIO | None, jobs: int | None,
                compiled: bool) -> ReplayResult:
    started = time.perf_counter()
    chosen = list(names or config.fusion.configs)
    # Unknown names fail here, before anything forks; the compiled kernels the configurations need load here
    # once (from numba's cache), and the forked workers inherit them.
    build_engines(config, chosen, compiled=compiled)
    if is_rosbag(path):
        import_reader()
    else:
        _check_mcap(path)
    groups = _split(config, chosen, _jobs(config.replay.jobs if jobs is None else jobs, len(chosen)))
    if len(groups) == 1:
        return _replay(path, config, chosen, progress, compiled)
    ctx = multiprocessing.get_context("fork")
    children = []
    for group in groups[1:]:
        receive, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child, args=(send, path, config, group, compiled), daemon=True)
        proc.start()
        send.close()
        children.append((proc, receive))
    parts: list[tuple[dict[str, tuple[str, _Rows, _Extra]], dict[str, NavSat]] | BaseException] = []
    try:
        result = _replay(path, config, groups[0], progress, compiled)  # this process takes the first share
        for _, receive in children:
            try:
                parts.append(receive.recv())
            except EOFError:
                parts.append(RuntimeError("a replay worker process died without a result"))
    finally:
        for proc, receive in children:
            receive.close()
            proc.join(timeout=5.0)
            if proc.is_alive():  # only when this process failed first: the worker's result is not wanted
                proc.terminate()
                proc.join()
    for part in parts:
        if isinstance(part, BaseException):
            raise part
        tracks, navsat = part
        for name, (frame, rows, (sensors, fixes, reseeds, gps_model)) in tracks.items():
            result.tracks[name] = Track(name, frame, [FusedState(*row) for row in rows], sensors, fixes, reseeds,
                                        gps_model)
        result.navsat.update(navsat)
    result.tracks = {n: result.tracks[n] for n in chosen}
    result.wall_s = time.perf_counter() - started
    result.jobs = len(groups)
    return result


def _check_mcap(path: str) -> None:
    """ValueError unless every file of the recording starts as an MCAP file does (a killed writer's file
    does too: the magic is the first thing written); a text file or an empty one is not a recording."""
    for f in log_files(path):
        with open(f, "rb") as fp:
            head = fp.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            what = "empty" if not head else f"starts with {head[:8]!r}"
            raise ValueError(f"{f} is not an MCAP recording or a ROS bag ({what})")


def _jobs(setting: int, n_configs: int) -> int:
    """Processes to use: setting (0 = one per usable CPU), at most one per configuration; 1 where forking
    is unsafe (a process with other threads may fork while one of them holds a lock)."""
    if n_configs <= 1 or threading.active_count() > 1 or "fork" not in multiprocessing.get_all_start_methods():
        return 1
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(n_configs, setting if setting > 0 else cpus))


def _split(config: Config, names: list[str], jobs: int) -> list[list[str]]:
    """Configurations in `jobs` groups of about equal work, the heaviest first (this process takes it: it
    then waits least for the others)."""
    groups: list[list[str]] = [[] for _ in range(jobs)]
    load = [0] * jobs

    def cost(name: str) -> int:
        # a configuration steps and publishes at its frequency (1) and fuses each sensor's stream (1 each)
        return 1 + len(config.fusion.configs[name].sensors)

    for name in sorted(names, key=lambda n: -cost(n)):  # longest first onto the lightest group; stable
        k = load.index(min(load))
        groups[k].append(name)
        load[k] += cost(name)
    order = sorted(range(jobs), key=lambda k: -load[k])
    return [groups[k] for k in order if groups[k]]


_Rows = list[tuple[Any, ...]]
_Extra = tuple[dict[str, tuple[int, int]], list[tuple[float, float, float, bool]], int, dict[str, Any] | None]


def _child(send: Any, path: str, config: Config, names: list[str], compiled: bool) -> None:
    """A worker process: replay its share and send the tracks (or the error) back."""
    part: tuple[dict[str, tuple[str, _Rows, _Extra]], dict[str, NavSat]] | BaseException
    try:
        result = _replay(path, config, names, None, compiled)
        # estimates as plain tuples: a third of the pickling cost of the dataclasses, both ways
        fields = [f.name for f in dataclasses.fields(FusedState)]
        tracks = {n: (t.frame, [tuple(getattr(s, f) for f in fields) for s in t.states],
                      (t.sensors, t.fixes, t.reseeds, t.gps_model)) for n, t in result.tracks.items()}
        part = (tracks, result.navsat)
    except BaseException as exc:  # noqa: BLE001 - whatever it is, the parent re-raises it
        part = exc
    try:
        send.send(part)
    finally:
        send.close()


def _replay(path: str, config: Config, names: list[str], progress: TextIO | None,
            compiled: bool = True) -> ReplayResult:
    started = time.perf_counter()
    engines: dict[str, FusionEngine] = build_engines(config, names, compiled=compiled)
    tracks = {n: Track(n, e.frame) for n, e in engines.items()}
    for e in engines.values():
        if e.navsat is not None:
            e.fix_log = tracks[e.name].fixes  # each fix's fate, for the plot and the table
    periods = {n: 1.0 / e.cfg.frequency_hz for n, e in engines.items()}
    odometry = RawOdometry(params.odometry(config))  # the odometry node's rule, in the log's order
    fixes: list[GpsFix] = []
    truth: list[SimTruth] = []
    first_imu_yaw: float | None = None
    report: ReadReport | BagReport = BagReport() if is_rosbag(path) else ReadReport()
    t_first: float | None = None
    t_last = 0.0
    count = 0
    span_s = None if progress is None or is_rosbag(path) else log_span_s(path)
    bar = Progress("replay", span_s or 1.0, unit=" s of log", out=progress, enabled=bool(span_s))
    last_progress = time.perf_counter()

    # Per message, only what the message needs: the engines due to step (none for most messages: the log
    # carries several messages per 30 Hz tick) and the engines reading its topic (looked up once per topic).
    order = [(tracks[name].states, engine, periods[name]) for name, engine in engines.items()]
    ticks: list[float] = []
    due = -math.inf  # the earliest next tick of any engine

    def step_until(t: float) -> float:
        """Step every engine at its ticks up to t, each in turn; the earliest next tick after."""
        if not ticks:
            ticks.extend(t for _ in order)  # each engine's first tick is the first message's time
        for k, (states, engine, period) in enumerate(order):
            tick = ticks[k]
            while tick <= t:
                est = engine.step(tick)
                if est is not None:
                    states.append(est)
                tick += period
            ticks[k] = tick
        return min(ticks, default=math.inf)

    readers: dict[str, list[FusionEngine]] = {}

    def feed(topic: str, msg: Any) -> None:
        engines_of = readers.get(topic)
        if engines_of is None:
            engines_of = readers[topic] = [e for e in engines.values() if topic in e.sources()]
        for engine in engines_of:
            engine.add(topic, msg)

    shown = bar.enabled or progress is not None
    for topic, msg in _messages(path, config, report):
        t = msg.t
        if t_first is None:
            t_first = t
        # Fuse up to just before this message, as the live node would have between two arrivals.
        before = t - 1e-9
        if not before < due:  # also NaN, which step_until treats as the loop always did
            due = step_until(before)
        t_last = max(t_last, t)
        count += 1
        if topic == "arduino/encoders" and isinstance(msg, EncoderTicks):
            feed("odom/wheel", to_message(odometry.on_encoders(msg)))
        elif topic == "arduino/status" and isinstance(msg, ArduinoStatus):
            odometry.on_status(msg)
        elif topic == "sim/truth" and isinstance(msg, SimTruth):
            truth.append(msg)
        else:
            if topic == "phone/gps" and isinstance(msg, GpsFix):
                fixes.append(msg)
            if topic == "phone/imu" and isinstance(msg, ImuSample) and first_imu_yaw is None \
                    and msg.orientation_xyzw is not None:
                first_imu_yaw = yaw_from_quat(msg.orientation_xyzw)
            if isinstance(msg, ImuSample | GpsFix | BagOdometry):
                feed(topic, msg)
        if not shown:
            continue
        if bar.enabled:
            bar.update(t - t_first)
        elif progress is not None and time.perf_counter() - last_progress > 1.0:
            # A bag, or a log without statistics: no total to take a percentage of.
            last_progress = time.perf_counter()
            done = t - t_first
            rate = done / max(last_progress - started, 1e-9)
            progress.write(f"\rreplay: {done:8.1f} s of log, {rate:6.0f}x real time")
            progress.flush()
    step_until(t_last)
    bar.close()
    if progress is not None and not bar.enabled and time.perf_counter() - started > 1.0:
        progress.write("\n")
    if isinstance(report, ReadReport):
        recovered = bool(report.recovered)
        damage = "; ".join(f"{p.name}: {why}" for p, why in report.truncated.items()) or None
    else:
        recovered, damage = False, report.damage
    for name, e in engines.items():
        tracks[name].sensors = {n: (t.fused, t.rejected) for n, t in e.rejections.tallies.items()}
        tracks[name].reseeds = e.reseeds
        if e.gps_model is not None:
            tracks[name].gps_model = e.gps_model.learned().as_dict()
    utc_offset_s, utc_source = _utc_offset(fixes, report)
    if count == 0:
        # Nothing to fuse is a failed replay, not an empty success (a damaged file reads as zero messages).
        if damage:
            raise ValueError(f"no message could be read ({_shorten(damage)})")
        raise ValueError(f"no message to replay (it needs some of {', '.join(RAW_TOPICS)})")
    return ReplayResult(
        log=str(path), duration_s=t_last - (t_last if t_first is None else t_first), tracks=tracks, fixes=fixes,
        truth=truth,
        first_imu_yaw=first_imu_yaw, messages=count, wall_s=time.perf_counter() - started, recovered=recovered,
        damage=damage, navsat={n: e.navsat for n, e in engines.items() if e.navsat is not None},
        utc_offset_s=utc_offset_s, utc_source=utc_source,
    )


UNIX_2000_S = 946_684_800.0  # a clock reading past this is taken for Unix time, not time since boot


def _utc_offset(fixes: list[GpsFix], report: ReadReport | BagReport) -> tuple[float, str]:
    """(UTC - log time, where it came from): the fixes' own UTC, the recording's wall-clock anchor, a bag's
    stamps (ROS time is Unix time unless the robot ran on simulated time), else none."""
    gps = [f.utc_s - f.t for f in fixes if math.isfinite(f.utc_s)]
    if gps:
        return statistics.median(gps), "gps"  # the median: one fix with a stale or jumped clock does not move it
    if isinstance(report, ReadReport):
        for meta in report.metadata:
            try:
                return float(meta["wall_time_unix_s"]) - float(meta["monotonic_s"]), "recording"
            except (KeyError, ValueError):
                continue
    elif report.start_t is not None and report.start_t > UNIX_2000_S:
        return 0.0, "bag"
    return 0.0, "none"


def _shorten(text: str, limit: int = 300) -> str:
    """text on one line, at most limit characters."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


# --- outputs ------------------------------------------------------------------------------------------------


def table(result: ReplayResult) -> str:
    """A table like the thesis's Table 6.1."""
    head = (f"{'configuration':<18}{'loop x':>9}{'loop y':>9}{'|loop|':>9}{'sigma x':>9}{'sigma y':>9}{'path':>9}"
            f"{'GPS fused/rej':>15}")
    if result.truth:
        head += f"{'true err':>10}"
    lines = [f"{result.log}: {result.duration_s:.1f} s, {result.messages} messages, replayed in "
             f"{result.wall_s:.2f} s ({result.duration_s / max(result.wall_s, 1e-9):.0f}x real time)", head]
    for name, track in result.tracks.items():
        if not track.states:
            lines.append(f"{name:<18}(no estimate: the log lacks this configuration's inputs)")
            continue
        lx, ly = track.loop_closure_xy()
        f = track.final
        row = (f"{name:<18}{lx:9.2f}{ly:9.2f}{math.hypot(lx, ly):9.2f}{math.sqrt(max(f.cov_xy[0][0], 0)):9.2f}"
               f"{math.sqrt(max(f.cov_xy[1][1], 0)):9.2f}{track.path_length_m():9.1f}")
        gps = track.gps_counts()
        row += f"{'-' if gps is None else f'{gps[0]}/{gps[1]}':>15}"
        err = result.true_final_error_m(name)
        if err is not None:
            row += f"{err:10.2f}"
        lines.append(row)
    lines.append("(metres: loop = final - first estimate; sigma = the filter's final standard deviation"
                 + ("; true err = |estimate - simulator truth| at the end" if result.truth else "")
                 + f"; GPS fused/rej = of the log's {len(result.fixes)} fixes, how many the configuration fused and "
                 "rejected)")
    reseeds = {n: t.reseeds for n, t in result.tracks.items() if t.reseeds}
    if reseeds:
        lines.append("GPS refused the map position for long and re-seeded it: "
                     + ", ".join(f"{n} {k} time{'s' if k > 1 else ''}" for n, k in reseeds.items()))
    return "\n".join(lines)


def geodetic_tracks(result: ReplayResult, config: Config) -> dict[str, list[tuple[float, float]]]:
    """(lat, lon) per configuration: the global estimate's own, or a local track anchored at the first fix."""
    return {n: [(lat, lon) for _, lat, lon in pts] for n, pts in timed_geodetic_tracks(result, config).items()}


def timed_geodetic_tracks(result: ReplayResult, config: Config) -> dict[str, list[tuple[float, float, float]]]:
    """(t, lat, lon) per configuration, as geodetic_tracks."""
    out: dict[str, list[tuple[float, float, float]]] = {}
    datum = config.fusion.navsat.datum
    for name, track in result.tracks.items():
        if not track.states:
            continue
        if track.final.lat_deg is not None:  # the global chain knows its own lat/lon
            out[name] = [(s.t, s.lat_deg, s.lon_deg) for s in track.states
                         if s.lat_deg is not None and s.lon_deg is not None]
            continue
        nav = NavSat(NavSatParams(use_local_cartesian=True))
        if result.fixes:
            fix = result.fixes[0]
            at = min(track.states, key=lambda s: abs(s.t - fix.t))
            imu_yaw = result.first_imu_yaw if result.first_imu_yaw is not None else at.yaw_rad
            nav.set_datum_from_fix(fix.lat_deg, fix.lon_deg, 0.0, (at.x_m, at.y_m, 0.0), at.yaw_rad, imu_yaw)
        elif datum is not None:
            nav.set_datum(datum[0], datum[1], datum[2])
        else:
            continue
        out[name] = [(s.t, *nav.map_to_geodetic((s.x_m, s.y_m, 0.0))[:2]) for s in track.states]
    return out


def write_gpx(result: ReplayResult, config: Config, path: str) -> None:
    """GPX 1.1: a track per configuration named after it, and the GPS fixes as a track of their own.

    Every point has its UTC time (ReplayResult.utc_source says where that comes from; `<metadata><desc>`
    says it too). Names are escaped: a configuration may be called "a<b".
    """
    from xml.sax.saxutils import escape

    def pt(t: float, lat: float, lon: float) -> str:
        return f'<trkpt lat="{lat:.8f}" lon="{lon:.8f}"><time>{result.utc(t)}</time></trkpt>'

    tracks = timed_geodetic_tracks(result, config)
    start = min((pts[0][0] for pts in tracks.values() if pts), default=0.0)
    parts = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<gpx version="1.1" creator="roverd" xmlns="http://www.topografix.com/GPX/1/1">',
             f"<metadata><desc>{escape(Path(result.log).name)}: times from {_UTC_SOURCES[result.utc_source]}"
             f"</desc><time>{result.utc(start)}</time></metadata>"]
    for name, pts in tracks.items():
        seg = "".join(pt(*p) for p in pts[::5] + pts[-1:])
        parts.append(f"<trk><name>{escape(name)}</name><trkseg>{seg}</trkseg></trk>")
    if result.fixes:
        seg = "".join(pt(f.t, f.lat_deg, f.lon_deg) for f in result.fixes)
        parts.append(f"<trk><name>gps fixes</name><trkseg>{seg}</trkseg></trk>")
    parts.append("</gpx>")
    Path(path).write_text("\n".join(parts) + "\n")


_UTC_SOURCES = {"gps": "the GPS fixes' own UTC", "recording": "the recording's wall-clock anchor",
                "bag": "the bag's stamps (ROS time)", "none": "the log's clock (no UTC known: seconds since 1970)"}


def geojson(result: ReplayResult, config: Config) -> dict[str, Any]:
    """A GeoJSON FeatureCollection: a LineString per configuration, the fixes as a MultiPoint."""
    features: list[dict[str, Any]] = []
    for name, pts in geodetic_tracks(result, config).items():
        coords = [[lon, lat] for lat, lon in pts[::5] + pts[-1:]]
        features.append({"type": "Feature", "properties": {"configuration": name},
                         "geometry": {"type": "LineString", "coordinates": coords}})
    if result.fixes:
        features.append({"type": "Feature", "properties": {"configuration": "gps fixes"},
                         "geometry": {"type": "MultiPoint",
                                      "coordinates": [[f.lon_deg, f.lat_deg] for f in result.fixes]}})
    return {"type": "FeatureCollection", "features": features}


def plot(result: ReplayResult, config: Config, path: str) -> None:
    """Paths, GPS fixes, covariance ellipses along the path and, with truth, the error over time (PNG)."""
    import matplotlib.pyplot as plt

    fig = figure(result, config)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure(result: ReplayResult, config: Config) -> Any:
    """The plot's matplotlib Figure (the caller closes it): each map-frame configuration's fixes are drawn
    where its map puts them, those it fused as dots and those it rejected as crosses (gid "fixes fused NAME",
    "fixes rejected NAME")."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_truth = bool(result.truth)
    fig, axes = plt.subplots(1, 2 if has_truth else 1, figsize=(14 if has_truth else 8, 7), squeeze=False)
    ax = axes[0][0]
    for name, track in result.tracks.items():
        if not track.states:
            continue
        xs = np.array([s.x_m for s in track.states])
        ys = np.array([s.y_m for s in track.states])
        if has_truth:
            a = align(track.states[0], nearest_truth(result.truth, track.states[0].t))
            pts = np.array([a(x, y) for x, y in zip(xs, ys, strict=True)])
            xs, ys = pts[:, 0], pts[:, 1]
        (line,) = ax.plot(xs, ys, label=f"{name} ({track.frame})", lw=1.2)
        step = max(1, len(track.states) // 12)
        extent = max(float(np.ptp(xs)), float(np.ptp(ys)), 1.0)
        for i in range(0, len(track.states), step):  # 2-sigma ellipses
            cov = np.array(track.states[i].cov_xy)
            vals, vecs = np.linalg.eigh(cov)
            vals = np.sqrt(np.maximum(vals, 0)) * 2
            if vals.max() > extent:
                continue  # e.g. the map frame before its datum: position unknown, nothing to draw
            ang = np.linspace(0, 2 * np.pi, 40)
            ell = vecs @ np.vstack([vals[0] * np.cos(ang), vals[1] * np.sin(ang)])
            ax.plot(xs[i] + ell[0], ys[i] + ell[1], color=line.get_color(), lw=0.5, alpha=0.6)
        nav = result.navsat.get(name)
        if track.fixes and nav is not None and nav.ready:
            # the fixes as this configuration's map has them (its datum), moved as its track was
            pts = np.array([nav.geodetic_to_map(lat, lon, 0.0)[:2] for _, lat, lon, _ in track.fixes])
            if has_truth:
                pts = np.array([a(x, y) for x, y in pts])
            fused = np.array([f[3] for f in track.fixes])
            for mask, marker, what in ((fused, ".", "fused"), (~fused, "x", "rejected")):
                if mask.any():
                    ax.plot(pts[mask, 0], pts[mask, 1], marker, color=line.get_color(), ms=4 if what == "fused" else 6,
                            alpha=0.5 if what == "fused" else 0.9, label=f"{name}: {int(mask.sum())} fixes {what}",
                            gid=f"fixes {what} {name}")
    if has_truth:
        ax.plot([s.x_m for s in result.truth], [s.y_m for s in result.truth], "k--", lw=1, label="truth")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(Path(result.log).name + (" (estimates aligned to truth at the start)" if has_truth else ""))
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    if has_truth:
        ax2 = axes[0][1]
        for name, track in result.tracks.items():
            if not track.states:
                continue
            a = align(track.states[0], nearest_truth(result.truth, track.states[0].t))
            sub = track.states[:: max(1, len(track.states) // 500)]
            err = []
            for s in sub:
                tr = nearest_truth(result.truth, s.t)
                x, y = a(s.x_m, s.y_m)
                err.append(math.hypot(x - tr.x_m, y - tr.y_m))
            ax2.plot([s.t - track.states[0].t for s in sub], err, label=name)
        ax2.set_xlabel("time (s)")
        ax2.set_ylabel("position error (m)")
        ax2.set_title("error against simulator truth")
        ax2.legend(fontsize=8)
        ax2.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def main(args: Any, config: Config, out: TextIO = sys.stdout) -> int:
    """The replay subcommand's body.

    The collector stays off to the end (as in `replay`): the table, the JSON and the tracks' files allocate
    little, but the first allocation with it back on would scan every estimate the replay kept (~0.1 s).
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        return _main(args, config, out)
    finally:
        if enabled:
            gc.enable()


def _main(args: Any, config: Config, out: TextIO) -> int:
    import json

    if not Path(args.log).exists():
        print(f"roverd replay: {args.log}: no such file", file=sys.stderr)
        return 2
    try:
        progress = sys.stderr if shown_at(getattr(args, "log_level", None)) else None
        names = args.fusion or None
        # As the daemon does after start-up: what importing built is never scanned again by the collector,
        # neither during the replay nor in the final collection at exit, where numba's ~75k objects (loaded
        # with the kernels the configurations need; unknown names are refused here) cost ~0.3 s of CPU.
        gc.collect()
        build_engines(config, names, compiled=True)
        gc.freeze()
        result = replay(args.log, config, names, progress=progress)
    except KeyError as exc:
        print(f"roverd replay: {_shorten(exc.args[0])}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as exc:  # not a log, a damaged one, an empty folder, an unreadable file
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        print(f"roverd replay: {args.log}: {_shorten(reason)}", file=sys.stderr)
        return 2
    print(table(result), file=out)
    span = f"{result.duration_s:.1f} s ({result.messages} messages)"
    if result.recovered and result.damage:
        print(f"note: the log had no index (its writer was killed) and ends in a partial record "
              f"({_shorten(result.damage, 160)}): the first {span} were recovered", file=out)
    elif result.recovered:
        print(f"note: the log had no index (its writer was killed): every complete message was recovered ({span})",
              file=out)
    elif result.damage:
        print(f"note: the log is damaged ({_shorten(result.damage, 160)}): only the first {span} were replayed",
              file=out)
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2) + "\n")
    if args.gpx:
        write_gpx(result, config, args.gpx)
    if args.geojson:
        Path(args.geojson).write_text(json.dumps(geojson(result, config)) + "\n")
    if args.plot:
        plot(result, config, args.plot)
    return 0
