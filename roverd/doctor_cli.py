"""The `roverd doctor` arguments, apart from the checks so that `roverd --help` and `config check` do not import
them (asyncio, subprocess and the wire protocol: ~70 ms)."""

from __future__ import annotations

import argparse
from typing import Any

DEFAULT_CONFIG = "/etc/roverd/roverd.toml"  # doctor.DEFAULT_CONFIG (tests/test_doctor.py holds them equal)


def _run(args: argparse.Namespace) -> int:
    """roverd doctor, imported when it runs."""
    from roverd import doctor

    return doctor.cmd_doctor(args)


def add_doctor_parser(sub: Any) -> None:
    """Register `roverd doctor [--config FILE] [--json]` on the CLI's subparsers."""
    p = sub.add_parser(
        "doctor",
        help="check the serial device, permissions, firmware, phone, ports, config and service; list the "
        "phones and daemons mDNS finds",
        description="Check everything roverd needs on this machine; every failure comes with the command that "
        "fixes it. Exit code 0 when all checks pass, 1 otherwise. Opening the Arduino's port resets the board, "
        "so with roverd.service running the firmware is checked through the service instead.",
    )
    p.add_argument("--config", metavar="FILE",
                   help=f"the config to check (default: {DEFAULT_CONFIG} if it exists, else the built-in defaults)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_run)
