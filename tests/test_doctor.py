"""`roverd doctor` against faked machines: a /dev without the link, devices you may not open, a pty with the
right, the wrong or no firmware behind it, ports in use, phones that do not answer, systemd in each state.

Root opens anything, so permissions are tested through the mode bits with an injected uid and groups, never by
whether open() fails.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import os
import select
import socket
import termios
import threading
import tty
from binascii import crc_hqx
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from roverd import doctor, doctor_cli
from roverd.doctor import Check, Machine, Status
from roverd.mdns import Discovery, Found
from roverd.protocol import wire
from roverd.protocol.cobs import cobs_encode


def hello_bytes(version: int, seq: int) -> bytes:
    """A HELLO frame whose header carries `version` (a firmware from another roverd release)."""
    if version == wire.PROTOCOL_VERSION:
        return wire.encode(wire.Hello(version, 0, 1, 0, 0x1234, wire.RESET_EXTERNAL), seq)
    payload = bytes([version, 0, 2, 0]) + (0x1234).to_bytes(4, "little") + bytes([wire.RESET_EXTERNAL])
    body = bytes([(version << wire.VERSION_SHIFT) | wire.FrameType.HELLO, seq]) + payload
    body += crc_hqx(body, wire.CRC_INIT).to_bytes(2, "little")
    return cobs_encode(body) + b"\x00"


class FakeBoard:
    """The master side of a pty, behaving as the firmware would after the reset that opening the port causes.

    mode "hello": answers HELLO_REQUEST with HELLO of `version`; "silent": a blank board; "garbage": another
    sketch printing text (or the right firmware at the wrong baud rate).
    """

    def __init__(self, link: Path, mode: str = "hello", version: int = wire.PROTOCOL_VERSION) -> None:
        self.link, self.mode, self.version = link, mode, version
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave, termios.TCSANOW)
        self.slave_path = Path(os.ttyname(self.slave))
        os.chmod(self.slave_path, 0o660)  # as the udev rule makes it (a fresh pty is 0620)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(self.slave_path)
        self.requests = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="fake_board")

    def __enter__(self) -> FakeBoard:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        os.close(self.master)
        os.close(self.slave)

    def _serve(self) -> None:
        decoder = wire.FrameDecoder(accept=wire.HOST_TO_DEVICE)
        seq = 0
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            if not ready:
                continue
            try:
                data = os.read(self.master, 1024)
            except OSError:
                return
            for decoded in decoder.feed(data):
                if not isinstance(decoded.frame, wire.HelloRequest):
                    continue
                self.requests += 1
                if self.mode == "hello":
                    os.write(self.master, hello_bytes(self.version, seq))
                    seq = (seq + 1) & 0xFF
                elif self.mode == "garbage":
                    os.write(self.master, b"Sonar: 123 cm\r\nSonar: 121 cm\r\n")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_config(path: Path, port: str, api_port: int, phone_urls: Sequence[str] = (), extra: str = "") -> Path:
    urls = ", ".join(f'"{u}"' for u in phone_urls)
    path.write_text(f'[arduino]\nport = "{port}"\n[phone]\nurls = [{urls}]\n'
                    f'[api]\nhost = "127.0.0.1"\nport = {api_port}\n{extra}')
    return path


def no_probe(port: str, baud: int, timeout_s: float) -> doctor.Probe:
    raise AssertionError("the doctor opened the port (it would reset the Arduino)")


@pytest.fixture
def fake(tmp_path: Path) -> Machine:
    """A machine with an empty /dev, sysfs, /proc and udev rules dir, no systemd, probing with short timeouts."""
    for d in ("dev", "sys/class/tty", "proc", "rules"):
        (tmp_path / d).mkdir(parents=True)
    return Machine(
        default_config=tmp_path / "absent.toml",
        env={},
        dev_dir=tmp_path / "dev",
        sys_class_tty=tmp_path / "sys/class/tty",
        proc_dir=tmp_path / "proc",
        udev_rules_dirs=(tmp_path / "rules",),
        systemctl=None,
        fetch_health=lambda host, port, timeout_s: None,
        discover=lambda seconds: Discovery(seconds),  # the real browse is tests/test_mdns.py's
        probe_timeout_s=0.5,
        connect_timeout_s=0.5,
    )


def as_device_owner(m: Machine, device: Path) -> Machine:
    """You and the service may open `device` through its group, as with the udev rule's root:dialout 0660."""
    st = device.stat()
    return replace(m, uid=4242, gids=frozenset({st.st_gid}), db_gids=frozenset({st.st_gid}),
                   service_gids=frozenset({st.st_gid}))


def by_name(checks: Sequence[Check]) -> dict[str, Check]:
    return {c.name: c for c in checks}


def run(config: Path | None, m: Machine) -> tuple[int, str, dict[str, Check]]:
    checks = doctor.run_checks(str(config) if config else None, m)
    out = io.StringIO()
    code = doctor.report(checks, False, out)
    return code, out.getvalue(), by_name(checks)


# --- the whole run ----------------------------------------------------------------------------------------


def test_everything_right_exits_zero(tmp_path: Path, fake: Machine) -> None:
    link = tmp_path / "dev/arduino"
    with FakeBoard(link) as board:
        m = as_device_owner(fake, board.slave_path)
        code, text, checks = run(write_config(tmp_path / "r.toml", str(link), free_tcp_port()), m)
    assert code == 0, text
    assert f"ok    serial device: {link} -> {board.slave_path}" in text
    assert "ok    firmware: protocol 1 (roverd speaks 1), firmware 0.1.0 build 0x00001234" in text
    assert checks["permissions"].status is Status.OK
    assert text.rstrip().endswith("all checks passed")
    assert board.requests >= 1


def test_wrong_firmware_version_says_flash_it(tmp_path: Path, fake: Machine) -> None:
    link = tmp_path / "dev/arduino"
    with FakeBoard(link, version=2) as board:
        code, text, checks = run(write_config(tmp_path / "r.toml", str(link), free_tcp_port()),
                                 as_device_owner(fake, board.slave_path))
    assert code == 1
    fw = checks["firmware"]
    assert fw.failed and "the firmware speaks protocol 2, this roverd speaks 1" in fw.detail
    assert fw.fix is not None and f"make -C firmware flash PORT={link}" in fw.fix
    assert "sudo systemctl stop roverd" in fw.fix  # the service holds the port while flashing
    assert "git pull" in fw.fix  # a newer firmware: updating roverd is the other way out
    assert "FAIL  firmware: the firmware speaks protocol 2" in text and "      fix: " in text


def test_silent_board_and_other_sketch(tmp_path: Path, fake: Machine) -> None:
    for mode, expect in (("silent", "no answer from"), ("garbage", "but no valid roverd frame")):
        link = tmp_path / f"dev/arduino-{mode}"
        with FakeBoard(link, mode=mode) as board:
            check = doctor.check_firmware(str(link), 115200, 0.3)
        assert board.requests >= 1
        assert check.failed and expect in check.detail, check
        assert check.fix is not None and f"make -C firmware flash PORT={link}" in check.fix
    assert "arduino.baud = 115200" in check.detail


def test_no_device_but_a_tty_means_the_udev_rule_is_missing(tmp_path: Path, fake: Machine) -> None:
    (tmp_path / "dev/ttyACM0").touch()
    code, text, checks = run(write_config(tmp_path / "r.toml", str(tmp_path / "dev/arduino"), free_tcp_port()),
                             fake)
    assert code == 1
    dev = checks["serial device"]
    assert dev.failed and "the udev rule that creates" in dev.detail and "ttyACM0" in dev.detail
    assert dev.fix == doctor.UDEV_FIX
    assert "sudo cp etc/99-roverd.rules /etc/udev/rules.d/ && sudo udevadm control --reload && sudo udevadm " \
           "trigger" in text
    # Nothing to open: the later device checks skip rather than pile up failures.
    assert [checks[n].status for n in ("udev link", "permissions", "firmware")] == [Status.SKIP] * 3


def test_rule_installed_but_board_not_matched_names_its_usb_ids(tmp_path: Path, fake: Machine) -> None:
    (tmp_path / "dev/ttyUSB0").touch()
    usb = tmp_path / "sys/devices/usb1/1-2"
    (usb / "1-2:1.0/ttyUSB0").mkdir(parents=True)
    (usb / "idVendor").write_text("1a2b\n")
    (usb / "idProduct").write_text("3c4d\n")
    (tmp_path / "sys/class/tty/ttyUSB0").mkdir()
    (tmp_path / "sys/class/tty/ttyUSB0/device").symlink_to(usb / "1-2:1.0/ttyUSB0")
    (tmp_path / "rules" / doctor.UDEV_RULE).write_text("# the rule\n")
    check = doctor.check_serial_device(str(tmp_path / "dev/arduino"), fake.dev_dir, fake.sys_class_tty,
                                       fake.udev_rules_dirs)
    assert check.failed and "(1a2b:3c4d) is not matched" in check.detail
    assert check.fix is not None and 'ATTRS{idVendor}=="1a2b", ATTRS{idProduct}=="3c4d"' in check.fix
    assert f'arduino.port = "{tmp_path / "dev/ttyUSB0"}"' in check.fix


def test_nothing_plugged_in_and_a_stale_link(tmp_path: Path, fake: Machine) -> None:
    port = tmp_path / "dev/arduino"
    check = doctor.check_serial_device(str(port), fake.dev_dir, fake.sys_class_tty, fake.udev_rules_dirs)
    assert check.failed and "no USB serial device is present" in check.detail
    assert check.fix is not None and "plug the Arduino in" in check.fix
    port.symlink_to(tmp_path / "dev/ttyACM3")
    check = doctor.check_serial_device(str(port), fake.dev_dir, fake.sys_class_tty, fake.udev_rules_dirs)
    assert check.failed and "which does not exist" in check.detail


def test_a_link_to_something_else_than_a_tty(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "arduino").symlink_to(tmp_path / "notes.txt")
    check = doctor.check_udev_link(str(tmp_path / "arduino"), ())
    assert check.failed and "not a tty device" in check.detail
    device = doctor.check_serial_device(str(tmp_path / "arduino"), tmp_path, tmp_path, ())
    assert device.failed and "not a character device" in device.detail


def test_udev_link_is_ok_only_for_a_link_to_a_tty(tmp_path: Path) -> None:
    plain = tmp_path / "arduino"
    plain.write_text("written by a program while no board was plugged in")
    check = doctor.check_udev_link(str(plain), ())
    assert check.failed and check.detail == f"{plain} is a plain file, not a link to a tty device"
    leader, follower = os.openpty()
    try:
        tty = Path(os.ttyname(follower))
        kernel = doctor.check_udev_link(str(tty), ())
        assert kernel.status is Status.SKIP and "kernel name" in kernel.detail
        plain.unlink()
        plain.symlink_to(tty)
        linked = doctor.check_udev_link(str(plain), ())
        assert linked.status is Status.OK and linked.detail == f"{plain} -> {tty}"
    finally:
        os.close(leader)
        os.close(follower)


# --- permissions ------------------------------------------------------------------------------------------


def test_permissions_from_mode_bits(tmp_path: Path) -> None:
    dev = tmp_path / "ttyACM0"
    dev.touch()
    st = dev.stat()
    dialout = frozenset({st.st_gid})
    os.chmod(dev, 0o660)
    # In the device's group, and so is the service: fine.
    assert not doctor.check_permissions(str(dev), 4242, dialout, dialout, dialout).failed
    # Not in the group: usermod, then a new login.
    c = doctor.check_permissions(str(dev), 4242, frozenset({4242}), frozenset({4242}), dialout)
    assert c.failed and "you (4242) cannot read and write it" in c.detail
    assert c.fix is not None and c.fix.startswith(f"sudo usermod -aG {doctor._group_name(st.st_gid)} $USER")
    assert "log out and back in" in c.fix
    # Added to the group already, but this login predates it.
    c = doctor.check_permissions(str(dev), 4242, frozenset({4242}), frozenset({4242, st.st_gid}), dialout)
    assert c.failed and c.fix is not None and "this login started before you were added" in c.fix
    assert "usermod" not in c.fix
    # Mode 000 (no rule; a hand-made node): nobody but root, and the fix is the udev rule.
    os.chmod(dev, 0o000)
    c = doctor.check_permissions(str(dev), 4242, dialout, dialout, dialout)
    assert c.failed and "----------" in c.detail and "the service (roverd + dialout) cannot" in c.detail
    assert c.fix is not None and doctor.UDEV_FIX in c.fix
    # Root can open it, the service still cannot: still a failure, since the service is what runs the rover.
    c = doctor.check_permissions(str(dev), 0, frozenset({0}), frozenset({0}), dialout)
    assert c.failed and "you (root) can" in c.detail


def test_no_permission_on_the_real_pty_fails_the_run(tmp_path: Path, fake: Machine) -> None:
    link = tmp_path / "dev/arduino"
    with FakeBoard(link) as board:
        m = as_device_owner(fake, board.slave_path)
        os.chmod(board.slave_path, 0o600)  # owner only: neither the fake user nor the service's group
        code, text, checks = run(write_config(tmp_path / "r.toml", str(link), free_tcp_port()), m)
    assert code == 1
    assert checks["permissions"].failed and "FAIL  permissions:" in text
    assert "crw-------" in checks["permissions"].detail


# --- ports, phones, service -------------------------------------------------------------------------------


def test_http_port_in_use(tmp_path: Path, fake: Machine) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        code, text, checks = run(write_config(tmp_path / "r.toml", str(tmp_path / "dev/arduino"), port), fake)
        assert code == 1
        http = checks["http port"]
        assert http.failed and http.detail == f"127.0.0.1:{port} is in use by another program"
        assert http.fix is not None and f"sudo ss -ltnp 'sport = :{port}'" in http.fix
        # Held by the running service itself (its /api/health answers there): that is as it should be.
        served = doctor.check_http_port("127.0.0.1", port, True, lambda: {"links": {}})
        assert served.status is Status.OK and "served by the running roverd" in served.detail
        silent = doctor.check_http_port("127.0.0.1", port, True, lambda: None)
        assert silent.failed and "does not answer /api/health" in silent.detail
        # Held by a roverd run by hand: not "another program"; but the installed service could not start.
        by_hand = doctor.check_http_port("127.0.0.1", port, False, lambda: {"links": {}})
        assert by_hand.status is Status.OK and "served by a roverd that is not roverd.service" in by_hand.detail
        blocks = doctor.check_http_port("127.0.0.1", port, False, lambda: {"links": {}}, service_installed=True)
        assert blocks.failed and "cannot start on it" in blocks.detail
        assert blocks.fix is not None and "Ctrl-C" in blocks.fix
    free = doctor.check_http_port("127.0.0.1", port, False, lambda: None)
    assert free.status is Status.OK and free.detail == f"127.0.0.1:{port} is free"


def test_http_host_not_on_this_machine() -> None:
    check = doctor.check_http_port("192.0.2.77", 8080, False, lambda: None)  # TEST-NET-1: never local
    assert check.failed and "is not an address of this machine" in check.detail


def test_phone_streams(tmp_path: Path, fake: Machine) -> None:
    with socket.socket() as phone, socket.socket(type=socket.SOCK_DGRAM) as udp_holder:
        phone.bind(("127.0.0.1", 0))
        phone.listen()
        ws_port = phone.getsockname()[1]
        udp_holder.bind(("0.0.0.0", 0))
        udp_busy = udp_holder.getsockname()[1]
        dead = free_tcp_port()
        urls = [f"ws://127.0.0.1:{ws_port}", f"nmea+tcp://127.0.0.1:{dead}", f"nmea+udp://:{udp_busy}",
                "http://phone:8080"]
        checks = by_name(doctor.run_checks(
            str(write_config(tmp_path / "r.toml", str(tmp_path / "dev/arduino"), 0, urls)), fake))
    ws, tcp, udp, bad = (checks[f"phone {u}"] for u in urls)
    assert ws.status is Status.OK and "accepts TCP connections" in ws.detail
    assert tcp.failed and "refused the connection" in tcp.detail and tcp.fix is not None and "Start" in tcp.fix
    assert udp.failed and f"udp 127.0.0.1:{udp_busy} is in use by another program" in udp.detail
    assert bad.failed and "scheme must be one of" in bad.detail
    ok_udp = doctor.check_phone_url(f"nmea+udp://:{free_tcp_port()}", 0.5, False)
    assert ok_udp.status is Status.OK and "can listen on udp" in ok_udp.detail
    assert checks["http port"].detail.startswith("api.port = 0")


def test_config_errors_are_listed_and_the_rest_still_runs(tmp_path: Path, fake: Machine) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[arduino]\nbaud = 12345\nprot = '/dev/x'\n")
    code, text, checks = run(bad, fake)
    assert code == 1
    cfg = checks["config"]
    assert cfg.failed and "2 error(s)" in cfg.detail
    assert "arduino.baud = 12345" in text and "arduino.prot = '/dev/x': unknown key" in text
    assert cfg.fix is not None and f"roverd config check {bad}" in cfg.fix
    assert "http port" in checks  # checked with the defaults


def systemctl_says(rc: int, **props: str) -> doctor.Runner:
    def run(argv: Sequence[str]) -> tuple[int, str]:
        assert list(argv[:3]) == ["/bin/systemctl", "show", "roverd.service"]
        return rc, "".join(f"{k}={v}\n" for k, v in props.items())
    return run


def test_service_states() -> None:
    def check(rc: int, **props: str) -> Check:
        return doctor.check_service(doctor.service_state("/bin/systemctl", systemctl_says(rc, **props)), "/dev/a")

    assert check(1).status is Status.SKIP  # "System has not been booted with systemd"
    assert doctor.check_service(doctor.service_state(None, systemctl_says(0)), "/dev/a").status is Status.SKIP
    assert "not installed" in check(0, LoadState="not-found", ActiveState="inactive").detail
    c = check(0, LoadState="loaded", ActiveState="failed", SubState="failed", NRestarts="10", Result="watchdog")
    assert c.failed and "result: watchdog, 10 restarts" in c.detail
    assert c.fix is not None and "journalctl -u roverd" in c.fix
    c = check(0, LoadState="loaded", ActiveState="activating", SubState="auto-restart", NRestarts="3")
    assert c.failed and "keeps crashing" in c.detail
    c = check(0, LoadState="loaded", ActiveState="active", SubState="running")
    assert c.status is Status.OK and "holds /dev/a" in c.detail


def test_running_service_is_asked_instead_of_opening_the_port(tmp_path: Path, fake: Machine) -> None:
    link = tmp_path / "dev/arduino"
    health: dict[str, Any] = {"links": {"arduino": {"connected": True, "firmware": "0.1.0", "port": str(link)}}}
    with FakeBoard(link) as board:
        m = replace(as_device_owner(fake, board.slave_path), systemctl="/bin/systemctl", prober=no_probe,
                    run=systemctl_says(0, LoadState="loaded", ActiveState="active", SubState="running"),
                    fetch_health=lambda host, port, timeout_s: health)
        cfg = write_config(tmp_path / "r.toml", str(link), free_tcp_port())
        code, text, checks = run(cfg, m)
        assert code == 0, text
        assert "talks to firmware 0.1.0" in checks["firmware"].detail
        health["links"]["arduino"]["connected"] = False
        code, _, checks = run(cfg, m)
    assert code == 1 and checks["firmware"].fix is not None
    assert "sudo systemctl stop roverd && roverd doctor" in checks["firmware"].fix
    assert board.requests == 0


def test_another_program_holding_the_port(tmp_path: Path, fake: Machine) -> None:
    link = tmp_path / "dev/arduino"
    with FakeBoard(link) as board:
        fd_dir = tmp_path / "proc/31337/fd"
        fd_dir.mkdir(parents=True)
        (fd_dir / "5").symlink_to(board.slave_path)
        (tmp_path / "proc/31337/comm").write_text("arduino-ide\n")
        holders = doctor.port_holders(str(link), tmp_path / "proc", os.getpid())
        check = doctor.check_firmware(str(link), 115200, 0.5, holders, no_probe)
    assert holders == [(31337, "arduino-ide")]
    assert check.failed and "is open in arduino-ide (pid 31337)" in check.detail
    assert check.fix is not None and "kill 31337" in check.fix


# --- output and command line ------------------------------------------------------------------------------


def test_output_format_and_json(tmp_path: Path, fake: Machine) -> None:
    line = doctor.format_check(Check("serial device", Status.OK, "/dev/arduino -> /dev/ttyACM0"))
    assert line == "ok    serial device: /dev/arduino -> /dev/ttyACM0"
    failed = doctor.format_check(Check("x", Status.FAIL, "broken\nsecond", "run a\nthen b"))
    assert failed == "FAIL  x: broken\n      second\n      fix: run a\n           then b"
    checks = doctor.run_checks(None, fake)
    out = io.StringIO()
    assert doctor.report(checks, True, out) == 1
    doc = json.loads(out.getvalue())
    assert doc["ok"] is False
    assert {c["name"]: c["status"] for c in doc["checks"]}["serial device"] == "FAIL"
    assert {c["status"] for c in doc["checks"]} <= {"ok", "FAIL", "skip"}


def test_cli_parser(monkeypatch: pytest.MonkeyPatch) -> None:
    parser = argparse.ArgumentParser(prog="roverd")
    doctor_cli.add_doctor_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["doctor", "--config", "/etc/roverd/roverd.toml", "--json"])
    assert args.config == "/etc/roverd/roverd.toml" and args.json
    # the parser's command runs doctor's (imported when it runs), with the parsed arguments
    seen: list[argparse.Namespace] = []
    monkeypatch.setattr(doctor, "cmd_doctor", lambda a: seen.append(a) or 7)
    assert args.func(args) == 7 and seen == [args]
    assert doctor_cli.DEFAULT_CONFIG == str(doctor.DEFAULT_CONFIG)  # the default the help names is the one used
    with contextlib.redirect_stdout(io.StringIO()), pytest.raises(SystemExit):
        parser.parse_args(["doctor", "--help"])



def test_phone_problem_of_the_running_service_is_shown() -> None:
    problem = ("location permission missing on the phone (allow Location for SensorServer in Android's app "
               "settings): no GPS from the phone, the IMU goes on; asking again every 5 s")
    c = doctor.check_phone_app({"links": {"phone": {"connected": True, "problem": problem}}})
    assert c.failed and c.detail == problem and c.fix is not None and "operations.md" in c.fix
    lacks = "phone has no gyroscope: using accelerometer and rotation vector only (no yaw rate from the phone)"
    c = doctor.check_phone_app({"links": {"phone": {"connected": True, "problem": lacks}}})
    assert c.status is Status.OK and c.detail == lacks  # hardware: nothing to fix, roverd copes
    assert doctor.check_phone_app({"links": {"phone": {"connected": True, "problem": None}}}).status is Status.OK
    assert doctor.check_phone_app(None).status is Status.SKIP


# The daemon's own link, run by doctor against the phone: a SensorServer without the location permission.
@pytest.mark.allow_blocking
async def test_doctor_asks_the_phone_app_itself_when_the_service_is_not_running() -> None:
    from roverd.config import PhoneConfig
    from roverd.sim.phone import PhoneTiming, SimPhone, SimPhoneParams
    from roverd.sim.realtime import RealTimeRunner
    from roverd.sim.rover import RoverParams, SimRover

    rover = SimRover(params=RoverParams().noiseless(), seed=3)
    runner = RealTimeRunner(rover, speed=1.0)
    phone = SimPhone(runner, SimPhoneParams(location_permission=False, timing=PhoneTiming(rate_hz=50.0)))
    await phone.start()
    task = asyncio.create_task(runner.run(), name="sim_runner")
    try:
        c = await doctor.probe_phone_app(phone.url, PhoneConfig(), seconds=1.5)
        phone.params = SimPhoneParams(timing=PhoneTiming(rate_hz=50.0))
        ok = await doctor.probe_phone_app(phone.url, PhoneConfig(), seconds=1.5)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await phone.close()
    assert c.failed and c.detail.startswith("location permission missing on the phone"), c
    assert c.name == f"phone app {phone.url}"
    assert ok.status is Status.OK and "heading from rotation_vector" in ok.detail, ok


# --- mDNS -------------------------------------------------------------------------------------------------


def test_mdns_lists_sensorserver_phones_and_whether_phone_urls_has_them(fake: Machine, tmp_path: Path) -> None:
    found = Discovery(2.0, (
        Found("sensorserver", "SensorServer", ("192.168.1.7",), 8080),
        Found("sensorserver", "SensorServer (2)", ("192.168.1.8",), 8081),
        Found("websocket", "some-other-server", ("192.168.1.9",), 9000),
        Found("roverd", "roverd on rover-laptop", ("192.168.1.5",), 8080, {"path": "/"}),
    ))
    conf = write_config(tmp_path / "c.toml", str(tmp_path / "dev" / "arduino"), free_tcp_port(),
                        ["ws://192.168.1.7:8080"])
    _, text, checks = run(conf, replace(fake, discover=lambda s: found))
    phones = checks["mdns phones"]
    assert phones.status is Status.OK
    assert "SensorServer at ws://192.168.1.7:8080: in phone.urls" in phones.detail
    assert 'SensorServer (2) at ws://192.168.1.8:8081: not in phone.urls (to use it: urls = ["ws://192.168.1.8:8081"]' \
        in phones.detail
    assert "some-other-server" not in text  # a WebSocket server that is not SensorServer is no phone
    assert checks["mdns roverd"].status is Status.OK
    assert checks["mdns roverd"].detail == "roverd on rover-laptop at http://192.168.1.5:8080/"


def test_mdns_finding_nothing_or_unable_to_listen_is_a_skip_that_says_why(fake: Machine, tmp_path: Path) -> None:
    _, _, checks = run(None, replace(fake, discover=lambda s: Discovery(s)))
    assert checks["mdns phones"].status is Status.SKIP and "Discoverable" in checks["mdns phones"].detail
    assert "SensaGram" in checks["mdns phones"].detail
    assert checks["mdns roverd"].status is Status.SKIP and "api.host" in checks["mdns roverd"].detail
    asked: list[float] = []

    def broken(seconds: float) -> Discovery:
        asked.append(seconds)
        return Discovery(seconds, error="cannot listen for mDNS: [Errno 19] No such device")

    code, _, checks = run(None, replace(fake, discover=broken))
    assert checks["mdns"].status is Status.SKIP and "No such device" in checks["mdns"].detail
    assert "mdns phones" not in checks and asked == [2.0]  # mdns.browse_s
