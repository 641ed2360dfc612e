"""Shared run-time state of one daemon that the API reads: link health and lifecycle flags.

Links write their own entry in `links`; the API and /metrics read it. Everything else travels on the bus.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from roverd.bus import Bus
from roverd.config import Config


@dataclass
class Runtime:
    """What the HTTP layer needs to know about the running daemon besides the bus."""

    config: Config
    bus: Bus
    started_at: float = field(default_factory=time.monotonic)
    links: dict[str, dict[str, Any]] = field(default_factory=dict)
    token: str = ""
    accepting_commands: bool = True
    loop_lag_s: float = 0.0
    node_restarts: dict[str, int] = field(default_factory=dict)

    def uptime_s(self) -> float:
        """Seconds since the daemon started."""
        return time.monotonic() - self.started_at
