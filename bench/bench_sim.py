"""Simulator speed: the 5.5-minute thesis loop headless (goal: <= 20 s wall, a real-time factor >= 16.5), and
the same loop through the daemon's nodes as `roverd sim --record` runs it, in CPU seconds, with and without the
recording (the fixture of the slowest simulator tests)."""

from __future__ import annotations

import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from roverd import config
from roverd.sim.headless import run_headless
from roverd.sim.physics import SkidSteerPhysics
from roverd.sim.rover import RoverParams
from roverd.sim.scenarios import field_loop, run_scenario, straight_line
from roverd.sim.sensors import SensorReading
from roverd.sim.world import load_world


def headless_cpu_s(record: bool, quick: bool = False) -> float:
    """CPU seconds of one headless run (the field loop; quick: a 20 m straight line), recorded or not."""
    scenario = straight_line() if quick else field_loop()
    cfg = config.load(None)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.process_time()
        run_headless(cfg, scenario, record=Path(tmp) / "run.mcap" if record else None)
        return time.process_time() - t0


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Measure the loop's wall time and real-time factor, and the cost of a sonar ping and a physics step."""
    world = load_world()
    scenario = field_loop()
    repeats = 1 if quick else 3
    walls, closures, counts = [], [], []
    for seed in range(repeats):
        n = 0

        def count(_: SensorReading) -> None:
            nonlocal n
            n += 1

        result = run_scenario(scenario, world, RoverParams(), seed, on_reading=count)
        walls.append(result.wall_s)
        closures.append(result.loop_closure_m)
        counts.append(n)
    wall = statistics.median(walls)

    # The sonar's hot path: one beam query against the lot (152 segments, 5 poles) from the aisle.
    pings = 200 if quick else 2000
    t0 = time.perf_counter()
    for k in range(pings):
        world.nearest_in_cone(30.0, 32.1, math.radians(k % 181), math.radians(10.0), 3.0)
    sonar_us = (time.perf_counter() - t0) / pings * 1e6

    physics = SkidSteerPhysics(RoverParams().physics, world, np.random.default_rng(0), world.start)
    steps = 2000 if quick else 20000
    t0 = time.perf_counter()
    for _ in range(steps):
        physics.step(0.3, 0.3)
    step_us = (time.perf_counter() - t0) / steps * 1e6

    # The daemon's nodes on the same loop (odometry, drive, sonar, both fusion chains, the phone and Arduino
    # conversions, the codecs), alternated so that a busy machine slows both alike; the first run compiles or
    # loads the kernels, so it is not counted.
    headless_cpu_s(record=False, quick=True)
    recorded, unrecorded = [], []
    for _ in range(repeats):
        recorded.append(headless_cpu_s(record=True, quick=quick))
        unrecorded.append(headless_cpu_s(record=False, quick=quick))

    return {
        "headless_recorded_cpu_s": round(statistics.median(recorded), 2),
        "headless_unrecorded_cpu_s": round(statistics.median(unrecorded), 2),
        "headless_scenario": "straight_line" if quick else "field_loop",
        "loop_sim_s": scenario.duration_s,
        "loop_wall_s": round(wall, 3),
        "loop_real_time_factor": round(scenario.duration_s / wall, 1),
        "loop_goal_met": "yes" if wall <= 20.0 else "no",
        "loop_readings": int(statistics.median(counts)),
        "loop_closure_m_median": round(statistics.median(closures), 2),
        "sonar_cone_query_us": round(sonar_us, 1),
        "physics_step_us": round(step_us, 2),
        "runs": repeats,
    }


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key}: {value}")
