"""The `roverd calibrate` arguments, apart from the procedures so that `roverd --help` does not import them."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any


def _lazy(name: str) -> Callable[[argparse.Namespace], int]:
    """The roverd.calibrate command `name`, imported when it runs (it brings the whole daemon); a CalibrationError
    is one line on stderr and exit code 1."""

    def run(args: argparse.Namespace) -> int:
        from roverd import calibrate

        command: Callable[[argparse.Namespace], int] = getattr(calibrate, name)
        try:
            return command(args)
        except calibrate.CalibrationError as exc:  # the daemon has stopped the motors by now
            print(f"calibrate {args.calibrate_command}: {exc}", file=sys.stderr)
            return 1

    return run


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML config (default: built-in defaults, simulator)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="calibrate the built-in simulator")
    src.add_argument("--serial", metavar="DEVICE", help="the Arduino's serial device (stop `roverd run` first)")
    p.add_argument("--phone", metavar="URL", action="append", default=[], help="phone stream (repeatable)")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])


def add_calibrate_parser(sub: Any) -> None:
    """Add `calibrate motors|ticks|track|pid` to the roverd subparsers."""
    cal = sub.add_parser("calibrate", help="check the motor and encoder wiring; calibrate ticks per metre, the skid "
                         "multiplier or the wheel PID",
                         description="Run the daemon with one calibration procedure and print a config snippet.")
    cal_sub = cal.add_subparsers(dest="calibrate_command", required=True, metavar="WHAT")

    m = cal_sub.add_parser("motors", help="first power-on: spin each side briefly, wheels off the ground: motor "
                           "direction and encoder sign, and the arduino.invert_* fix")
    _common(m)
    m.add_argument("--duty", type=float, default=0.25, help="motor command, a fraction of full speed (default 0.25, "
                   "at most 0.5)")
    m.add_argument("--spin-s", type=float, default=1.5, help="how long each side spins (default 1.5, at most 3)")
    m.add_argument("--yes", action="store_true", help="the wheels are off the ground: do not ask")
    m.set_defaults(func=_lazy("cmd_motors"))

    t = cal_sub.add_parser("ticks", help="drive straight a measured distance: ticks per metre per wheel")
    _common(t)
    t.add_argument("--distance-m", type=float, default=10.0, help="how far to drive (default 10)")
    t.add_argument("--speed-mps", type=float, default=0.4, help="driving speed (default 0.4)")
    how = t.add_mutually_exclusive_group()
    how.add_argument("--measured-m", type=float, help="the measured straight-line distance (else asked on stdin, "
                     "or with --sim the simulator's truth)")
    how.add_argument("--gps", action="store_true", help="measure the distance with GPS fixes averaged at both ends")
    t.add_argument("--gps-average-s", type=float, default=30.0, help="GPS averaging at each end (default 30)")
    t.set_defaults(func=_lazy("cmd_ticks"))

    k = cal_sub.add_parser("track", help="spin in place: the skid multiplier from the phone's yaw")
    _common(k)
    k.add_argument("--turns", type=float, default=3.0, help="turns to spin (default 3)")
    k.add_argument("--rate-rps", type=float, default=1.0, help="commanded turn rate (default 1.0 rad/s)")
    k.set_defaults(func=_lazy("cmd_track"))

    p = cal_sub.add_parser("pid", help="relay auto-tune of the wheel-speed loops (drives ~8 m)")
    _common(p)
    p.add_argument("--wheel", choices=["both", "left", "right"], default="both")
    p.add_argument("--no-verify", action="store_true", help="skip the verification step")
    p.set_defaults(func=_lazy("cmd_pid"))
