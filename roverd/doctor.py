"""`roverd doctor`: check the machine roverd runs on and, for every failure, print the command that fixes it.

Every check is a function of its inputs (paths, ids, a command runner, a serial port), so the tests fake a
/dev without the link, a device the user may not open, a pty with the wrong firmware behind it or a port in
use, all without root. `Machine` holds those inputs; its defaults are this computer.

Opening the Arduino's port resets the board (DTR), so the firmware is never probed under a running service:
the service's own /api/health answers for it instead.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import grp
import json
import os
import pwd
import shutil
import socket
import stat
import subprocess
import sys
import time
from binascii import crc_hqx
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from roverd.protocol import wire
from roverd.protocol.cobs import CobsDecodeError, cobs_decode

if TYPE_CHECKING:
    from roverd.config import Config, PhoneConfig
    from roverd.mdns import Discovery

DEFAULT_CONFIG = Path("/etc/roverd/roverd.toml")  # doctor_cli's help names it too
UDEV_RULE = "99-roverd.rules"
UDEV_FIX = "sudo cp etc/99-roverd.rules /etc/udev/rules.d/ && sudo udevadm control --reload && sudo udevadm trigger"
PROBE_TIMEOUT_S = 2.0  # the Uno's bootloader waits about 1 s after the reset that opening the port causes
CONNECT_TIMEOUT_S = 2.0
HELLO_REQUEST_PERIOD_S = 0.25
SERIAL_PREFIXES = ("ttyACM", "ttyUSB")
SERVICE = "roverd.service"

Runner = Callable[[Sequence[str]], tuple[int, str]]
HealthFetcher = Callable[[str, int, float], "dict[str, Any] | None"]


class Status(StrEnum):
    """The outcome of one check; only FAIL makes the exit code non-zero."""

    OK = "ok"
    FAIL = "FAIL"
    SKIP = "skip"


@dataclass(frozen=True)
class Check:
    """One check's result: a name, what was found, and for a failure the command(s) that fix it."""

    name: str
    status: Status
    detail: str
    fix: str | None = None

    @property
    def failed(self) -> bool:
        """True when this check failed."""
        return self.status is Status.FAIL


def format_check(check: Check) -> str:
    """`ok    name: detail`, or `FAIL  name: detail` followed by indented `fix:` lines."""
    head, *rest = check.detail.splitlines() or [""]
    lines = [f"{check.status.value:<6}{check.name}: {head}"] + [f"      {line}" for line in rest]
    if check.fix:
        for i, line in enumerate(check.fix.splitlines()):
            lines.append(("      fix: " if i == 0 else "           ") + line)
    return "\n".join(lines)


# --- config -----------------------------------------------------------------------------------------------


def check_config(path: Path | None, env: Mapping[str, str]) -> tuple[Check, Config]:
    """Load and validate the config; on errors the defaults are returned so the other checks still run."""
    from roverd import config as config_mod  # pydantic: not for `roverd --help`

    name = "config"
    if path is None:
        detail = f"no config file ({DEFAULT_CONFIG} does not exist): checking the built-in defaults"
        return Check(name, Status.OK, detail), config_mod.load(None, env=dict(env))
    try:
        cfg = config_mod.load(path, env=dict(env))
    except config_mod.ConfigError as err:
        detail = f"{path}: {len(err.lines)} error(s)\n" + "\n".join(err.lines)
        fix = f"edit {path} (each line above names the key and what is allowed), then: roverd config check {path}"
        return Check(name, Status.FAIL, detail, fix), config_mod.Config()
    return Check(name, Status.OK, f"{path}: valid"), cfg


# --- service ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ServiceState:
    """What systemd says about roverd.service (known=False: no systemd to ask)."""

    known: bool = False
    loaded: bool = False
    active: str = ""
    sub: str = ""
    restarts: int = 0
    result: str = ""

    @property
    def running(self) -> bool:
        """The service is up and holds the serial port."""
        return self.active in ("active", "reloading", "deactivating")


def _run(argv: Sequence[str]) -> tuple[int, str]:
    try:
        done = subprocess.run(list(argv), capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return 127, str(exc)
    return done.returncode, done.stdout + done.stderr


def service_state(systemctl: str | None, run: Runner) -> ServiceState:
    """Ask systemd for roverd.service's load and active state."""
    if systemctl is None:
        return ServiceState()
    props = "LoadState,ActiveState,SubState,NRestarts,Result"
    rc, out = run([systemctl, "show", SERVICE, f"--property={props}"])
    values = dict(line.split("=", 1) for line in out.splitlines() if "=" in line)
    if rc != 0 or "ActiveState" not in values:
        return ServiceState()
    restarts = values.get("NRestarts", "0")
    return ServiceState(
        known=True,
        loaded=values.get("LoadState") == "loaded",
        active=values.get("ActiveState", ""),
        sub=values.get("SubState", ""),
        restarts=int(restarts) if restarts.isdigit() else 0,
        result=values.get("Result", ""),
    )


def check_service(state: ServiceState, port: str) -> Check:
    """Report roverd.service's state; failed or crash-looping is a failure, stopped is not."""
    name = "service"
    logs = "journalctl -u roverd -b -n 50 --no-pager   # the reason is in the last lines"
    if not state.known:
        return Check(name, Status.SKIP, "systemd is not running here (or systemctl is missing)")
    if not state.loaded:
        return Check(name, Status.OK, f"{SERVICE} is not installed (sudo make install installs it)")
    if state.running:
        return Check(name, Status.OK, f"{SERVICE} is {state.active} ({state.sub}); it holds {port}, so the "
                     "firmware check asks it rather than opening the port")
    if state.active == "failed":
        detail = f"{SERVICE} failed (result: {state.result}, {state.restarts} restarts)"
        return Check(name, Status.FAIL, detail, f"{logs}\nsudo systemctl restart roverd")
    if state.active == "activating" and state.sub == "auto-restart":
        detail = f"{SERVICE} keeps crashing and restarting ({state.restarts} restarts)"
        return Check(name, Status.FAIL, detail, logs)
    return Check(name, Status.OK, f"{SERVICE} is {state.active}: start it with sudo systemctl enable --now roverd")


# --- the serial device ------------------------------------------------------------------------------------


def usb_ids(tty_name: str, sys_class_tty: Path) -> str | None:
    """`vvvv:pppp` USB vendor and product of a tty from sysfs, or None when it is not a USB device."""
    node = (sys_class_tty / tty_name / "device").resolve()
    for _ in range(5):  # ttyACM: the interface's parent has the ids; ttyUSB: one level further up
        vendor, product = node / "idVendor", node / "idProduct"
        if vendor.is_file() and product.is_file():
            return f"{vendor.read_text().strip()}:{product.read_text().strip()}"
        node = node.parent
    return None


def serial_candidates(dev_dir: Path) -> list[Path]:
    """The USB serial devices present: /dev/ttyACM* and /dev/ttyUSB*."""
    return sorted(p for prefix in SERIAL_PREFIXES for p in dev_dir.glob(f"{prefix}*"))


def _rule_installed(rules_dirs: Sequence[Path]) -> Path | None:
    for d in rules_dirs:
        if (d / UDEV_RULE).is_file():
            return d / UDEV_RULE
    return None


def check_serial_device(port: str, dev_dir: Path, sys_class_tty: Path, rules_dirs: Sequence[Path]) -> Check:
    """The configured device exists and is a character device; if not, why (udev rule, unplugged)."""
    name = "serial device"
    p = Path(port)
    if p.exists():
        st = p.stat()
        shown = f"{port} -> {p.resolve()}" if p.is_symlink() else port
        if not stat.S_ISCHR(st.st_mode):
            return Check(name, Status.FAIL, f"{shown} is not a character device",
                         "set arduino.port to the Arduino's device (ls -l /dev/serial/by-id/ lists them)")
        return Check(name, Status.OK, shown)
    if p.is_symlink():
        return Check(name, Status.FAIL, f"{port} -> {os.readlink(p)}, which does not exist (unplugged?)",
                     "plug the Arduino back in; if the link stays stale: sudo udevadm trigger")
    found = serial_candidates(dev_dir)
    if not found:
        return Check(name, Status.FAIL, f"{port} does not exist and no USB serial device is present",
                     "plug the Arduino in (a charge-only USB cable shows nothing); sudo dmesg | tail shows "
                     "what the kernel saw")
    described = ", ".join(f"{c} ({usb_ids(c.name, sys_class_tty) or 'not USB'})" for c in found)
    rule = _rule_installed(rules_dirs)
    if rule is None:
        return Check(name, Status.FAIL, f"{port} is missing but {described} exists: the udev rule that "
                     f"creates {port} is not installed", UDEV_FIX)
    first = found[0]
    ids = usb_ids(first.name, sys_class_tty) or "vvvv:pppp"
    vendor, _, product = ids.partition(":")
    fix = (f'add a line for this board to {rule}: SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{vendor}", '
           f'ATTRS{{idProduct}}=="{product}", SYMLINK+="arduino", GROUP="dialout", MODE="0660", TAG+="systemd"\n'
           f"then: sudo udevadm control --reload && sudo udevadm trigger\n"
           f'or set arduino.port = "{first}" in the config (the number may change on replug)')
    return Check(name, Status.FAIL, f"{port} is missing; {described} is not matched by {rule}", fix)


def _is_tty_path(path: Path) -> bool:
    return path.name.startswith("tty") or path.parent.name == "pts"


def check_udev_link(port: str, rules_dirs: Sequence[Path]) -> Check:
    """ok only for a symlink (udev's /dev/arduino) to a tty character device; a file in its place fails."""
    name = "udev link"
    p = Path(port)
    if not p.is_symlink():
        if not p.exists():
            return Check(name, Status.SKIP, f"{port} does not exist (see serial device)")
        if not stat.S_ISCHR(p.stat().st_mode):
            # Typically a program wrote to /dev/arduino while no board was plugged in and made a plain file,
            # which then stops udev from creating the link.
            kind = "a directory" if p.is_dir() else "a plain file"
            fix = (f"sudo rm {port} && sudo udevadm trigger   # udev then makes the link (etc/99-roverd.rules)"
                   if p.parent == Path("/dev") else "set arduino.port to the Arduino's device (ls /dev/serial/by-id/)")
            return Check(name, Status.FAIL, f"{port} is {kind}, not a link to a tty device", fix)
        if _is_tty_path(p):
            return Check(name, Status.SKIP, f"{port} is a kernel name, not a udev link: it may become another "
                         "number after a replug; /dev/arduino (etc/99-roverd.rules) does not")
        return Check(name, Status.SKIP, f"{port} is a device, not a link")
    target = p.resolve()
    rule = _rule_installed(rules_dirs)
    by = f" (rule {rule})" if rule else ""
    if target.exists() and stat.S_ISCHR(target.stat().st_mode) and _is_tty_path(target):
        return Check(name, Status.OK, f"{port} -> {target}{by}")
    return Check(name, Status.FAIL, f"{port} -> {target}, which is not a tty device",
                 f"sudo rm {port} && sudo udevadm trigger   # a stale or hand-made link; the rule recreates it")


# --- permissions ------------------------------------------------------------------------------------------


def mode_allows_rw(st: os.stat_result, uid: int, gids: frozenset[int]) -> bool:
    """Whether a user with this uid and these groups may read and write the file, from its mode bits."""
    if uid == 0:
        return True
    if st.st_uid == uid:
        need = stat.S_IRUSR | stat.S_IWUSR
    elif st.st_gid in gids:
        need = stat.S_IRGRP | stat.S_IWGRP
    else:
        need = stat.S_IROTH | stat.S_IWOTH
    return st.st_mode & need == need


def _group_name(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _user_name(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def check_permissions(port: str, uid: int, gids: frozenset[int], db_gids: frozenset[int],
                      service_gids: frozenset[int]) -> Check:
    """Whether you (uid, session groups) and the service (user roverd + dialout) may open the device.

    Decided from the mode bits, not by opening it: root opens anything, and opening resets the Arduino.
    `db_gids` are your groups per /etc/group: in one of them but not in `gids` means the login predates it.
    """
    name = "permissions"
    p = Path(port)
    if not p.exists():
        return Check(name, Status.SKIP, f"{port} does not exist (see serial device)")
    real = p.resolve()
    st = real.stat()
    group = _group_name(st.st_gid)
    you = mode_allows_rw(st, uid, gids)
    if not you and uid == os.getuid() != 0:
        you = os.access(real, os.R_OK | os.W_OK)  # ACLs (e.g. logind's uaccess) beyond the mode bits
    # The service runs as the unprivileged roverd user; only its groups can give it access to a root device.
    service = mode_allows_rw(st, -1, service_gids)
    group_rw = st.st_mode & (stat.S_IRGRP | stat.S_IWGRP) == stat.S_IRGRP | stat.S_IWGRP
    desc = f"{real} {stat.filemode(st.st_mode)} {_user_name(st.st_uid)}:{group}"
    who = "you (root)" if uid == 0 else f"you ({_user_name(uid)})"
    parts = [f"{who} {'can' if you else 'cannot'} read and write it",
             f"the service (roverd + dialout) {'can' if service else 'cannot'}"]
    fixes: list[str] = []
    if not you:
        if group_rw and st.st_gid in db_gids and st.st_gid not in gids:
            fixes.append(f"you are in group {group}, but this login started before you were added: log out "
                         f"and back in (or run: newgrp {group})")
        elif group_rw:
            fixes.append(f"sudo usermod -aG {group} $USER   # then log out and back in")
    if not service or (not you and not group_rw):
        fixes.append(f"the udev rule makes the device root:dialout 0660: {UDEV_FIX}\nthen replug the Arduino")
    detail = f"{desc}; " + "; ".join(parts)
    if fixes:
        return Check(name, Status.FAIL, detail, "\n".join(fixes))
    return Check(name, Status.OK, detail)


# --- firmware ---------------------------------------------------------------------------------------------


def port_holders(port: str, proc_dir: Path, own_pid: int) -> list[tuple[int, str]]:
    """(pid, command) of the other processes that have the device open (only those we may inspect)."""
    try:
        real = str(Path(port).resolve(strict=True))
    except OSError:
        return []
    out: list[tuple[int, str]] = []
    for fd_dir in proc_dir.glob("[0-9]*/fd"):
        pid = int(fd_dir.parent.name)
        if pid == own_pid:
            continue
        try:
            links = [os.readlink(fd) for fd in fd_dir.iterdir()]
        except OSError:
            continue  # not ours to look at, or gone
        if real in links:
            try:
                comm = (fd_dir.parent / "comm").read_text().strip()
            except OSError:
                comm = "?"
            out.append((pid, comm))
    return sorted(out)


@dataclass
class Probe:
    """What came back from the port after HELLO_REQUEST: any HELLO (header version) and byte counts."""

    bytes_in: int = 0
    frames: int = 0
    hello_version: int | None = None  # the protocol version in the HELLO's header
    hello: wire.Hello | None = None  # decoded, when the version is ours
    answer_s: float | None = None


def classify_frame(raw: bytes) -> tuple[int, int, bytes] | None:
    """(version, frame type, payload) of one COBS frame with a valid CRC, whatever its version; else None."""
    try:
        body = cobs_decode(raw)
    except CobsDecodeError:
        return None
    if len(body) < wire.MIN_FRAME_BYTES:
        return None
    if int.from_bytes(body[-wire.CRC_BYTES:], "little") != crc_hqx(body[:-wire.CRC_BYTES], wire.CRC_INIT):
        return None
    header = body[0]
    return header >> wire.VERSION_SHIFT, header & wire.TYPE_MASK, body[wire.HEADER_BYTES:-wire.CRC_BYTES]


def probe_hello(port: str, baud: int, timeout_s: float) -> Probe:
    """Open the port, send 0x00 + HELLO_REQUEST every 0.25 s, return at the first HELLO or after timeout_s."""
    import serial  # pyserial, a dependency of pyserial-asyncio-fast; imported here to keep `roverd` start fast

    probe = Probe()
    buf = bytearray()
    seq = 0
    with serial.Serial(port, baud, timeout=0.05, write_timeout=0.5) as ser:
        start = time.monotonic()
        next_request = start
        while (now := time.monotonic()) - start < timeout_s:
            if now >= next_request:
                # The leading 0x00 ends whatever partial frame the firmware holds (docs/protocol.md).
                ser.write(b"\x00" + wire.encode(wire.HelloRequest(), seq))
                seq = (seq + 1) & 0xFF
                next_request = now + HELLO_REQUEST_PERIOD_S
            data = ser.read(256)
            probe.bytes_in += len(data)
            buf += data
            while (end := buf.find(0)) >= 0:
                raw, buf = bytes(buf[:end]), buf[end + 1:]
                found = classify_frame(raw) if raw else None
                if found is None:
                    continue
                probe.frames += 1
                version, frame_type, _ = found
                if frame_type != wire.FrameType.HELLO:
                    continue
                probe.hello_version = version
                probe.answer_s = time.monotonic() - start
                if version == wire.PROTOCOL_VERSION:
                    decoded = wire.decode_frame(raw)
                    assert isinstance(decoded.frame, wire.Hello)
                    probe.hello = decoded.frame
                return probe
    return probe


def flash_fix(port: str) -> str:
    """The commands that put this tree's firmware on the Arduino (stopping the service that holds the port)."""
    return ("sudo systemctl stop roverd   # if it runs: it holds the port\n"
            f"make -C firmware flash PORT={port}\n"
            "sudo systemctl start roverd")


def check_firmware(port: str, baud: int, timeout_s: float, holders: Sequence[tuple[int, str]] = (),
                   prober: Callable[[str, int, float], Probe] = probe_hello) -> Check:
    """Probe the firmware's HELLO and compare its protocol version with this daemon's."""
    name = "firmware"
    if holders:
        who = ", ".join(f"{comm} (pid {pid})" for pid, comm in holders)
        return Check(name, Status.FAIL, f"{port} is open in {who}: two programs on one port steal each other's "
                     "bytes", "close it (Arduino IDE serial monitor, screen, minicom, another `roverd run`) or: "
                     f"kill {holders[0][0]}")
    try:
        probe = prober(port, baud, timeout_s)
    except OSError as exc:  # serial.SerialException is an OSError
        code = getattr(exc, "errno", None)
        if code == errno.EACCES:
            return Check(name, Status.FAIL, f"cannot open {port}: permission denied",
                         "sudo usermod -aG dialout $USER   # then log out and back in")
        if code == errno.EBUSY:
            return Check(name, Status.FAIL, f"cannot open {port}: busy (another program has it)",
                         f"sudo fuser -v {port}   # shows which program; close it")
        return Check(name, Status.FAIL, f"cannot open {port}: {exc}", "replug the Arduino and run roverd doctor again")
    ours = wire.PROTOCOL_VERSION
    if probe.hello is not None:
        h = probe.hello
        assert probe.answer_s is not None
        return Check(name, Status.OK, f"protocol {h.protocol_version} (roverd speaks {ours}), firmware "
                     f"{h.fw_major}.{h.fw_minor}.{h.fw_patch} build {h.build_id:#010x}, HELLO after "
                     f"{probe.answer_s * 1000:.0f} ms")
    if probe.hello_version is not None:
        fix = f"flash the firmware from this roverd's tree:\n{flash_fix(port)}"
        if probe.hello_version > ours:
            fix += "\nor, if the firmware is the newer one, update roverd: git pull && sudo make install"
        return Check(name, Status.FAIL, f"the firmware speaks protocol {probe.hello_version}, this roverd speaks "
                     f"{ours}: they cannot talk", fix)
    if probe.bytes_in == 0:
        return Check(name, Status.FAIL, f"no answer from {port} within {timeout_s:.1f} s: the roverd firmware "
                     "is not on the board (a blank Uno or another sketch stays silent)", flash_fix(port))
    if probe.frames == 0:
        return Check(name, Status.FAIL, f"{probe.bytes_in} bytes from {port} but no valid roverd frame: another "
                     f"sketch, or firmware at another baud rate than arduino.baud = {baud}",
                     flash_fix(port))
    return Check(name, Status.FAIL, f"{probe.frames} valid frames from {port} but no HELLO within "
                 f"{timeout_s:.1f} s", flash_fix(port))


def _local_host(host: str) -> str:
    return {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(host, host)


def _fetch_health(host: str, port: int, timeout_s: float) -> dict[str, Any] | None:
    import urllib.request  # here, not at the top: `roverd --help` does not pay for it

    h = _local_host(host)
    url = f"http://[{h}]:{port}/api/health" if ":" in h else f"http://{h}:{port}/api/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:
            doc = json.loads(resp.read())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and "links" in doc else None


def check_firmware_via_service(port: str, health: dict[str, Any] | None) -> Check:
    """With the service running, its /api/health says whether it talks to the firmware (it checks the version)."""
    name = "firmware"
    if health is None:
        return Check(name, Status.SKIP, f"roverd.service holds {port} and its /api/health did not answer; "
                     "stop it to probe the board directly: sudo systemctl stop roverd && roverd doctor")
    link = health.get("links", {}).get("arduino", {})
    if link.get("connected"):
        return Check(name, Status.OK, f"the running roverd talks to firmware {link.get('firmware') or '?'} on "
                     f"{link.get('port', port)} (it refuses any other protocol version)")
    return Check(name, Status.FAIL, "the running roverd is not connected to the Arduino",
                 "journalctl -u roverd -n 30 --no-pager   # e.g. 'firmware speaks protocol N' or 'no HELLO'\n"
                 "to probe the board directly: sudo systemctl stop roverd && roverd doctor")


def check_phone_app(health: dict[str, Any] | None, name: str = "phone app") -> Check:
    """With the service running, its /api/health says what the phone app refused or lacks (links.phone.problem)."""
    if health is None:
        return Check(name, Status.SKIP, "the running roverd did not answer /api/health")
    link = health.get("links", {}).get("phone", {})
    problem = link.get("problem")
    if not isinstance(problem, str):
        if link.get("connected"):
            return Check(name, Status.OK, "the running roverd streams from the phone app; it refused nothing")
        return Check(name, Status.SKIP, "the running roverd is not connected to the phone (see the check above)")
    if problem.startswith("phone has no "):
        # The phone's hardware: nothing to fix, and roverd already streams what there is.
        return Check(name, Status.OK, problem)
    return Check(name, Status.FAIL, problem, "docs/operations.md, 'Problems' under 'The phone app', says what "
                 "each message means and what to change on the phone")


PHONE_PROBE_S = 2.5  # long enough for the app to refuse, for the link's fallbacks, and for data to flow


async def probe_phone_app(url: str, phone: PhoneConfig, seconds: float = PHONE_PROBE_S) -> Check:
    """Run the daemon's own phone link against a SensorServer for `seconds`: what the app refuses or lacks."""
    from roverd.bus import Bus
    from roverd.links.phone import PhoneLink, without_credentials

    name = f"phone app {without_credentials(url)}"
    link = PhoneLink(Bus(), phone.model_copy(update={"reconnect_min_s": 0.1, "reconnect_max_s": 0.5}), [url])
    task = asyncio.create_task(link.run(), name="doctor_phone_probe")
    try:
        await asyncio.sleep(seconds)
        out = dict(link.out)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    problem = out.get("problem")
    if isinstance(problem, str):
        return check_phone_app({"links": {"phone": out}}, name)
    if not out.get("connected"):
        return Check(name, Status.SKIP, f"no SensorServer answered a WebSocket there within {seconds:g} s")
    return Check(name, Status.OK, f"streams {out.get('imu_samples', 0)} IMU samples in {seconds:g} s "
                 f"(heading from {out.get('orientation_source') or 'nothing'}); refused nothing")


def check_phone_app_direct(url: str, phone: PhoneConfig) -> Check:
    """`probe_phone_app` from synchronous code (roverd doctor without the service)."""
    return asyncio.run(probe_phone_app(url, phone))


# --- network ----------------------------------------------------------------------------------------------


def check_phone_url(url: str, timeout_s: float, service_running: bool) -> Check:
    """A ws:// or nmea+tcp:// phone answers a TCP connect; a UDP one's local port can be bound."""
    from roverd.links.phone import PhoneUrl, PhoneUrlError

    name = f"phone {url}"
    try:
        parsed = PhoneUrl.parse(url)
    except PhoneUrlError as exc:
        return Check(name, Status.FAIL, str(exc), 'phone.urls entries look like "ws://192.168.1.5:8080" or '
                     '"nmea+udp://:10110"')
    if parsed.scheme.endswith("udp"):
        return _check_udp_port(name, parsed.bind_host, parsed.port, service_running)
    where = f"{parsed.host}:{parsed.port}"
    start = time.monotonic()
    try:
        with socket.create_connection((parsed.host, parsed.port), timeout=timeout_s):
            pass
    except TimeoutError:
        return Check(name, Status.FAIL, f"no answer from {where} within {timeout_s:.0f} s",
                     "are the phone and this laptop on the same network? (phone hotspot or USB tethering: "
                     f"the phone is the gateway, see ip route); is its screen on? ping {parsed.host}")
    except ConnectionRefusedError:
        return Check(name, Status.FAIL, f"{where} refused the connection: nothing listens there",
                     "start the stream in the phone app (SensorServer: Start) and copy the address and port it "
                     "shows into phone.urls")
    except socket.gaierror as exc:
        return Check(name, Status.FAIL, f"cannot resolve {parsed.host}: {exc.strerror}",
                     "use the phone's IP address, as its app shows it")
    except OSError as exc:
        return Check(name, Status.FAIL, f"cannot reach {where}: {exc.strerror or exc}",
                     f"check the network: ip route; ping {parsed.host}")
    return Check(name, Status.OK, f"{where} accepts TCP connections ({(time.monotonic() - start) * 1000:.0f} ms)")


def _check_udp_port(name: str, bind_host: str, port: int, service_running: bool) -> Check:
    try:
        with socket.socket(socket.AF_INET6 if ":" in bind_host else socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((bind_host, port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            if service_running:
                return Check(name, Status.OK, f"udp {bind_host}:{port} is in use, by the running roverd")
            return Check(name, Status.FAIL, f"udp {bind_host}:{port} is in use by another program",
                         f"sudo ss -lunp 'sport = :{port}'   # shows which program; stop it or pick another port")
        if exc.errno == errno.EACCES:
            return Check(name, Status.FAIL, f"udp port {port} needs privileges (below 1024)",
                         "use a port above 1024, e.g. nmea+udp://:10110, in the phone app and phone.urls")
        return Check(name, Status.FAIL, f"cannot listen on udp {bind_host}:{port}: {exc.strerror or exc}",
                     "use an address of this machine (ip -br addr), or 0.0.0.0 for every interface: "
                     "nmea+udp://0.0.0.0:PORT")
    if bind_host.startswith("127.") or bind_host == "::1":
        return Check(name, Status.OK, f"can listen on udp {bind_host}:{port}: this machine only (a phone on the "
                     f"network needs this laptop's address or 0.0.0.0 in the URL, e.g. ?from=PHONE_IP to accept "
                     f"only the phone)")
    return Check(name, Status.OK, f"can listen on udp {bind_host}:{port} (point the phone app at this laptop's "
                 f"address, port {port})")


def _discover(seconds: float) -> Discovery:
    from roverd import mdns  # zeroconf: only when doctor runs

    return mdns.discover(seconds)


def _configured(url: str, phone_urls: Sequence[str]) -> bool:
    return any(u == url or u.startswith(url + "/") or u.startswith(url + "?") for u in phone_urls)


def check_mdns(found: Discovery, phone_urls: Sequence[str]) -> list[Check]:
    """What mDNS found: SensorServer phones (and whether phone.urls has them), and roverd daemons."""
    if found.error is not None:
        return [Check("mdns", Status.SKIP, f"{found.error} (nothing found by name; phones by the address the app "
                      "shows still work)")]
    phones = found.of_kind("sensorserver")
    if not phones:
        phone = Check("mdns phones", Status.SKIP, f"no SensorServer advertised itself within {found.seconds:g} s "
                      "(SensorServer 6.4 and later does while its server runs with Settings > Discoverable on; "
                      "SensaGram and NMEA apps never do: use the address the app shows)")
    else:
        lines = []
        for f in phones:
            urls = [f"ws://{a}:{f.port}" for a in f.addresses] or [f.url]
            where = next((u for u in urls if _configured(u, phone_urls)), None)
            lines.append(f"{f.name} at {', '.join(urls)}: " + ("in phone.urls" if where else
                         f'not in phone.urls (to use it: urls = ["{urls[0]}"] in [phone])'))
        phone = Check("mdns phones", Status.OK, "\n".join(lines))
    daemons = found.of_kind("roverd")
    if not daemons:
        rover = Check("mdns roverd", Status.SKIP, f"no roverd advertised itself within {found.seconds:g} s (a "
                      "daemon does when api.host is not a loopback address and mdns.advertise = true)")
    else:
        rover = Check("mdns roverd", Status.OK, "\n".join(f"{f.name} at {f.url}" for f in daemons))
    return [phone, rover]


def check_http_port(host: str, port: int, service_running: bool,
                    health: Callable[[], dict[str, Any] | None], service_installed: bool = False) -> Check:
    """The API's host:port can be bound (or is served by a roverd: the service, or one run by hand)."""
    name = "http port"
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    if port == 0:
        return Check(name, Status.OK, "api.port = 0: a free port is picked at start (logged in event=serving)")
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        return Check(name, Status.FAIL, f"api.host {host!r} does not resolve: {exc.strerror}",
                     'api.host = "127.0.0.1" (this laptop only) or "0.0.0.0" (every network)')
    family, kind, proto, _, addr = infos[0]
    try:
        with socket.socket(family, kind, proto) as s:
            # As aiohttp does: a socket in TIME_WAIT from the last run does not block a restart.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(addr)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            answer = health()
            if service_running and answer is not None:
                return Check(name, Status.OK, f"{where} is served by the running roverd")
            if answer is not None:
                detail = f"{where} is served by a roverd that is not {SERVICE} (a `roverd run` in a terminal?)"
                if service_installed:
                    return Check(name, Status.FAIL, detail + f": {SERVICE} cannot start on it",
                                 "stop that roverd (Ctrl-C in its terminal) before starting the service, or run "
                                 "it on another port: roverd run --port 8081")
                return Check(name, Status.OK, detail)
            if service_running:
                return Check(name, Status.FAIL, f"{where} is in use, and the running roverd.service does not "
                             "answer /api/health there (still starting, or another program has the port)",
                             "journalctl -u roverd -n 30 --no-pager\n"
                             f"sudo ss -ltnp 'sport = :{port}'   # which program")
            return Check(name, Status.FAIL, f"{where} is in use by another program",
                         f"sudo ss -ltnp 'sport = :{port}'   # shows which program\n"
                         "stop it, or set api.port in the config to a free port")
        if exc.errno == errno.EADDRNOTAVAIL:
            return Check(name, Status.FAIL, f"{host} is not an address of this machine",
                         'api.host = "0.0.0.0" (every network) or an address from: ip -br addr')
        if exc.errno == errno.EACCES:
            return Check(name, Status.FAIL, f"port {port} needs privileges (below 1024)", "api.port = 8080")
        return Check(name, Status.FAIL, f"cannot bind {where}: {exc.strerror or exc}", "set api.host and api.port")
    return Check(name, Status.OK, f"{where} is free")


# --- the whole run ----------------------------------------------------------------------------------------


def _session_gids() -> frozenset[int]:
    return frozenset({*os.getgroups(), os.getegid()})


def _db_gids() -> frozenset[int]:
    try:
        entry = pwd.getpwuid(os.getuid())
        return frozenset(os.getgrouplist(entry.pw_name, entry.pw_gid))
    except (KeyError, OSError):
        return frozenset()


def _dialout_gids() -> frozenset[int]:
    try:
        return frozenset({grp.getgrnam("dialout").gr_gid})
    except KeyError:
        return frozenset()


@dataclass(frozen=True)
class Machine:
    """What the checks look at. The defaults are this computer; tests swap in fake paths, ids and probes."""

    default_config: Path = DEFAULT_CONFIG
    env: Mapping[str, str] = field(default_factory=lambda: dict(os.environ))
    dev_dir: Path = Path("/dev")
    sys_class_tty: Path = Path("/sys/class/tty")
    proc_dir: Path = Path("/proc")
    udev_rules_dirs: tuple[Path, ...] = (Path("/etc/udev/rules.d"), Path("/run/udev/rules.d"),
                                         Path("/usr/lib/udev/rules.d"), Path("/lib/udev/rules.d"))
    uid: int = field(default_factory=os.getuid)
    gids: frozenset[int] = field(default_factory=_session_gids)
    db_gids: frozenset[int] = field(default_factory=_db_gids)
    service_gids: frozenset[int] = field(default_factory=_dialout_gids)
    systemctl: str | None = field(default_factory=lambda: shutil.which("systemctl"))
    run: Runner = _run
    fetch_health: HealthFetcher = _fetch_health
    prober: Callable[[str, int, float], Probe] = probe_hello
    phone_app_prober: Callable[[str, PhoneConfig], Check] = check_phone_app_direct
    discover: Callable[[float], Discovery] = _discover
    probe_timeout_s: float = PROBE_TIMEOUT_S
    connect_timeout_s: float = CONNECT_TIMEOUT_S


def run_checks(config_path: str | None, machine: Machine | None = None) -> list[Check]:
    """Every check, in the order a user fixes things: config, service, device, permissions, firmware, network.

    The network part ends with what mDNS finds in mdns.browse_s: SensorServer phones and roverd daemons.
    """
    m = machine or Machine()
    path = Path(config_path) if config_path else (m.default_config if m.default_config.exists() else None)
    config_check, cfg = check_config(path, m.env)
    port = cfg.arduino.port
    state = service_state(m.systemctl, m.run)
    checks = [config_check, check_service(state, port)]
    device = check_serial_device(port, m.dev_dir, m.sys_class_tty, m.udev_rules_dirs)
    checks += [device, check_udev_link(port, m.udev_rules_dirs),
               check_permissions(port, m.uid, m.gids, m.db_gids, m.service_gids)]

    def health() -> dict[str, Any] | None:
        return m.fetch_health(cfg.api.host, cfg.api.port, m.connect_timeout_s)

    if state.running:
        checks.append(check_firmware_via_service(port, health()))
    elif device.failed:
        checks.append(Check("firmware", Status.SKIP, "no device to ask (see serial device)"))
    else:
        holders = port_holders(port, m.proc_dir, os.getpid())
        checks.append(check_firmware(port, cfg.arduino.baud, m.probe_timeout_s, holders, m.prober))
    if cfg.phone.urls:
        for u in cfg.phone.urls:
            reach = check_phone_url(u, m.connect_timeout_s, state.running)
            checks.append(reach)
            if not state.running and reach.status is Status.OK and u.startswith("ws://"):
                checks.append(m.phone_app_prober(u, cfg.phone))
        if state.running:
            checks.append(check_phone_app(health()))
    else:
        checks.append(Check("phone", Status.SKIP, "no phone stream configured (phone.urls = []): no IMU or GPS"))
    checks += check_mdns(m.discover(cfg.mdns.browse_s), cfg.phone.urls)
    checks.append(check_http_port(cfg.api.host, cfg.api.port, state.running, health, service_installed=state.loaded))
    return checks


def report(checks: Sequence[Check], as_json: bool, out: IO[str]) -> int:
    """Print the checks (text or JSON); exit code 0 when none failed, else 1."""
    failed = [c for c in checks if c.failed]
    if as_json:
        doc = {"ok": not failed, "checks": [{**asdict(c), "status": c.status.value} for c in checks]}
        out.write(json.dumps(doc, indent=2) + "\n")
    else:
        for c in checks:
            out.write(format_check(c) + "\n")
        out.write(f"{len(failed)} of {len(checks)} checks failed\n" if failed else "all checks passed\n")
    return 1 if failed else 0


def cmd_doctor(args: argparse.Namespace) -> int:
    """roverd doctor: run every check against this machine; exit 1 when any failed."""
    return report(run_checks(args.config), args.json, sys.stdout)
