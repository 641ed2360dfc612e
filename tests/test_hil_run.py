"""`roverd run --sim --hil` as a user runs it: one line when it cannot start, and a quiet Ctrl-C."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from roverd import cli, hil
from roverd.sim import hil_bridge

ROOT = Path(__file__).resolve().parent.parent


def test_an_unbuilt_firmware_is_one_line_and_exit_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(hil, "missing_tools", list)
    monkeypatch.setattr(hil, "DEFAULT_ELF", tmp_path / "build" / "roverd.elf")
    monkeypatch.chdir(hil.FIRMWARE_DIR.parent)
    assert cli.main(["run", "--sim", "--hil", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err == "roverd run: --hil needs the firmware and its simavr harness built: run `make -C firmware all hil`\n"


def test_missing_tools_are_one_line_and_exit_2(monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(hil, "missing_tools", lambda: ["simavr"])
    assert cli.main(["run", "--sim", "--hil", "--port", "0"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "roverd run: --hil needs simavr (installed by `make test` when run as root)"]


@pytest.mark.hil
def test_ctrl_c_under_hil_stops_in_stages_without_an_error() -> None:
    if problem := hil_bridge.unavailable():
        if os.environ.get("CI") == "true" and shutil.which("avr-gcc"):
            pytest.fail(problem)
        pytest.skip(problem)
    # A terminal's Ctrl-C: SIGINT to the whole foreground process group, the harness included.
    proc = subprocess.Popen([sys.executable, "-m", "roverd", "run", "--sim", "--hil", "--port", "0"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "event=arduino_connected" in line or "event=stopped" in line:
                break
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    log = "".join(lines) + out
    assert proc.returncode == 0, log
    assert "level=error" not in log and "Traceback" not in log, log
    assert "event=arduino_stop result=acknowledged" in log, log
