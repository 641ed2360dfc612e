"""Record a simulated drive headless, replay it: deterministic, equal to the live run, crash-safe, valid MCAP."""

from __future__ import annotations

import gc
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from roverd import config as config_mod
from roverd import params
from roverd.bus import Bus
from roverd.messages import FusedState
from roverd.nodes.fusion import build_engines
from roverd.nodes.odometry import RawOdometry, to_message
from roverd.record.reader import ReadReport, log_span_s, read_log, read_metadata
from roverd.replay import RAW_TOPICS, ReplayResult, replay
from roverd.sim.headless import HeadlessRun, run_headless
from roverd.sim.scenarios import straight_line
from roverd.topics import FUSION_LOCAL
from tests.helpers.mcap_check import check_with_mcap_library
from tests.helpers.shared_runs import short_drive_recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[HeadlessRun, Path]:
    path, run = short_drive_recording(tmp_path_factory)  # made once per session, read-only here
    return run, path


def test_every_topic_of_a_headless_recording_is_on_the_one_virtual_clock(recorded: tuple[HeadlessRun, Path]) -> None:
    run, path = recorded
    spans: dict[str, list[float]] = {}
    for topic, msg in read_log(path):
        lo_hi = spans.setdefault(topic, [math.inf, -math.inf])
        lo_hi[0], lo_hi[1] = min(lo_hi[0], msg.t), max(lo_hi[1], msg.t)
    assert {"safety/state", "cmd/vel", "drive/motor_cmd", "fusion/local", "phone/imu", "sim/truth"} <= set(spans)
    for topic, (lo, hi) in spans.items():  # 60 s of scenario and 3 s standing still, from t = 0
        assert -0.01 <= lo and hi <= run.duration_s + 0.01, (topic, lo, hi)
    # what the file claims: a 63 s log (its summary), its clock anchor taken on the same clock at the start
    assert log_span_s(path) == pytest.approx(run.duration_s, abs=0.1)
    assert float(read_metadata(path)["monotonic_s"]) == pytest.approx(0.0, abs=0.01)


def test_an_interrupted_headless_recording_keeps_everything_published_and_is_closed(tmp_path: Path) -> None:
    # Ctrl-C 20 s into `roverd sim --record`: the recorder writes in batches, and what it kept is written and
    # the file closed (its summary written) on the way out, so nothing published before the interruption is lost.
    published: list[float] = []

    def interrupt(t: float) -> None:
        if t >= 20.0:
            raise KeyboardInterrupt

    def watch(bus: Bus) -> None:
        bus.get(FUSION_LOCAL).listen("test", lambda m: published.append(m.t))

    path = tmp_path / "cut.mcap"
    with pytest.raises(KeyboardInterrupt):
        run_headless(config_mod.load(None, env={}), straight_line(30.0), record=path, progress=interrupt, watch=watch)
    report = ReadReport()
    read = [msg.t for topic, msg in read_log(path, report=report) if topic == FUSION_LOCAL.name]
    assert not report.recovered and not report.truncated  # closed: read through its summary, undamaged
    assert len(published) > 500 and read == published  # every estimate of the 20 s, none more


def test_two_replays_are_identical(recorded: tuple[HeadlessRun, Path]) -> None:
    _, path = recorded
    cfg = config_mod.Config()
    a, b = replay(str(path), cfg), replay(str(path), cfg)
    assert a.duration_s == pytest.approx(63.0, abs=0.5)
    assert set(a.tracks) == {"wheel", "wheel+imu", "wheel+imu+gps"}
    for name in a.tracks:
        assert len(a.tracks[name].states) > 1500  # 30 Hz for a minute
        assert a.tracks[name].states == b.tracks[name].states  # every field of every estimate, bit for bit
    assert a.to_json() == b.to_json()


def _reference_tracks(path: Path, cfg: config_mod.Config) -> dict[str, list[FusedState]]:
    """The replay's schedule written plainly: before every message each engine steps at each of its ticks
    (the first message's time, then every period) up to just before that message; every message goes to
    every engine reading its topic, wheel odometry made by the odometry node's rule."""
    engines = build_engines(cfg, None, compiled=True)
    odometry = RawOdometry(params.odometry(cfg))
    ticks: dict[str, float] = {}
    states: dict[str, list[FusedState]] = {n: [] for n in engines}

    def step_until(t: float) -> None:
        for name, engine in engines.items():
            tick = ticks.setdefault(name, t)
            while tick <= t:
                est = engine.step(tick)
                if est is not None:
                    states[name].append(est)
                tick += 1.0 / engine.cfg.frequency_hz
            ticks[name] = tick

    t_last = 0.0
    for topic, msg in read_log(path, RAW_TOPICS):
        step_until(msg.t - 1e-9)
        t_last = max(t_last, msg.t)
        if topic == "arduino/encoders":
            topic, msg = "odom/wheel", to_message(odometry.on_encoders(msg))
        elif topic == "arduino/status":
            odometry.on_status(msg)
            continue
        for engine in engines.values():
            if topic in engine.sources():
                engine.add(topic, msg)
    step_until(t_last)
    return states


@pytest.fixture(scope="module")
def one_process(recorded: tuple[HeadlessRun, Path]) -> tuple[ReplayResult, bool]:
    """The recording replayed in this process with the default config (two tests compare against it), and
    whether the garbage collector, enabled before, was enabled again after it."""
    _, path = recorded
    gc.enable()
    result = replay(str(path), config_mod.Config(), jobs=1)
    return result, gc.isenabled()


def test_replay_steps_and_feeds_the_engines_as_the_plain_schedule_does(recorded: tuple[HeadlessRun, Path],
                                                                      one_process: tuple[ReplayResult, bool]) -> None:
    _, path = recorded
    cfg = config_mod.Config()
    ref = _reference_tracks(path, cfg)
    result, gc_enabled_after = one_process
    assert gc_enabled_after  # the collector is off only while the replay runs
    for name, states in ref.items():
        assert len(states) > 1500
        assert result.tracks[name].states == states, name  # every field of every estimate, bit for bit


def test_replay_split_over_processes_equals_one_process(recorded: tuple[HeadlessRun, Path],
                                                       one_process: tuple[ReplayResult, bool]) -> None:
    _, path = recorded
    cfg = config_mod.Config()
    one, split = one_process[0], replay(str(path), cfg, jobs=3)
    assert one.jobs == 1 and split.jobs == 3  # each configuration in its own process
    assert list(split.tracks) == list(one.tracks)  # in the configuration's order
    for name in one.tracks:
        assert split.tracks[name].states == one.tracks[name].states
    assert split.to_json() == one.to_json()
    assert split.fixes == one.fixes and split.truth == one.truth
    gps = split.navsat["wheel+imu+gps"]  # the worker's datum came back with its track
    assert gps.ready and gps.map_to_geodetic((0.0, 0.0, 0.0)) == one.navsat["wheel+imu+gps"].map_to_geodetic(
        (0.0, 0.0, 0.0))


def test_a_failing_replay_worker_raises_in_the_caller(recorded: tuple[HeadlessRun, Path], tmp_path: Path) -> None:
    _, path = recorded
    cfg = config_mod.Config()
    with pytest.raises(FileNotFoundError):
        replay(str(tmp_path / "missing.mcap"), cfg, jobs=2)
    with pytest.raises(KeyError, match="unknown fusion"):
        replay(str(path), cfg, ["wheel", "no-such-config"], jobs=2)


def test_replayed_local_estimate_ends_within_1cm_of_the_live_one(recorded: tuple[HeadlessRun, Path]) -> None:
    _, path = recorded
    cfg = config_mod.Config()
    live = [m for _, m in read_log(path, [FUSION_LOCAL.name]) if isinstance(m, FusedState)]
    assert live and live[-1].config == cfg.fusion.local
    result = replay(str(path), cfg, [cfg.fusion.local])
    track = result.tracks[cfg.fusion.local].states
    end = live[-1]
    mine = min(track, key=lambda s: abs(s.t - end.t))
    assert abs(mine.t - end.t) < 0.04
    # the drive ends standing still, so a step's difference in publish time moves nothing
    assert math.hypot(mine.x_m - end.x_m, mine.y_m - end.y_m) < 0.01
    # yaw within a degree: the two may sit on either side of one IMU sample (noisy heading, 20 ms apart)
    assert abs(math.remainder(mine.yaw_rad - end.yaw_rad, math.tau)) < math.radians(1.0)
    # and the drive itself went somewhere: a 28 m loop
    assert result.tracks[cfg.fusion.local].path_length_m() > 20.0


def test_mcap_library_reads_the_headless_recording_and_every_message_validates(
    recorded: tuple[HeadlessRun, Path],
) -> None:
    run, path = recorded
    topics = check_with_mcap_library(path)
    n = sum(topics.values())
    assert n > 10_000
    for topic in ("arduino/encoders", "phone/imu", "phone/gps", "odom/wheel", "fusion/local", "fusion/global",
                  "cmd/vel", "sim/truth"):
        assert topic in topics
    assert run.recorded == [path]


_CHILD = """
import sys, time
from roverd import config
from roverd.sim.headless import run_headless
from roverd.sim.scenarios import field_loop
print(time.time(), flush=True)
run_headless(config.Config(), field_loop(long_leg_m=9.0, short_leg_m=5.0, duration_s=60.0), record=sys.argv[1],
             speed=1.0)
"""


def test_kill_9_while_recording_leaves_a_file_that_replays_missing_at_most_about_1s(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert child.stdout is not None
        started = float(child.stdout.readline())  # wall clock just before the run: sim time 0
        time.sleep(max(0.0, started + 6.0 - time.time()))
        killed_at_sim_s = time.time() - started  # paced at real time
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    report = ReadReport()
    messages = list(read_log(path, report=report))
    assert report.recovered == [path] and messages
    last_t = max(m.t for _, m in messages)
    # the writer flushes every 0.5 s; allow the start-up before the first step and scheduling noise
    assert last_t > killed_at_sim_s - 1.5
    result = replay(str(path), config_mod.Config())
    assert result.recovered
    assert result.duration_s > killed_at_sim_s - 1.5
    assert all(len(t.states) > 100 for t in result.tracks.values())
