"""arduino.invert_*: with the fix `calibrate motors` prints, a miswired rover drives and counts like a right one.

The inversions live in the Arduino link's conversion (`links.arduino_conversion`, which the headless engine
feeds too), so the drive node's PID and the odometry see forward as positive; these drives close the loop
through both.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from roverd import config as config_mod
from roverd.bus import Bus
from roverd.config import Config
from roverd.links.arduino_conversion import int32
from roverd.sim.headless import run_headless
from roverd.sim.scenarios import straight_line
from roverd.topics import ODOM_WHEEL

MISWIRED = {"sim.left_motor_reversed": True, "sim.right_encoder_reversed": True}
FIX = {"arduino.invert_left_motor": True, "arduino.invert_right_encoder": True}


def _drive(overrides: dict[str, Any]) -> tuple[tuple[float, float, float], tuple[float, float, float], Any]:
    cfg: Config = config_mod.load(None, overrides={"sim.noise": False, **overrides})
    last: dict[str, Any] = {}

    def watch(bus: Bus) -> None:
        bus.get(ODOM_WHEEL).listen("test", lambda m: last.__setitem__("odom", m))

    run = run_headless(cfg, straight_line(length_m=4.0, speed_mps=0.5), watch=watch)
    return run.truth_start, run.truth_end, last["odom"]


@pytest.mark.parametrize("overrides", [{}, {**MISWIRED, **FIX}], ids=["wired-right", "miswired-with-the-fix"])
def test_a_straight_drive_goes_straight_and_odometry_follows(overrides: dict[str, Any]) -> None:
    start, end, odom = _drive(overrides)
    dx, dy = end[0] - start[0], end[1] - start[1]
    along = dx * math.cos(start[2]) + dy * math.sin(start[2])
    assert 3.7 <= along <= 4.3  # 4 m asked
    assert abs(math.remainder(end[2] - start[2], math.tau)) < math.radians(5)
    # Uncalibrated odometry: the simulated wheels roll 1.9 % and 1.0 % farther per count than nominal, so it
    # reads about 1.5 % short and, from that 0.9 % difference on its 0.38 m effective track, turns ~0.1 rad.
    assert odom.x_m == pytest.approx(along, rel=0.04)
    assert abs(odom.yaw_rad) < 0.2


def test_the_same_miswired_rover_without_the_fix_does_not() -> None:
    start, end, odom = _drive(MISWIRED)
    dx, dy = end[0] - start[0], end[1] - start[1]
    along = dx * math.cos(start[2]) + dy * math.sin(start[2])
    turned = abs(math.remainder(end[2] - start[2], math.tau))
    assert not (3.7 <= along <= 4.3 and turned < math.radians(5))
    assert not (odom.x_m == pytest.approx(along, rel=0.04) and abs(odom.yaw_rad) < 0.2)


def test_an_inverted_count_wraps_like_the_firmwares_int32() -> None:
    int32_min = -(2**31)
    assert int32(-int32_min) == int32_min  # -INT32_MIN wraps to itself, as in C
    assert int32(-(2**31 - 1)) == -(2**31 - 1)
    assert int32(-5) == -5
