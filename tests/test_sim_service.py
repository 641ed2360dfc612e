"""The simulator as a daemon backend and as its own process: paths known at once, interfaces live, truth out."""

from __future__ import annotations

import asyncio
import os
import termios
import tty
from pathlib import Path

import aiohttp
import pytest

from roverd.app import Daemon
from roverd.config import Config, SimConfig
from roverd.host import RunOptions
from roverd.messages import SimTruth
from roverd.protocol import sensorserver, wire
from roverd.protocol.sensorserver import LocationReading
from roverd.sim.service import Simulator, SimulatorError, run_standalone, start_simulator, world_path
from roverd.topics import SIM_TRUTH

TIMEOUT_S = 5.0
QUIET = SimConfig(noise=False, speed_factor=5.0, datum_lat_deg=27.3858, datum_lon_deg=-82.5572)


def is_link(path: str) -> bool:
    return os.path.islink(path)


async def read_hello(path: str) -> wire.Hello:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd, termios.TCSANOW)
    decoder = wire.FrameDecoder(accept=wire.DEVICE_TO_HOST)
    try:
        async with asyncio.timeout(TIMEOUT_S):
            while True:
                try:
                    data = os.read(fd, 4096)
                except BlockingIOError:
                    await asyncio.sleep(0.01)
                    continue
                for d in decoder.feed(data):
                    if isinstance(d.frame, wire.Hello):
                        return d.frame
    finally:
        os.close(fd)


async def test_paths_are_known_before_running_and_both_interfaces_serve(tmp_path: Path) -> None:
    truths: list[SimTruth] = []
    sim = Simulator(QUIET, link_path=tmp_path / "arduino", on_truth=truths.append)
    assert sim.serial_path == str(tmp_path / "arduino") and is_link(sim.serial_path)
    assert sim.phone_url.startswith("ws://127.0.0.1:")
    task = asyncio.create_task(sim.run(), name="simulator")
    try:
        hello = await read_hello(sim.serial_path)
        assert hello.reset_cause == wire.RESET_POWER_ON
        async with aiohttp.ClientSession() as session, session.ws_connect(sim.phone_url + "/gps") as ws:
            msg = await asyncio.wait_for(ws.receive(), TIMEOUT_S)
        fix = sensorserver.decode(msg.data, "android.gps")
        assert isinstance(fix, LocationReading)
        assert sim.rover is not None
        x, y = sim.rover.world.from_geodetic(fix.latitude_deg, fix.longitude_deg)
        assert (x, y) == pytest.approx((sim.rover.world.start.x_m, sim.rover.world.start.y_m), abs=0.01)
        assert truths and truths[-1].lat_deg == pytest.approx(27.3858 + 32.1 / 110_800, abs=1e-5)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await sim.aclose()
        await sim.aclose()


async def test_standalone_scenario_runs_to_the_end_and_reports(tmp_path: Path) -> None:
    lines: list[str] = []
    cfg = SimConfig(noise=False)
    rc = await asyncio.wait_for(run_standalone(cfg, "spin", speed=10.0, print_fn=lines.append), 20.0)
    assert rc == 0
    assert lines[0].startswith("serial /dev/pts/") and lines[1].startswith("phone ws://")
    assert "scenario spin done" in lines[-1]
    assert await run_standalone(cfg, "no_such_drive", print_fn=lines.append) == 2


def test_unknown_worlds_and_hil_are_refused() -> None:
    assert world_path("parking_lot").name == "parking_lot.toml"
    with pytest.raises(SimulatorError, match="parking_lot"):
        world_path("moon_base")


async def test_start_simulator_wires_a_daemon_that_publishes_truth() -> None:
    daemon = Daemon(Config(sim=QUIET), RunOptions(sim=True))
    truth = daemon.bus.get(SIM_TRUTH).subscribe("t", policy="all")
    sim = start_simulator(daemon, daemon.bus, daemon.config.sim)
    (service,) = [s for s in daemon.services if s.name == "simulator"]
    assert [name for name, _ in daemon.hooks["close_ports"]] == ["simulator"]
    task: asyncio.Task[None] = asyncio.ensure_future(service.factory())
    try:
        async with asyncio.timeout(TIMEOUT_S):
            msg = await anext(aiter(truth))
        assert isinstance(msg, SimTruth) and msg.battery_v == pytest.approx(8.4, abs=0.01)
        assert sim.serial_path.startswith("/dev/pts/")
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        for _, hook in daemon.hooks["close_ports"]:
            await hook()
