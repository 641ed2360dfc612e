"""The simulator as a daemon backend (`roverd run --sim`) or as its own process (`roverd sim`).

`Simulator` creates the pseudo-terminal and binds the phone's port at once (cheap, synchronous), so the
serial path and the phone URL are known before anything runs; `run()` then builds the rover off the event
loop (loading a world takes tens of ms), plugs in the simulated Arduino and phone, and steps the physics in
real time x speed until cancelled. Everything above sees only the pty and the WebSocket, as with hardware.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from roverd.clock import MONOTONIC, Clock
from roverd.config import SimConfig
from roverd.hil import HarnessError, HilHarness
from roverd.messages import SimTruth
from roverd.sim.arduino import PtyPair, SimArduino, close_pty, open_pty
from roverd.sim.hil_bridge import HilBridge, HilError, start_harness
from roverd.sim.phone import PhoneTiming, SimPhone, SimPhoneParams, bind_socket
from roverd.sim.physics import PhysicsParams
from roverd.sim.realtime import RealTimeRunner
from roverd.sim.rover import RoverParams, SimRover, Wiring
from roverd.sim.scenarios import SCENARIOS, Scenario, feed_forward
from roverd.sim.sensors import SensorParams, SensorReading, gps_preset
from roverd.sim.world import WORLDS_DIR, Datum, World, load_world

if TYPE_CHECKING:
    from roverd.bus import Bus
    from roverd.host import ServiceHost

log = logging.getLogger(__name__)

TRUTH_RATE_HZ = 10.0
SCENARIO_CMD_HZ = 20.0  # like the daemon's MOTOR frames


class SimulatorError(RuntimeError):
    """The simulator cannot run as asked."""


def world_path(name: str) -> Path:
    """A world by name (a file in roverd/sim/worlds/) or by path to a .toml file."""
    p = Path(name)
    if p.suffix == ".toml" and p.exists():
        return p
    candidate = WORLDS_DIR / f"{name}.toml"
    if not candidate.exists():
        known = ", ".join(sorted(f.stem for f in WORLDS_DIR.glob("*.toml")))
        raise SimulatorError(f"unknown world {name!r}: give a .toml path or one of {known}")
    return candidate


def build_rover(cfg: SimConfig) -> SimRover:
    """The SimRover the config describes (the config's datum and declination replace the world file's)."""
    world: World = load_world(world_path(cfg.world))
    d = world.datum
    world = world.with_datum(
        Datum(
            lat_deg=d.lat_deg if cfg.datum_lat_deg is None else cfg.datum_lat_deg,
            lon_deg=d.lon_deg if cfg.datum_lon_deg is None else cfg.datum_lon_deg,
            alt_m=d.alt_m if cfg.datum_alt_m is None else cfg.datum_alt_m,
            declination_rad=d.declination_rad
            if cfg.magnetic_declination_deg is None
            else math.radians(cfg.magnetic_declination_deg),
        )
    )
    physics = replace(
        PhysicsParams(),
        track_m=cfg.track_m,
        track_multiplier=cfg.true_skid_multiplier,
        left_wheel_diameter_m=cfg.left_wheel_diameter_m,
        right_wheel_diameter_m=cfg.right_wheel_diameter_m,
        start_battery_v=cfg.start_battery_v,
        battery_run_time_s=cfg.battery_run_time_s,
    )
    sensors = SensorParams()
    sensors = replace(
        sensors,
        sonar=replace(sensors.sonar, air_temp_c=cfg.air_temperature_c),
        imu=replace(
            sensors.imu,
            compass_offset_rad=math.radians(cfg.compass_offset_deg),
            compass_drift_rad_per_s=math.radians(cfg.compass_drift_deg_per_min) / 60.0,
        ),
        gps=replace(gps_preset(cfg.gps_preset), rate_hz=cfg.gps_rate_hz),
    )
    wiring = Wiring(left_motor=-1 if cfg.left_motor_reversed else 1, right_motor=-1 if cfg.right_motor_reversed else 1,
                    left_encoder=-1 if cfg.left_encoder_reversed else 1,
                    right_encoder=-1 if cfg.right_encoder_reversed else 1)
    params = RoverParams(physics, sensors, wiring)
    return SimRover(world, params.noiseless() if not cfg.noise else params, seed=cfg.seed)


class Simulator:
    """One simulated rover behind a pty (Arduino) and a local SensorServer WebSocket (phone)."""

    def __init__(
        self,
        cfg: SimConfig,
        *,
        speed: float | None = None,
        host: str = "127.0.0.1",
        phone_port: int = 0,
        link_path: Path | None = None,
        on_truth: Callable[[SimTruth], None] | None = None,
        scenario: Scenario | None = None,
        hil: bool = False,
        clock: Clock = MONOTONIC,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.speed = speed if speed is not None else cfg.speed_factor
        self.on_truth = on_truth
        self.scenario = scenario
        self._harness: HilHarness | None = None
        self.bridge: HilBridge | None = None
        if hil:
            if self.speed != 1.0:
                log.warning("event=sim_hil_speed requested=%g used=1 reason=simavr_runs_in_real_time", self.speed)
                self.speed = 1.0
            try:
                self._harness = start_harness()
            except (HilError, HarnessError, OSError) as exc:
                raise SimulatorError(str(exc)) from exc
            self._pty = PtyPair(-1, -1, self._harness.pty_path)
        else:
            self._pty = open_pty(link_path)
        self._sock = bind_socket(host, phone_port)
        self.serial_path = str(link_path) if link_path is not None and not hil else self._pty.path
        self.phone_url = f"ws://{host}:{self._sock.getsockname()[1]}"
        self.rover: SimRover | None = None
        self.arduino: SimArduino | None = None
        self.phone: SimPhone | None = None
        self.scenario_done = asyncio.Event()
        self._closed = False

    async def run(self) -> None:
        """Build the rover, plug in the Arduino and the phone, and step in real time until cancelled."""
        if self._closed:
            raise SimulatorError("the simulator was closed")
        if self.rover is None:
            self.rover = await asyncio.to_thread(build_rover, self.cfg)
            # In HIL the physics follows simavr's clock, so a lagging simulation cannot desynchronise them.
            harness = self._harness
            follow = harness.sim_time_s if harness is not None else None
            runner = RealTimeRunner(self.rover, speed=self.speed, follow=follow, clock=self.clock)
            if self._harness is not None:
                self.bridge = HilBridge(runner, self._harness)
            else:
                self.arduino = SimArduino(runner)
                self.arduino.open(self._pty)
                if self.cfg.encoder_start_counts:
                    self.arduino.preset_counts(self.cfg.encoder_start_counts)
            self.phone = SimPhone(runner, SimPhoneParams(timing=PhoneTiming(rate_hz=self.cfg.phone_rate_hz)),
                                  sock=self._sock)
            await self.phone.start()
            if self.on_truth is not None:
                runner.add_hook(self._truth_hook(self.rover, self.on_truth, self.clock))
            if self.scenario is not None:
                runner.add_hook(self._scenario_hook(self.rover, self.scenario))
            log.info("event=sim_started serial=%s phone=%s speed=%g", self.serial_path, self.phone_url, self.speed)
            self._runner = runner
        await self._runner.run()

    async def aclose(self) -> None:
        """Unplug both interfaces (GOING_AWAY on the phone's sockets); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self.phone is not None:
            await self.phone.close()
        else:
            self._sock.close()
        if self._harness is not None:
            self._harness.stop()
        elif self.arduino is not None:
            self.arduino.close()
        else:
            close_pty(self._pty)

    @staticmethod
    def _truth_hook(rover: SimRover, sink: Callable[[SimTruth], None],
                    clock: Clock) -> Callable[[float, list[SensorReading]], None]:
        every = max(1, round(rover.params.physics.step_hz / TRUTH_RATE_HZ))

        def hook(t_s: float, _: list[SensorReading]) -> None:
            if rover.physics.steps % every == 0:
                sink(rover.truth().to_message(clock.now()))

        return hook

    def _scenario_hook(self, rover: SimRover, scenario: Scenario) -> Callable[[float, list[SensorReading]], None]:
        # The scenario drives the motors directly with the open-loop feed-forward (no daemon in the loop).
        every = max(1, round(rover.params.physics.step_hz / SCENARIO_CMD_HZ))
        t0 = rover.t_s
        physics = rover.params.physics

        def hook(t_s: float, _: list[SensorReading]) -> None:
            if rover.physics.steps % every:
                return
            if t_s - t0 >= scenario.duration_s:
                rover.set_motors(0.0, 0.0)
                self.scenario_done.set()
                return
            rover.set_motors(*feed_forward(*scenario.request(t_s - t0), physics))

        return hook


def site_declination_deg(cfg: SimConfig) -> float:
    """The simulated site's magnetic declination, deg: the config's, else the world file's."""
    if cfg.magnetic_declination_deg is not None:
        return cfg.magnetic_declination_deg
    return math.degrees(load_world(world_path(cfg.world)).datum.declination_rad)


def start_simulator(host: ServiceHost, bus: Bus, cfg: SimConfig, hil: bool = False,
                    clock: Clock = MONOTONIC) -> Simulator:
    """Add the simulator to a host: its service, `sim/truth` publishing on bus and closing at close_ports.

    hil=True puts the real firmware in simavr between the physics and the serial link (HilBridge).
    """
    from roverd.topics import SIM_TRUTH

    truth = bus.get(SIM_TRUTH)
    sim = Simulator(cfg, on_truth=truth.publish, hil=hil, clock=clock)
    host.add_service("simulator", sim.run, restart=False)
    host.add_hook("close_ports", "simulator", sim.aclose)
    return sim


async def run_standalone(
    cfg: SimConfig,
    scenario_name: str | None = None,
    speed: float | None = None,
    link_path: Path | None = None,
    print_fn: Callable[[str], None] = print,
) -> int:
    """`roverd sim`: run until cancelled (or until the scenario ends); prints the pty path and phone URL."""
    scenario = None
    if scenario_name is not None:
        if scenario_name not in SCENARIOS:
            print_fn(f"unknown scenario {scenario_name!r}; scenarios: {', '.join(SCENARIOS)}")
            return 2
        scenario = SCENARIOS[scenario_name]()
    sim = Simulator(cfg, speed=speed, link_path=link_path, scenario=scenario)
    print_fn(f"serial {sim.serial_path}")
    print_fn(f"phone {sim.phone_url}")
    task = asyncio.create_task(sim.run(), name="simulator")
    done = asyncio.create_task(sim.scenario_done.wait(), name="scenario_done")
    try:
        await asyncio.wait({task, done}, return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            task.result()  # the simulator failed: re-raise why
        if scenario is not None and sim.rover is not None:
            tr = sim.rover.truth()
            print_fn(f"scenario {scenario.name} done: x={tr.x_m:.2f} m y={tr.y_m:.2f} m yaw={tr.yaw_rad:.3f} rad")
        return 0
    finally:
        for t in (task, done):
            t.cancel()
        await asyncio.gather(task, done, return_exceptions=True)
        await sim.aclose()
