"""The daemon's lifecycle as a user and systemd see it: signals, staged stop, sd_notify, crash loops."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.daemon import ROOT, DaemonProcess

STAGES = ["refuse", "stop_motors", "close_websockets", "cancel", "close_ports"]


def test_sigterm_exits_zero_within_2s_with_stages_logged() -> None:
    with DaemonProcess(["-m", "roverd", "run", "--port", "0"]) as d:
        d.url()
        started = time.monotonic()
        d.proc.send_signal(signal.SIGTERM)
        code = d.proc.wait(5)
        took = time.monotonic() - started
        d._reader.join(2)
    assert code == 0
    assert took < 2.0, f"stop took {took:.2f} s"
    logged = [line for line in d.lines if "event=stop_stage " in line]
    assert [line.split("stage=")[1].split()[0] for line in logged] == STAGES
    assert any("event=stopped exit_code=0" in line for line in d.lines)


def test_second_signal_during_a_stalled_stage_exits_at_once() -> None:
    with DaemonProcess(["-m", "tests.helpers.daemon_harness", "stall-stop"]) as d:
        d.url()
        d.proc.send_signal(signal.SIGTERM)
        d.wait_for("harness: stop stage stalled")
        time.sleep(0.2)
        assert d.proc.poll() is None, "the stalled stage should still be waiting"
        sent = time.monotonic()
        d.proc.send_signal(signal.SIGINT)
        code = d.proc.wait(5)
        took = time.monotonic() - sent
    assert took < 0.5, f"second signal took {took:.2f} s to end the process"
    assert code != 0


def test_a_node_that_keeps_crashing_stops_the_daemon_non_zero() -> None:
    with DaemonProcess(["-m", "tests.helpers.daemon_harness", "crash-node"]) as d:
        code = d.proc.wait(20)
        d._reader.join(2)
    assert code == 1
    text = "\n".join(d.lines)
    assert "event=service_crashed service=crasher" in text
    assert "event=service_restart service=crasher" in text
    assert "event=service_failing service=crasher" in text
    assert "stage=stop_motors" in text  # the motors are stopped on the way out


class NotifyListener:
    """A stand-in for systemd: an AF_UNIX datagram socket collecting sd_notify messages with arrival times."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.sock.close()

    def times_of(self, field: str) -> list[float]:
        return [t for t, m in self.messages if field in m.split("\n")]


@pytest.mark.slow
def test_sd_notify_ready_watchdog_and_no_watchdog_while_blocked(tmp_path: Path) -> None:
    listener = NotifyListener(tmp_path / "notify.sock")
    env = {"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "400000"}
    try:
        with DaemonProcess(["-m", "tests.helpers.daemon_harness", "block-loop"], env=env) as d:
            d.wait_for("harness: unblocked", 15)
            # healthy again: five pings after the block (1 s at 0.2 s), then stop
            unblocked = time.monotonic()
            deadline = unblocked + 5.0
            while sum(t > unblocked for t in listener.times_of("WATCHDOG=1")) < 5 and time.monotonic() < deadline:
                time.sleep(0.05)
            d.proc.send_signal(signal.SIGTERM)
            assert d.proc.wait(5) == 0
    finally:
        listener.close()
    assert listener.times_of("READY=1"), listener.messages
    pings = listener.times_of("WATCHDOG=1")
    assert len(pings) >= 5, listener.messages
    gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    # Healthy: every 0.2 s (half of WATCHDOG_USEC). Blocked for 3 s: no ping at all in that window.
    assert min(gaps) > 0.1
    assert max(gaps) >= 2.8, f"watchdog was petted while the loop was blocked: gaps {gaps}"
    assert sorted(gaps)[len(gaps) // 2] < 0.35
    assert listener.times_of("STOPPING=1")


def test_run_with_bad_config_exits_2_naming_keys(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[geometry]\nwheel_diamter_m = 0.1\nwheel_diameter_m = -0.12\n[drive]\nrate_hz = "fast"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "roverd", "run", "--config", str(bad)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 3, lines
    for key in ("geometry.wheel_diamter_m", "geometry.wheel_diameter_m", "drive.rate_hz"):
        assert sum(key + " " in line for line in lines) == 1, (key, lines)
