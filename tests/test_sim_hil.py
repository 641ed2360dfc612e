"""HIL through the simulator: the real firmware in simavr drives the simulated physics (`roverd run --sim --hil`)."""

from __future__ import annotations

import asyncio
import os
import shutil

import pytest

from roverd import hil
from roverd.config import SimConfig
from roverd.protocol import wire
from roverd.sim.hil_bridge import servo_angle_deg
from roverd.sim.service import Simulator

pytestmark = [pytest.mark.hil]

TIMEOUT_S = 10.0


def test_servo_pulse_to_angle() -> None:
    assert servo_angle_deg(750.0) == 0.0
    assert servo_angle_deg(1500.0) == pytest.approx(90.0)
    assert servo_angle_deg(2250.0) == 180.0
    assert servo_angle_deg(3000.0) == 180.0


@pytest.fixture
def sim() -> Simulator:
    missing = hil.missing_tools()
    if missing or not hil.DEFAULT_ELF.exists() or not hil.DEFAULT_HARNESS.exists():
        message = f"HIL needs {missing or 'make -C firmware all hil'}"
        if os.environ.get("CI") == "true" and shutil.which("avr-gcc"):
            pytest.fail(message)
        pytest.skip(message)
    return Simulator(SimConfig(noise=False), hil=True)


# In HIL the physics follows simavr's clock, read over the harness's pipe synchronously each tick: a slow
# answer from simavr on a busy machine holds the loop (a known cost of `--hil`, a development mode).
@pytest.mark.allow_blocking
async def test_the_firmware_in_simavr_drives_the_simulated_rover(sim: Simulator) -> None:
    task = asyncio.create_task(sim.run(), name="simulator")
    fd = hil.open_pty_raw(sim.serial_path)
    decoder = wire.FrameDecoder(accept=wire.DEVICE_TO_HOST)
    seq = 0
    frames: list[wire.DecodedFrame] = []

    def send(frame: wire.Frame) -> None:
        nonlocal seq
        os.write(fd, wire.encode(frame, seq))
        seq = (seq + 1) & 0xFF

    async def pump(duration_s: float, motor: wire.Motor | None = None) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + duration_s
        while loop.time() < end:
            if motor is not None:
                send(motor)
            try:
                frames.extend(decoder.feed(os.read(fd, 4096)))
            except BlockingIOError:
                pass
            await asyncio.sleep(0.05)

    try:
        async with asyncio.timeout(TIMEOUT_S):
            send(wire.HelloRequest())
            while not any(isinstance(d.frame, wire.Hello) for d in frames):
                await pump(0.1)
            # simavr's clock drives the physics, and on a busy machine it runs slower than the wall clock: drive
            # for 1.5 s and until the wheels have turned ~1.1 m (600 counts) on simavr's time
            await pump(1.5, wire.Motor(600, 600))
            while not any(isinstance(d.frame, wire.Encoders) and d.frame.left_ticks >= 600 for d in frames):
                await pump(0.1, wire.Motor(600, 600))
            try:  # the frames written meanwhile, so the last count and the truth below are of the same moment
                frames.extend(decoder.feed(os.read(fd, 4096)))
            except BlockingIOError:
                pass
        assert sim.rover is not None
        truth = sim.rover.truth()
        # The firmware's 1800 us pulse became a 0.6 command: 0.6 x 1.264 m/s once the lag settled.
        assert truth.v_mps == pytest.approx(0.6 * 1.264, rel=0.03)
        enc = [d.frame for d in frames if isinstance(d.frame, wire.Encoders)]
        # Both generators run at the same rate; their phases and the firmware's reads differ by a few edges.
        # The simulated ground adds per-wheel slip noise, so the two sides differ by a few percent.
        assert enc[-1].left_ticks > 300 and abs(enc[-1].left_ticks - enc[-1].right_ticks) <= 0.05 * enc[-1].left_ticks
        # The firmware counts the edges the bridge generated from the wheel speeds: ~527 counts per metre.
        travelled = abs(truth.x_m - sim.rover.world.start.x_m)
        assert enc[-1].left_ticks / 527.4 == pytest.approx(travelled, abs=0.1)
        sonar = [d.frame for d in frames if isinstance(d.frame, wire.Sonar)]
        assert len(sonar) >= 5 and [s.angle_deg for s in sonar[:3]] == [sonar[0].angle_deg + k for k in range(3)]
    finally:
        os.close(fd)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await sim.aclose()
