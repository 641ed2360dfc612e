"""Progress of long offline work: a bar redrawn in place on a terminal, a line every 10 % anywhere else."""

from __future__ import annotations

import logging
import sys
import time
from typing import IO

BAR_CHARS = 30
LINE_STEP_PCT = 10  # a log file or a CI job wants a few lines, not a redraw per percent
REDRAW_S = 0.1


def shown_at(level: str | None) -> bool:
    """Whether progress is shown at this --log-level (None: the default, info): quiet from warning up."""
    return level in (None, "debug", "info")


class _AroundBar:
    """A log handler's stream while a bar is shown: each log line replaces the bar, which is redrawn below it."""

    def __init__(self, out: IO[str], bar: Progress) -> None:
        self.out = out
        self.bar = bar

    def write(self, text: str) -> int:
        self.out.write("\r\x1b[K" + text)  # StreamHandler writes one record (and its newline) per call
        if text.endswith("\n"):
            self.bar.redraw()
        return len(text)

    def flush(self) -> None:
        self.out.flush()


class Progress:
    """Reports done/total of one job to a stream (default stderr); update() is cheap enough to call per step."""

    def __init__(self, label: str, total: float, unit: str = "", out: IO[str] | None = None,
                 enabled: bool = True) -> None:
        self.label = label
        self.total = max(float(total), 1e-12)
        self.unit = unit
        self.out = sys.stderr if out is None else out
        self.enabled = enabled
        self.tty = enabled and self.out.isatty()
        self._next = 0.0  # the next `done` worth a look: below it update() returns at once
        self._shown_pct = -1
        self._drawn_at = 0.0
        self._done = 0.0
        self._closed = False
        self._wrapped: list[tuple[logging.StreamHandler[IO[str]], IO[str]]] = []
        if self.tty:
            for handler in logging.getLogger().handlers:
                if isinstance(handler, logging.StreamHandler) and handler.stream is self.out:
                    old = handler.setStream(_AroundBar(self.out, self))
                    if old is not None:
                        self._wrapped.append((handler, old))

    def update(self, done: float) -> None:
        """Record that `done` (in the job's unit, of `total`) is finished."""
        if not self.enabled or done < self._next:
            return
        pct = min(100, int(100.0 * done / self.total))
        if self.tty:
            now = time.monotonic()
            if pct != self._shown_pct and (now - self._drawn_at >= REDRAW_S or pct == 100):
                self._drawn_at = now
                self._draw(pct, done)
            self._next = self.total * (pct + 1) / 100.0
            return
        step = pct - pct % LINE_STEP_PCT
        if step > self._shown_pct:
            self._shown_pct = step
            print(f"{self.label}: {step}%{self._amount(done)}", file=self.out, flush=True)
        self._next = self.total * (step + LINE_STEP_PCT) / 100.0

    def _amount(self, done: float) -> str:
        return f" ({done:.0f} of {self.total:.0f}{self.unit})" if self.unit else ""

    def redraw(self) -> None:
        """Draw the bar again as it was (after something else wrote to the terminal)."""
        if self._shown_pct >= 0 and not self._closed:
            self._draw(self._shown_pct, self._done)

    def _draw(self, pct: int, done: float) -> None:
        self._shown_pct = pct
        self._done = done
        filled = BAR_CHARS * pct // 100
        bar = "#" * filled + "-" * (BAR_CHARS - filled)
        self.out.write(f"\r{self.label} [{bar}] {pct:3d}%{self._amount(min(done, self.total))}")
        self.out.flush()

    def close(self) -> None:
        """Finish: the bar at 100 % and its line ended, or the 100 % line (safe to call twice)."""
        if self._closed or not self.enabled:
            return
        if self.tty:
            self._draw(100, self.total)
            self.out.write("\n")
            self.out.flush()
            for handler, old in self._wrapped:
                handler.setStream(old)
        elif self._shown_pct < 100:
            self._shown_pct = 100
            print(f"{self.label}: 100%{self._amount(self.total)}", file=self.out, flush=True)
        self._closed = True
