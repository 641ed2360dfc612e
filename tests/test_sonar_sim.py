"""Sonar against the simulator, through the whole daemon (pty Arduino, sonar node, drive node, safety).

Five approaches to a wall inside the forward cone: the obstacle hold stops the rover with room to spare, and
reversing away works during the hold. A standing rover's scan matches the simulator's own geometry. Forward
held for 30 s towards obstacles that only some looks of the sweep see (a car's narrow end, a light pole, a
0.3 m box), headless: the rover stops short and stays stopped. The daemon runs on virtual time
(`roverd.clock.VirtualClock`), the headless runs on the simulator's: none of them waits for the wall clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import tomllib
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path

import pytest
import tomli_w

from roverd import config
from roverd.app import Daemon
from roverd.bus import Bus
from roverd.clock import VirtualClock
from roverd.host import RunOptions
from roverd.messages import CmdVel, SimTruth
from roverd.sim.headless import run_headless
from roverd.sim.physics import PhysicsParams
from roverd.sim.scenarios import Scenario, Segment
from roverd.sim.world import DEFAULT_WORLD, World, load_world
from roverd.topics import CMD_VEL, LINK_ARDUINO, SIM_TRUTH, SONAR_SCAN

WALL_X = 5.0  # the wall's face
BODY_RADIUS_M = 0.23  # the simulator's collision footprint
# Both test worlds: the same datum and a 40 m square; their own name, start and obstacles follow.
HEADER = """
[datum]
lat_deg = 27.3858
lon_deg = -82.5572
[bounds]
min_x_m = -20.0
min_y_m = -20.0
max_x_m = 20.0
max_y_m = 20.0
"""
WORLD = """name = "wall"
""" + HEADER + """[start]
x_m = {x}
y_m = 0.0
yaw_deg = {yaw}
[[rect]]
name = "wall"
x_m = {wall_centre}
y_m = 0.0
length_m = 0.4
width_m = 30.0
"""


CLUTTER = """name = "clutter"
""" + HEADER + """[start]
x_m = 0.0
y_m = 0.0
yaw_deg = 0.0
[[rect]]
name = "wall_ahead"
x_m = 2.2
y_m = 0.0
length_m = 0.3
width_m = 3.0
[[rect]]
name = "car_right"
x_m = 0.5
y_m = -1.8
length_m = 4.0
width_m = 1.8
[[circle]]
name = "pole_left"
x_m = 0.3
y_m = 1.4
radius_m = 0.15
[[polygon]]
name = "kerb_left_ahead"
points_m = [[1.0, 2.2], [2.0, 1.6], [2.6, 2.4], [1.4, 2.9]]
"""


def on_virtual_time(main: Callable[[VirtualClock], Awaitable[None]]) -> None:
    """Run main(clock) on a loop of a new VirtualClock."""
    clock = VirtualClock()

    async def run() -> None:
        await main(clock)

    clock.run(run())


@contextlib.asynccontextmanager
async def run_daemon(world: Path, clock: VirtualClock, speed: float = 1.0) -> AsyncIterator[Daemon]:
    cfg = config.load(None, env={}, overrides={"api.port": 0, "sim.world": str(world), "sim.speed_factor": speed})
    daemon = Daemon(cfg, RunOptions(sim=True, clock=clock))
    task = asyncio.create_task(daemon.run(), name="daemon")
    try:
        for _ in range(200):
            await asyncio.sleep(0.05)
            link = daemon.bus.get(LINK_ARDUINO).last
            if link is not None and link.connected and daemon.bus.get(SIM_TRUTH).last:
                break
        yield daemon
    finally:
        daemon.request_stop("test")
        await asyncio.wait_for(task, 10)


async def drive_for(daemon: Daemon, v: float, seconds: float, until=None) -> None:  # type: ignore[no-untyped-def]
    topic, clock = daemon.bus.get(CMD_VEL), daemon.clock
    end = clock.now() + seconds
    while clock.now() < end:
        topic.publish(CmdVel(t=clock.now(), linear_mps=v, angular_rps=0.0, source="auto"))
        await clock.sleep(0.1)
        if until is not None and until():
            return


def wall_gap(t: SimTruth) -> float:
    """Free space between the rover's body and the wall, m."""
    return WALL_X - t.x_m - BODY_RADIUS_M


@pytest.mark.slow
@pytest.mark.parametrize("approach_deg", [-15, -7, 0, 7, 15])
def test_obstacle_hold_stops_before_the_wall_and_allows_reversing(tmp_path: Path, approach_deg: int) -> None:
    world = tmp_path / "wall.toml"
    world.write_text(WORLD.format(x=2.0, yaw=approach_deg, wall_centre=WALL_X + 0.2))
    on_virtual_time(lambda clock: _approach_the_wall(world, clock, approach_deg))


async def _approach_the_wall(world: Path, clock: VirtualClock, approach_deg: int) -> None:
    async with run_daemon(world, clock) as daemon:
        truth = daemon.bus.get(SIM_TRUTH)
        gaps: list[float] = []
        unsub = truth.listen("test", lambda m: gaps.append(wall_gap(m)))
        await drive_for(daemon, 0.5, 12.0, until=lambda: daemon.runtime.safety and daemon.runtime.safety.obstacle_hold
                        and abs(truth.last.vx_mps) < 0.01)
        await drive_for(daemon, 0.5, 1.0)  # keep asking to go forward: the hold must keep refusing
        held = truth.last
        assert held is not None and daemon.runtime.safety is not None and daemon.runtime.safety.obstacle_hold
        assert min(gaps) >= 0.1, f"only {min(gaps):.3f} m to spare at {approach_deg} deg"
        assert dict(held.extra)["collisions"] == 0.0
        assert held.x_m > 2.5  # it did drive towards the wall first
        await drive_for(daemon, -0.3, 1.5)  # reversing away works during the hold
        assert truth.last is not None and truth.last.x_m < held.x_m - 0.2
        unsub()


@pytest.mark.slow
def test_scan_matches_the_simulators_geometry(tmp_path: Path) -> None:
    world_file = tmp_path / "clutter.toml"
    world_file.write_text(CLUTTER)
    on_virtual_time(lambda clock: _scan_a_standing_rover(world_file, clock))


async def _scan_a_standing_rover(world_file: Path, clock: VirtualClock) -> None:
    async with run_daemon(world_file, clock, speed=3.0) as daemon:
        scans = daemon.bus.get(SONAR_SCAN).subscribe("test", policy="all")
        truth = daemon.bus.get(SIM_TRUTH)
        scan = None
        async with asyncio.timeout(30):
            while scan is None or len(scan.points) < 150:
                scan = await scans.__anext__()
        pose = truth.last
        assert pose is not None
        world = load_world(world_file)
        mount_x = daemon.config.sonar.mount_x_m
        errors, both_empty = [], 0
        sx, sy = pose.x_m + mount_x * math.cos(pose.yaw_rad), pose.y_m + mount_x * math.sin(pose.yaw_rad)
        for bearing, rng, _t in scan.points:
            true = world.nearest_in_cone(sx, sy, pose.yaw_rad + bearing, math.radians(10.0), 3.0)
            if math.isinf(rng) and math.isinf(true):
                both_empty += 1
            elif math.isfinite(rng) and math.isfinite(true):
                errors.append(abs(rng - true))
        assert errors, "the scan should see something in the parking lot"
        errors.sort()
        assert errors[len(errors) // 2] <= 0.02, f"median error {errors[len(errors) // 2]:.3f} m"


# Targets in the default parking lot, each approached head-on from 3 m (chassis centre to the near face):
# start pose (x m, y m, yaw deg), and an obstacle to add to the world if it has none of that kind.
TARGETS: dict[str, tuple[tuple[float, float, float], dict[str, object] | None]] = {
    # car_north_48's narrow end, its face at y = 36.70: the path of the report (2 m west of the start, north)
    "car_narrow_end": ((48.0, 33.70, 90.0), None),
    # pole_east, radius 0.15 m at (53.5, 21.0), from the north
    "light_pole": ((53.5, 24.15, -90.0), None),
    # a 0.3 m box 3 m ahead of the world's own start
    "box_0.3m": ((50.0, 32.1, 180.0),
                 {"name": "box", "x_m": 46.85, "y_m": 32.1, "length_m": 0.3, "width_m": 0.3}),
}


def held_forward(tmp_path: Path, target: str, segments: tuple[Segment, ...]) -> tuple[list[SimTruth], World]:
    """Run the segments headless from the target's start; the truth every 0.1 s and the world it ran in."""
    (x0, y0, yaw_deg), extra = TARGETS[target]
    data = tomllib.loads(DEFAULT_WORLD.read_text())
    data["start"] = {"x_m": x0, "y_m": y0, "yaw_deg": yaw_deg}
    if extra is not None:
        data["rect"].append(extra)
    world_file = tmp_path / f"{target}.toml"
    world_file.write_text(tomli_w.dumps(data))
    cfg = config.load(None, env={}, overrides={"sim.world": str(world_file)})
    trace: list[SimTruth] = []

    def watch(bus: Bus) -> None:
        bus.get(SIM_TRUTH).listen("test", trace.append)

    run = run_headless(cfg, Scenario(target, "joystick held forward", segments), watch=watch)
    assert run.duration_s >= sum(seg.duration_s for seg in segments)
    return trace, load_world(world_file)


@pytest.mark.parametrize("target", list(TARGETS))
def test_forward_held_towards_a_narrow_obstacle_stops_short_without_creeping(tmp_path: Path, target: str) -> None:
    trace, world = held_forward(tmp_path, target, (Segment(30.0, 0.5),))
    (x0, y0, yaw_deg), _ = TARGETS[target]
    body_m = PhysicsParams().radius_m  # the simulator's footprint; the front of the chassis is on it
    heading = math.radians(yaw_deg)
    progress = [(m.x_m - x0) * math.cos(heading) + (m.y_m - y0) * math.sin(heading) for m in trace]
    first_stop = next(i for i, m in enumerate(trace) if progress[i] > 1.0 and abs(m.vx_mps) < 0.01)
    gap = world.clearance_m(trace[-1].x_m, trace[-1].y_m) - body_m
    creep = max(progress[first_stop:]) - progress[first_stop]
    assert progress[first_stop] > 2.0, "it should have driven most of the way first"
    assert gap >= 0.25, f"{target}: ended {gap:.3f} m short"
    assert creep < 0.02, f"{target}: crept {creep:.3f} m after the first stop"
    assert dict(trace[-1].extra)["collisions"] == 0.0


def test_turning_away_from_a_held_obstacle_lets_forward_go_on(tmp_path: Path) -> None:
    # Held at the car's narrow end, turn left a quarter in place: the remembered car leaves the forward cone.
    segments = (Segment(12.0, 0.5), Segment(math.pi / 2, 0.0, 1.0), Segment(4.0, 0.5))
    trace, _ = held_forward(tmp_path, "car_narrow_end", segments)
    held = next(m for m in trace if m.t >= 12.0)
    end = trace[-1]
    assert held.x_m - end.x_m > 1.5, "it should have driven west after turning"
    assert dict(end.extra)["collisions"] == 0.0
