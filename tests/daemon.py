"""Start the real daemon as a subprocess and read its log lines (used by integration tests)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


class DaemonProcess:
    """A roverd process whose stderr lines are collected in a thread; `wait_for` finds a line by regex."""

    def __init__(self, argv: Sequence[str], env: dict[str, str] | None = None) -> None:
        full_env = dict(os.environ)
        full_env.pop("NOTIFY_SOCKET", None)
        full_env.pop("WATCHDOG_USEC", None)
        full_env["PYTHONUNBUFFERED"] = "1"
        full_env.update(env or {})
        self.proc = subprocess.Popen(
            [sys.executable, *argv],
            cwd=ROOT,
            env=full_env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, pattern: str, timeout_s: float = 10.0) -> re.Match[str]:
        """The first log line matching pattern; raises AssertionError with the log on timeout."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    m = rx.search(line)
                    if m:
                        return m
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"no line matching {pattern!r}; log:\n" + "\n".join(self.lines[-60:]))
                self._cond.wait(min(remaining, 0.1))

    def url(self, timeout_s: float = 15.0) -> str:
        """The base URL the daemon logged (http://host:port/)."""
        return self.wait_for(r"event=serving url=(\S+?)#token=", timeout_s).group(1)

    def token(self) -> str:
        """The API token the daemon logged."""
        return self.wait_for(r"#token=(\S+)").group(1)

    def stop(self, timeout_s: float = 5.0) -> int:
        """Terminate (SIGTERM), waiting at most timeout_s before killing; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(2)
        return self.proc.returncode

    def __enter__(self) -> DaemonProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
