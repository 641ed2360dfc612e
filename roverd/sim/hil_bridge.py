"""HIL: the real firmware in simavr between the simulated physics and the serial link (`roverd run --sim --hil`).

The harness (roverd.hil, firmware/sim/hil.c) runs the firmware ELF at 16 MHz with its UART on a pty, which
the daemon opens as it would /dev/arduino. Every `period_s` of simulated time this bridge reads the motor and
servo pulses the firmware generates, feeds the motor commands to the SimRover, sets the encoder edge rates
from the rover's wheel speeds, and arms the PING))) answer for the servo's current angle. Both clocks follow
the wall clock (the harness paces simavr, RealTimeRunner the physics), so HIL runs at speed 1 only.
"""

from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path

from roverd import hil
from roverd.protocol import wire
from roverd.sim.realtime import RealTimeRunner
from roverd.sim.sensors import SensorReading

log = logging.getLogger(__name__)

SERVO_MIN_US = 750.0  # 0 deg (right)
SERVO_MAX_US = 2250.0  # 180 deg (left)


class HilError(RuntimeError):
    """The HIL harness cannot run here."""


def unavailable() -> str | None:
    """Why the harness cannot start here (a missing tool, an unbuilt firmware), in one line; None if it can."""
    missing = hil.missing_tools()
    if missing:
        return f"--hil needs {', '.join(missing)} (installed by `make test` when run as root)"
    if not hil.DEFAULT_ELF.exists() or not hil.DEFAULT_HARNESS.exists():
        where = hil.FIRMWARE_DIR
        with contextlib.suppress(ValueError):
            where = where.relative_to(Path.cwd())  # `make -C firmware` from the checkout, as the docs say
        return f"--hil needs the firmware and its simavr harness built: run `make -C {where} all hil`"
    return None


def start_harness() -> hil.HilHarness:
    """Start the harness on the built firmware (realtime); raises HilError saying what is missing."""
    if problem := unavailable():
        raise HilError(problem)
    return hil.HilHarness(realtime=True)


def servo_angle_deg(pulse_us: float) -> float:
    """Pan servo angle (deg, 0 = right) from its pulse width (750..2250 us, linear)."""
    return min(180.0, max(0.0, (pulse_us - SERVO_MIN_US) / (SERVO_MAX_US - SERVO_MIN_US) * 180.0))


class HilBridge:
    """Couples a running HilHarness and a SimRover through a RealTimeRunner step hook."""

    def __init__(self, runner: RealTimeRunner, harness: hil.HilHarness, period_s: float = 0.01) -> None:
        self.runner = runner
        self.rover = runner.rover
        self.harness = harness
        self.path = harness.pty_path
        # The firmware does the sweep and the encoder reports; the rover only supplies physics and geometry.
        self.rover.sonar_enabled = False
        self.rover.encoder_enabled = False
        self._every = max(1, round(period_s / self.rover.dt_s))
        self._edges = (math.nan, math.nan)
        self._echo_us = -1
        self.last_pulses: hil.Pulses | None = None
        self._remove_hook = runner.add_hook(self._on_step)
        self._k = self.rover.params.sensors.encoders.counts_per_rev / math.tau  # edges per wheel radian
        harness.go()

    def close(self) -> None:
        """Stop the harness (the pty disappears, like a pulled cable); safe to call twice."""
        self._remove_hook()
        self.harness.stop()

    def _on_step(self, t_s: float, _: list[SensorReading]) -> None:
        if self.rover.physics.steps % self._every:
            return
        try:
            self._sync()
        except hil.HarnessError:
            log.exception("event=hil_harness_failed")
            self.rover.set_motors(0.0, 0.0)
            self._remove_hook()

    def _sync(self) -> None:
        h, rover = self.harness, self.rover
        p = h.pulses()
        self.last_pulses = p
        # No pulse yet (0 us) is neutral, like the Sabertooth before its first valid pulse.
        left = wire.pulse_us_to_permille(p.left_us) if p.left_us > 0 else 0
        right = wire.pulse_us_to_permille(p.right_us) if p.right_us > 0 else 0
        rover.set_motors(left / 1000.0, right / 1000.0)
        ph = rover.physics
        # A CHANGE edges per second: the encoder counts 200 per revolution.
        edges = (round(ph.wheel_l_rps * self._k, 1), round(ph.wheel_r_rps * self._k, 1))
        if edges != self._edges:
            h.set_edges(*edges)
            self._edges = edges
        if p.servo_us > 0:
            echo_us, _ = rover.sonar.echo_at(rover.world, ph.x_m, ph.y_m, ph.yaw_rad, servo_angle_deg(p.servo_us))
            if echo_us != self._echo_us:
                h.set_echo(echo_us)
                self._echo_us = echo_us
