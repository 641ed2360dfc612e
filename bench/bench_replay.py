"""Replay speed of the simulated 5.5-minute field loop through the three fusion configurations, and the
headless recording speed, both as multiples of real time; with where the replay's time goes. Then
robot_localization's Jackal bag (61 s) through etc/jackal-bag.toml (its own 3D test configuration, plus the
2D and odometry-only variants), and each configuration alone in-process.

For both logs `roverd replay` runs from the shell as a user runs it: the wall time of the whole process
(interpreter start, imports, the compiled kernels, reading, fusion, output) and its CPU time (user +
system, the forked workers' included), which load on a shared machine inflates less; the 1-minute load
average is reported beside them. Where a fresh process spends it: `import roverd.replay`, the compiled
kernels (the modules `make kernels` builds ahead of time; a kernel not built comes from numba's cache in
roverd/core/__pycache__, which a fresh checkout fills on its first replay, ~10 s, so the bench replays once
before it measures), reading and decoding the log, and the fusion (one process: the rest).
"""

from __future__ import annotations

import gc
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from roverd import config as config_mod
from roverd.record.reader import ReadReport, read_log
from roverd.record.rosbag import BAG_TOPIC_TYPES, read_bag
from roverd.replay import RAW_TOPICS, replay
from roverd.sim.headless import run_headless
from roverd.sim.scenarios import field_loop

ROOT = Path(__file__).resolve().parent.parent
JACKAL_BAG = ROOT.parent / "shared" / "data" / "rosbag" / "jackal-odom-imu-61s.bag"
JACKAL_CONFIG = ROOT / "etc" / "jackal-bag.toml"
GOAL_X_REAL_TIME = 200


def _shell(argv: list[str], repeats: int) -> tuple[float, float]:
    """Medians of (wall s, CPU s of user + system) of `python ARGV`, as from a shell."""
    walls, cpus = [], []
    for _ in range(repeats):
        before = os.times()
        t0 = time.perf_counter()
        subprocess.run([sys.executable, *argv], cwd=ROOT, check=True, capture_output=True, timeout=300)
        walls.append(time.perf_counter() - t0)
        after = os.times()
        cpus.append(after.children_user - before.children_user + after.children_system - before.children_system)
    return statistics.median(walls), statistics.median(cpus)


def _shell_replay(argv: list[str], repeats: int) -> tuple[float, float]:
    """Medians of (wall s, CPU s) of `python -m roverd replay ARGV`, as from a shell."""
    return _shell(["-m", "roverd", "replay", *argv], repeats)


# A fresh process up to the replay: the imports, then the kernels the configurations need (the modules built
# ahead of time, or numba and its cached JIT for a kernel not built).
_KERNELS = """
import sys, time
from roverd import config
from roverd.nodes.fusion import build_engines
t = time.process_time()
build_engines(config.load(sys.argv[1], env={}) if len(sys.argv) > 1 else config.Config(), compiled=True)
print(time.process_time() - t)
"""


def start_up(config_path: Path | None, repeats: int) -> dict[str, float]:
    """CPU s of a fresh process's `import roverd.replay` and of loading the kernels, medians."""
    _, imports = _shell(["-c", "import roverd.cli, roverd.replay"], repeats)
    kernels = []
    for _ in range(repeats):
        proc = subprocess.run([sys.executable, "-c", _KERNELS, *([str(config_path)] if config_path else [])],
                              cwd=ROOT, check=True, capture_output=True, text=True, timeout=300)
        kernels.append(float(proc.stdout.split()[-1]))
    return {"imports_cpu_s": round(imports, 3), "kernels_cpu_s": round(statistics.median(kernels), 3)}


def jackal(quick: bool = False) -> dict[str, float | int | str]:
    """robot_localization's Jackal bag through etc/jackal-bag.toml: from the shell and per configuration."""
    if not JACKAL_BAG.exists():
        return {"jackal_bag": "absent"}
    cfg = config_mod.load(JACKAL_CONFIG, env={})
    repeats = 1 if quick else 3
    duration = replay(str(JACKAL_BAG), cfg, ["odom"], jobs=1).duration_s  # also warms numba's cache
    wall, cpu = _shell_replay([str(JACKAL_BAG), "--config", str(JACKAL_CONFIG)], repeats)
    out: dict[str, float | int | str] = {
        "jackal_bag_s": round(duration, 1),
        "jackal_shell_wall_s": round(wall, 3),
        "jackal_shell_cpu_s": round(cpu, 3),
        "jackal_shell_x_real_time": round(duration / wall, 1),
        "jackal_shell_cpu_x_real_time": round(duration / cpu, 1),
        "jackal_shell_load_avg_1min": round(os.getloadavg()[0], 1),
        "jackal_goal_x_real_time": GOAL_X_REAL_TIME,
    }
    out.update({f"jackal_{k}": v for k, v in start_up(JACKAL_CONFIG, repeats).items()})
    t0 = time.perf_counter()
    for _ in range(repeats):
        sum(1 for _ in read_bag(str(JACKAL_BAG), dict(cfg.replay.topic_map)))
    read = (time.perf_counter() - t0) / repeats
    out["jackal_read_decode_only_x_real_time"] = round(duration / read, 1)
    for name in cfg.fusion.configs:
        walls = [replay(str(JACKAL_BAG), cfg, [name], jobs=1).wall_s for _ in range(repeats)]
        key = name.replace("+", "_").replace(" ", "_")
        out[f"jackal_{key}_only_x_real_time"] = round(duration / statistics.median(walls), 1)
        out[f"jackal_{key}_only_read_share"] = round(read / statistics.median(walls), 3)
    # side by side: robot_localization's 3D configuration through the compiled and the numpy 15-state filter
    fast, slow = [], []
    for _ in range(repeats):
        fast.append(replay(str(JACKAL_BAG), cfg, ["odom+imu"], jobs=1).wall_s)
        slow.append(replay(str(JACKAL_BAG), cfg, ["odom+imu"], jobs=1, compiled=False).wall_s)
    out["jackal_odom_imu_numpy_filter_x_real_time"] = round(duration / statistics.median(slow), 1)
    out["ratio_jackal_odom_imu_numpy_to_compiled"] = round(statistics.median(slow) / statistics.median(fast), 2)
    return out


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Record the loop headless once, replay it (3 configurations) several times; medians. Then the Jackal bag."""
    logging.getLogger("roverd").setLevel(logging.WARNING)
    scenario = field_loop(long_leg_m=12.0, short_leg_m=7.0, duration_s=60.0) if quick else field_loop()
    repeats = 1 if quick else 3
    cfg = config_mod.Config()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "loop.mcap"
        rec = run_headless(cfg, scenario, record=path)
        gc.collect()
        gc.freeze()  # as `roverd replay` does before it starts
        walls, serial_walls, read_walls, serial_cpus, read_cpus = [], [], [], [], []
        jobs = 1
        duration = 0.0
        names = list(cfg.fusion.configs)
        per_config: dict[str, list[float]] = {n: [] for n in names}
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            n = sum(1 for _ in read_log(path, RAW_TOPICS, report=ReadReport(), types=BAG_TOPIC_TYPES))
            read_walls.append(time.perf_counter() - t0)
            read_cpus.append(time.process_time() - c0)
            result = replay(str(path), cfg)  # the default: configurations split over the CPUs
            walls.append(result.wall_s)
            jobs = result.jobs
            duration = result.duration_s
            c0 = time.process_time()
            serial_walls.append(replay(str(path), cfg, jobs=1).wall_s)
            serial_cpus.append(time.process_time() - c0)
            for name in names:
                per_config[name].append(replay(str(path), cfg, [name]).wall_s)
        wall = statistics.median(walls)
        read = statistics.median(read_walls)
        shell_wall, shell_cpu = _shell_replay([str(path)], repeats)
        load = os.getloadavg()[0]
        out: dict[str, float | int | str] = {
            "scenario_s": round(duration, 1),
            "messages": n,
            "replay_3_configs_x_real_time": round(duration / wall, 1),
            "replay_3_configs_s": round(wall, 3),
            "replay_processes": jobs,
            "replay_3_configs_one_process_x_real_time": round(duration / statistics.median(serial_walls), 1),
            "read_decode_only_x_real_time": round(duration / read, 1),
            "read_decode_share_of_one_process_replay": round(read / statistics.median(serial_walls), 3),
            "replay_3_configs_one_process_cpu_s": round(statistics.median(serial_cpus), 3),
            "read_decode_only_cpu_s": round(statistics.median(read_cpus), 3),
            "headless_record_x_real_time": round(rec.real_time_factor, 1),
            "loop_shell_wall_s": round(shell_wall, 3),
            "loop_shell_cpu_s": round(shell_cpu, 3),
            "loop_shell_x_real_time": round(duration / shell_wall, 1),
            "loop_shell_cpu_x_real_time": round(duration / shell_cpu, 1),
            "loop_shell_load_avg_1min": round(load, 1),
            "goal_replay_x_real_time": GOAL_X_REAL_TIME,
            "goal_loop_shell_x_real_time": f">= {GOAL_X_REAL_TIME}: "
                                           f"{'met' if duration / shell_wall >= GOAL_X_REAL_TIME else 'missed'}",
        }
        out.update({f"loop_{k}": v for k, v in start_up(None, repeats).items()})
        for name in names:
            key = name.replace("+", "_")
            out[f"replay_{key}_only_x_real_time"] = round(duration / statistics.median(per_config[name]), 1)
    out.update(jackal(quick))
    return out


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k:40s} {v}")
