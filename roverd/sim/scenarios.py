"""Scripted drives: (linear m/s, angular rad/s) requests as a function of time, run headless on a SimRover.

The runner turns each request into motor commands with an open-loop feed-forward (wheel speeds from the
nominal effective track, divided by the full-battery top speed). That is a stand-in for the drive controller:
when a scenario is driven through roverd, the daemon's closed loop (twist -> wheel targets -> PID on the
encoders) replaces this mapping, and battery sag and slip are then corrected rather than just suffered.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from roverd.sim.physics import PhysicsParams
from roverd.sim.rover import RoverParams, SimRover, Truth
from roverd.sim.sensors import SensorReading
from roverd.sim.world import Pose2D, World


@dataclass(frozen=True, slots=True)
class Segment:
    """A piece of a drive: constant (v, w) for duration_s, plus an optional zero-mean heading weave."""

    duration_s: float
    v_mps: float
    w_rps: float = 0.0
    weave_rad: float = 0.0  # amplitude of the heading deviation (a driver's wobble on the joystick)
    weave_cycles: int = 0  # whole cycles per segment, so the weave adds no net turn and no net drift


@dataclass(frozen=True, slots=True)
class Scenario:
    """A named scripted drive; `request(t)` gives (linear m/s, angular rad/s) at time t (s)."""

    name: str
    description: str
    segments: tuple[Segment, ...]
    start: Pose2D | None = None  # None: the world's start pose
    _starts: tuple[float, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        starts, t = [], 0.0
        for seg in self.segments:
            starts.append(t)
            t += seg.duration_s
        object.__setattr__(self, "_starts", tuple(starts))

    @property
    def duration_s(self) -> float:
        """Total length of the drive (s)."""
        return sum(s.duration_s for s in self.segments)

    def request(self, t_s: float) -> tuple[float, float]:
        """(linear m/s, angular rad/s) requested at t_s; (0, 0) outside the drive."""
        if t_s < 0 or not self.segments:
            return 0.0, 0.0
        i = bisect.bisect_right(self._starts, t_s) - 1
        seg = self.segments[i]
        tau = t_s - self._starts[i]
        if tau >= seg.duration_s:
            return 0.0, 0.0
        w = seg.w_rps
        if seg.weave_rad and seg.weave_cycles:
            omega = math.tau * seg.weave_cycles / seg.duration_s
            w += seg.weave_rad * omega * math.cos(omega * tau)  # d/dt of a sin(omega tau)
        return seg.v_mps, w


def feed_forward(v_mps: float, w_rps: float, physics: PhysicsParams) -> tuple[float, float]:
    """Open-loop motor commands (-1..1) for a (linear m/s, angular rad/s) request at full battery.

    Wheel speeds v -+ w * track_eff / 2; when one side would exceed full command both are scaled down
    together, keeping the requested curvature.
    """
    half = 0.5 * w_rps * physics.effective_track_m
    left, right = (v_mps - half) / physics.max_speed_mps, (v_mps + half) / physics.max_speed_mps
    peak = max(abs(left), abs(right))
    if peak > 1.0:
        left, right = left / peak, right / peak
    return left, right


# --- the scenarios -----------------------------------------------------------------------------------------


def field_loop(
    long_leg_m: float = 40.0,
    short_leg_m: float = 22.2,
    duration_s: float = 330.0,
    turn_radius_m: float = 0.6,
    grid_s: float = 0.05,
) -> Scenario:
    """The thesis field test: a rough rectangle, left turns, 5.5 minutes, ending where it started.

    Starts facing the first long leg (west in the parking lot). Opposite legs are driven identically and
    all four turns are the same arc, so with no noise the path closes: each leg's displacement is cancelled
    by its opposite, rotated 180 degrees. Long legs are a little faster and weave; speeds are solved so the
    whole drive takes duration_s. Segment durations are whole multiples of grid_s (the command period), so a
    runner sampling requests on that grid reproduces each turn exactly.
    """
    v_turn, pause_start_s, pause_end_s = 0.3, 1.0, 2.0
    t_turn = _on_grid((math.pi / 2) * turn_radius_m / v_turn, grid_s)
    w_turn = (math.pi / 2) / t_turn
    turn_radius_m = v_turn / w_turn
    straight_long, straight_short = long_leg_m - 2 * turn_radius_m, short_leg_m - 2 * turn_radius_m
    t_straight = duration_s - pause_start_s - pause_end_s - 4 * t_turn
    if straight_long <= 0 or straight_short <= 0 or t_straight <= 0:
        raise ValueError("legs too short for the turn radius, or duration too short")
    # Long legs at 1.15 k, short ones at 0.85 k: 2 (L / 1.15 k + S / 0.85 k) = t_straight.
    k = 2 * (straight_long / 1.15 + straight_short / 0.85) / t_straight
    t_long = _on_grid(straight_long / (1.15 * k), grid_s)
    t_short = _on_grid(straight_short / (0.85 * k), grid_s)
    pause_end_s = duration_s - pause_start_s - 2 * (t_long + t_short) - 4 * t_turn  # absorbs the rounding
    leg_long = Segment(t_long, straight_long / t_long, weave_rad=math.radians(3.0), weave_cycles=2)
    leg_short = Segment(t_short, straight_short / t_short)
    turn = Segment(t_turn, v_turn, w_turn)
    block = (leg_long, turn, leg_short, turn)
    return Scenario(
        name="field_loop",
        description=f"rough {long_leg_m:g} m x {short_leg_m:g} m rectangle loop, left turns, {duration_s:g} s",
        segments=(Segment(pause_start_s, 0.0), *block, *block, Segment(pause_end_s, 0.0)),
    )


def _on_grid(t_s: float, grid_s: float) -> float:
    return max(1, round(t_s / grid_s)) * grid_s


def straight_line(length_m: float = 20.0, speed_mps: float = 0.5, grid_s: float = 0.05) -> Scenario:
    """Drive straight ahead length_m at about speed_mps (duration on the command grid), then stop for 2 s."""
    t = _on_grid(length_m / speed_mps, grid_s)
    return Scenario(
        name="straight_20m",
        description=f"{length_m:g} m straight at {speed_mps:g} m/s",
        segments=(Segment(t, length_m / t), Segment(2.0, 0.0)),
    )


def spin_in_place(turns: float = 2.0, rate_rps: float = 1.0, grid_s: float = 0.05) -> Scenario:
    """Spin counter-clockwise in place `turns` revolutions at about rate_rps (rad/s), then stop for 2 s."""
    t = _on_grid(turns * math.tau / rate_rps, grid_s)
    return Scenario(
        name="spin",
        description=f"{turns:g} turns in place at {rate_rps:g} rad/s",
        segments=(Segment(t, 0.0, turns * math.tau / t), Segment(2.0, 0.0)),
    )


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "field_loop": field_loop,
    "straight_20m": straight_line,
    "spin": spin_in_place,
}


# --- running -------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class ScenarioRun:
    """The result of a headless run: the truth trace (arrays), the readings and the wall time."""

    scenario: str
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    v_mps: np.ndarray
    battery_v: np.ndarray
    final: Truth
    start: Truth
    readings: list[SensorReading]
    wall_s: float

    @property
    def loop_closure_m(self) -> float:
        """Distance between the final and the start position (m)."""
        return math.hypot(self.final.x_m - self.start.x_m, self.final.y_m - self.start.y_m)

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return (self.final.t_s - self.start.t_s) / max(self.wall_s, 1e-12)


def run_scenario(
    scenario: Scenario,
    world: World | None = None,
    params: RoverParams | None = None,
    seed: int | None = 0,
    *,
    control_hz: float = 20.0,
    record_hz: float = 10.0,
    keep_readings: bool = True,
    on_reading: Callable[[SensorReading], None] | None = None,
) -> ScenarioRun:
    """Run a scenario headless, as fast as possible; commands are updated at control_hz (s^-1) like MOTOR frames."""
    rover = SimRover(world, params, seed, start=scenario.start)
    physics = rover.params.physics
    readings: list[SensorReading] = []
    sink = on_reading if on_reading is not None else (readings.append if keep_readings else None)
    steps_per_cmd = max(1, round(physics.step_hz / control_hz))
    steps_per_rec = max(1, round(physics.step_hz / record_hz))
    n_steps = round(scenario.duration_s * physics.step_hz)
    rec: list[tuple[float, float, float, float, float, float]] = []
    ph = rover.physics
    start = rover.truth()
    wall0 = time.perf_counter()
    for i in range(n_steps):
        if i % steps_per_cmd == 0:
            rover.set_motors(*feed_forward(*scenario.request(rover.t_s), physics))
        out = rover.step()
        if sink is not None:
            for r in out:
                sink(r)
        if i % steps_per_rec == 0:
            rec.append((ph.t_s, ph.x_m, ph.y_m, ph.yaw_rad, ph.v_mps, ph.battery_v))
    wall = time.perf_counter() - wall0
    arr = np.array(rec, dtype=float).reshape(-1, 6)
    return ScenarioRun(
        scenario=scenario.name,
        t_s=arr[:, 0],
        x_m=arr[:, 1],
        y_m=arr[:, 2],
        yaw_rad=arr[:, 3],
        v_mps=arr[:, 4],
        battery_v=arr[:, 5],
        final=rover.truth(),
        start=start,
        readings=readings,
        wall_s=wall,
    )
