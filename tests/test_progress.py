"""Long offline work shows progress: a bar on a terminal, percent lines in a pipe, nothing at --log-level warning."""

from __future__ import annotations

import io
import logging
import os
import re
import threading
from pathlib import Path

import pytest

from roverd import cli
from roverd.progress import Progress

PCT_LINE = re.compile(r"^recording spin: (\d+)% \(\d+ of \d+ s simulated\)$")


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_percent_lines_off_a_terminal() -> None:
    out = io.StringIO()
    bar = Progress("job", 200.0, unit=" s", out=out)
    for done in range(0, 201):
        bar.update(float(done))
    bar.close()
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines == [f"job: {p}% ({p * 2} of 200 s)" for p in range(0, 101, 10)]


def test_a_bar_redrawn_in_place_on_a_terminal() -> None:
    out = _Tty()
    bar = Progress("job", 10.0, out=out)
    for done in range(11):
        bar.update(float(done))
    bar.close()
    text = out.getvalue()
    assert text.startswith("\rjob [") and text.endswith("] 100%\n")
    assert text.count("\n") == 1
    assert "\rjob [" + "#" * 30 + "] 100%" in text


def test_disabled_is_silent() -> None:
    out = _Tty()
    bar = Progress("job", 10.0, out=out, enabled=False)
    bar.update(5.0)
    bar.close()
    assert out.getvalue() == ""


def test_sim_record_in_a_pipe_prints_percent_lines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["sim", "--scenario", "spin", "--record", str(tmp_path / "s.mcap")]) == 0
    err = capsys.readouterr().err
    pcts = [int(m.group(1)) for line in err.splitlines() if (m := PCT_LINE.match(line))]
    assert pcts == list(range(0, 101, 10)), err
    assert "\r" not in err


def test_sim_record_is_quiet_at_log_level_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["sim", "--scenario", "spin", "--record", str(tmp_path / "s.mcap"),
                     "--log-level", "warning"]) == 0
    assert "recording spin" not in capsys.readouterr().err


def test_sim_record_on_a_terminal_draws_a_bar(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    leader, follower = os.openpty()
    received: list[bytes] = []

    def drain() -> None:
        while True:
            try:
                chunk = os.read(leader, 4096)
            except OSError:  # EIO: the follower side is closed
                return
            if not chunk:
                return
            received.append(chunk)

    reader = threading.Thread(target=drain)
    reader.start()
    tty = os.fdopen(follower, "w", buffering=1, closefd=False)
    try:
        monkeypatch.setattr("sys.stderr", tty)
        assert cli.main(["sim", "--scenario", "spin", "--record", str(tmp_path / "s.mcap")]) == 0
        tty.flush()
    finally:
        monkeypatch.undo()
        tty.close()
        os.close(follower)
        reader.join(5)
        os.close(leader)
    text = b"".join(received).decode()
    assert "\rrecording spin [" in text
    assert re.search(r"\rrecording spin \[#{30}\] 100% \(\d+ of \d+ s simulated\)\r?\n", text), text
    assert not PCT_LINE.search(text.replace("\r", "\n"))  # no percent lines on a terminal


def test_replay_prints_percent_lines_and_is_quiet_at_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "s.mcap"
    assert cli.main(["sim", "--scenario", "spin", "--record", str(log), "--log-level", "warning"]) == 0
    capsys.readouterr()
    assert cli.main(["replay", str(log), "--fusion", "wheel"]) == 0
    err = capsys.readouterr().err
    pcts = [int(m.group(1)) for line in err.splitlines() if (m := re.match(r"^replay: (\d+)% \(", line))]
    assert pcts == list(range(0, 101, 10)), err
    assert cli.main(["replay", str(log), "--fusion", "wheel", "--log-level", "warning"]) == 0
    assert "replay:" not in capsys.readouterr().err


def test_a_log_line_during_the_bar_takes_its_place_and_the_bar_comes_back() -> None:
    out = _Tty()
    handler = logging.StreamHandler(out)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        bar = Progress("job", 10.0, out=out)
        bar.update(5.0)
        logging.getLogger("roverd.test").warning("event=something")
        bar.close()
        assert handler.stream is out
    finally:
        root.removeHandler(handler)
    text = out.getvalue()
    assert "\r\x1b[Kevent=something\n\rjob [" + "#" * 15 + "-" * 15 + "]  50%" in text
    assert text.endswith("] 100%\n")
