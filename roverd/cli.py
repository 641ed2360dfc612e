"""The `roverd` command line (contract in DESIGN.md): run, sim, config, replay, calibrate, doctor, token."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from roverd import __version__
from roverd.calibrate_cli import add_calibrate_parser
from roverd.doctor_cli import add_doctor_parser

if TYPE_CHECKING:
    from roverd import config as config_mod

# `roverd --help` and `config check` import no more than they use: logging (roverd.logs), pathlib and the
# commands' own modules are imported by the commands that need them.
EXIT_CONFIG = 2


def _overrides_from_run_args(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if args.host is not None:
        out["api.host"] = args.host
    if args.port is not None:
        out["api.port"] = args.port
    if args.serial is not None:
        out["arduino.port"] = args.serial
    if args.phone:
        out["phone.urls"] = list(args.phone)
    if args.log_level is not None:
        out["log.level"] = args.log_level
    return out


def _load_or_exit(path: str | None, overrides: dict[str, Any] | None = None) -> config_mod.Config:
    from roverd import config as config_mod  # pydantic's model build: only for commands that read a config

    try:
        return config_mod.load(path, overrides=overrides)
    except config_mod.ConfigError as err:
        for line in err.lines:
            print(f"config error: {line}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from None


def _record_exists(command: str, path: str | None, rotates: bool) -> bool:
    """True (after saying so) when --record names an existing file: recordings are never overwritten."""
    from pathlib import Path

    from roverd.record.writer import numbered_path

    first = None if path is None else (numbered_path(Path(path), 0) if rotates else Path(path))
    if first is None or not (first.exists() or first.is_symlink()):
        return False
    print(f"roverd {command}: --record {first} exists (recordings are never overwritten): choose another name",
          file=sys.stderr)
    return True


def cmd_run(args: argparse.Namespace) -> int:
    """roverd run: the daemon (simulator unless --serial or a config file says otherwise)."""
    import asyncio

    from roverd import logs
    from roverd.app import Daemon
    from roverd.host import RunOptions

    cfg = _load_or_exit(args.config, _overrides_from_run_args(args))
    logs.setup(cfg.log.level)
    if args.sim and args.serial:
        print("roverd run: --sim and --serial exclude each other", file=sys.stderr)
        return EXIT_CONFIG
    if _record_exists("run", args.record, cfg.record.rotate_mb is not None or cfg.record.rotate_s is not None):
        return EXIT_CONFIG
    if args.hil:
        from roverd.sim.hil_bridge import unavailable

        if problem := unavailable():
            print(f"roverd run: {problem}", file=sys.stderr)
            return EXIT_CONFIG
    # DESIGN.md: with no config file and no --serial, `roverd run` drives the built-in simulator.
    sim = args.sim or (args.config is None and args.serial is None)
    options = RunOptions(
        sim=sim,
        serial=None if sim else (args.serial or cfg.arduino.port),
        phone_urls=tuple(cfg.phone.urls),
        record=args.record,
        hil=args.hil,
    )
    daemon = Daemon(cfg, options)
    return asyncio.run(daemon.run())


def cmd_config_check(args: argparse.Namespace) -> int:
    """roverd config check FILE: validate, print ok or one line per error (exit 2)."""
    _load_or_exit(args.file)
    print(f"{args.file}: ok")
    return 0


def cmd_config_show(args: argparse.Namespace) -> int:
    """roverd config show [FILE]: the effective configuration as TOML."""
    cfg = _load_or_exit(args.file)
    from roverd import config as config_mod

    sys.stdout.write(config_mod.to_toml(cfg))
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    """roverd sim: the simulator as its own process (prints the pty path and the phone URL)."""
    import asyncio

    from roverd import logs
    from roverd.sim.service import run_standalone

    cfg = _load_or_exit(args.config)
    level = cfg.log.level if args.log_level is None else args.log_level
    logs.setup(level)
    if args.record:
        from roverd.progress import shown_at
        from roverd.sim.headless import record_scenario

        if _record_exists("sim", args.record, rotates=False):
            return EXIT_CONFIG

        return record_scenario(cfg, args.scenario or "field_loop", args.record, speed=args.speed,
                               show_progress=shown_at(level))
    try:
        return asyncio.run(run_standalone(cfg.sim, args.scenario, args.speed, print_fn=lambda s: print(s, flush=True)))
    except KeyboardInterrupt:
        return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """roverd replay LOG: a recording or a ROS bag through every fusion configuration."""
    from roverd import logs, replay

    cfg = _load_or_exit(args.config)
    # The fusion nodes' info lines would bury the table: replay logs warnings and up unless asked.
    logs.setup(args.log_level or "warning")
    return replay.main(args, cfg)


def cmd_token(args: argparse.Namespace) -> int:
    """roverd token [--rotate]: print the API token the daemon uses (or replace the persisted one)."""
    from roverd import apitoken

    return apitoken.cmd_token(_load_or_exit(args.config), args.rotate, config_path=args.config)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    p = argparse.ArgumentParser(
        prog="roverd",
        description="roverd: the rover daemon (Arduino link, phone sensors, odometry, fusion, browser joystick).",
    )
    p.add_argument("--version", action="version", version=f"roverd {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run the daemon", description="Run the daemon. With no --config and no "
                         "--serial it drives the built-in simulator.")
    run.add_argument("--config", metavar="FILE", help="TOML config (default: built-in defaults)")
    src = run.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="drive the built-in simulator")
    src.add_argument("--serial", metavar="DEVICE", help="the Arduino's serial device (e.g. /dev/arduino)")
    run.add_argument("--hil", action="store_true", help="with --sim: run the real firmware in simavr")
    run.add_argument("--phone", metavar="URL", action="append", default=[],
                     help="phone stream: ws://HOST:PORT, sensagram+udp://[HOST]:PORT, nmea+udp://[HOST]:PORT "
                          "(listens on HOST, default 127.0.0.1; 0.0.0.0 = every interface; ?from=ADDR[,CIDR] "
                          "accepts only those senders), nmea+tcp://HOST:PORT (repeatable)")
    run.add_argument("--host", help="HTTP bind address (default 127.0.0.1)")
    run.add_argument("--port", type=int, help="HTTP port (default 8080; 0 picks a free one)")
    run.add_argument("--record", metavar="FILE.mcap", help="record every topic to an MCAP file")
    run.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    run.set_defaults(func=cmd_run)

    cfg = sub.add_parser("config", help="check or show a configuration")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = cfg_sub.add_parser("check", help="validate a config file (exit 2 on errors)")
    check.add_argument("file", metavar="FILE")
    check.set_defaults(func=cmd_config_check)
    show = cfg_sub.add_parser("show", help="print the effective config as TOML")
    show.add_argument("file", metavar="FILE", nargs="?")
    show.set_defaults(func=cmd_config_show)

    sim = sub.add_parser("sim", help="run the simulator as its own process",
                         description="Run the simulated rover: its Arduino on a pseudo-terminal and its phone as a "
                         "SensorServer WebSocket (both printed), for `roverd run --serial PTY --phone URL`. "
                         "With --scenario it drives a scripted route; with --record it runs the scenario "
                         "headless through the daemon's drive, odometry and fusion in virtual time and records "
                         "it to MCAP.")
    sim.add_argument("--config", metavar="FILE", help="TOML config ([sim] section)")
    sim.add_argument("--scenario", metavar="NAME", help="field_loop (the thesis's 5.5 min loop), straight_20m, spin")
    sim.add_argument("--speed", metavar="FACTOR", type=float, help="simulated seconds per wall second")
    sim.add_argument("--record", metavar="FILE.mcap", help="run the scenario headless and record it")
    sim.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    sim.set_defaults(func=cmd_sim)

    rep = sub.add_parser("replay", help="replay a recording or ROS bag through the fusion configurations",
                         description="Feed a roverd MCAP recording (or a ROS1/ROS2 bag) through the odometry and "
                         "every named fusion configuration in virtual time and print a table like the thesis's "
                         "Table 6.1 (loop-closure error, filter sigma, true error when the log has sim/truth).")
    rep.add_argument("log", metavar="LOG", help="a .mcap written by roverd, or a ROS bag (.bag, ROS2 folder)")
    rep.add_argument("--config", metavar="FILE", help="TOML config (fusion configurations, bag topic map)")
    rep.add_argument("--fusion", metavar="NAME", action="append", default=[],
                     help="only this configuration (repeatable; default: all)")
    rep.add_argument("--json", metavar="OUT.json", help="write the results as JSON")
    rep.add_argument("--gpx", metavar="OUT.gpx", help="write one GPX track per configuration")
    rep.add_argument("--geojson", metavar="OUT.geojson", help="write the tracks as GeoJSON")
    rep.add_argument("--plot", metavar="OUT.png", help="plot paths, fixes, covariance ellipses and errors")
    rep.add_argument("--log-level", choices=["debug", "info", "warning", "error"],
                     help="log lines from this level up (default warning); warning and up also hide the progress")
    rep.set_defaults(func=cmd_replay)

    tok = sub.add_parser("token", help="print the API token (the page link's #token=...)",
                         description="Print the API token: api.token or ROVERD_TOKEN when set, else the one "
                         "in roverd.env beside the --config file (the installed service's), else the one kept "
                         "across restarts in api.token_file (default: the state directory, "
                         "~/.local/state/roverd/token or /var/lib/roverd/token under systemd), made on first use.")
    tok.add_argument("--config", metavar="FILE", help="TOML config (api.token, api.token_file)")
    tok.add_argument("--rotate", action="store_true",
                     help="replace the kept token with a new one (old page links stop working after a restart)")
    tok.set_defaults(func=cmd_token)

    add_calibrate_parser(sub)
    add_doctor_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `roverd` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
