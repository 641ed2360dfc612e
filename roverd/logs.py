"""Logging: one line per event in key=value form; no timestamps under journald, which adds its own."""

from __future__ import annotations

import logging
import os
import sys


class KeyValueFormatter(logging.Formatter):
    """`[time ]level=... logger=... <message>`; messages are written as `event=name key=value ...`."""

    def __init__(self, timestamps: bool) -> None:
        super().__init__()
        self.timestamps = timestamps

    def format(self, record: logging.LogRecord) -> str:
        head = f"level={record.levelname.lower()} logger={record.name}"
        if self.timestamps:
            head = f"{self.formatTime(record, '%Y-%m-%dT%H:%M:%S')}.{int(record.msecs):03d} {head}"
        line = f"{head} {record.getMessage()}"
        if record.exc_info:
            # Keep the event on one line; the traceback follows indented so journald keeps it together.
            trace = self.formatException(record.exc_info).replace("\n", "\n    ")
            line = f"{line}\n    {trace}"
        return line


def setup(level: str = "info", stream: object = None) -> None:
    """Configure the root logger once for the daemon (idempotent)."""
    handler = logging.StreamHandler(stream or sys.stderr)  # type: ignore[arg-type]
    handler.setFormatter(KeyValueFormatter(timestamps="JOURNAL_STREAM" not in os.environ))
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_roverd", False):
            root.removeHandler(old)
    handler._roverd = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper())
    # aiohttp's access log is one line per request: too chatty at 20 Hz teleop.
    logging.getLogger("aiohttp.access").setLevel(logging.WARNING)
