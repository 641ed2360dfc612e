"""Shared run-time state of one daemon that the API reads: lifecycle flags and the safety node it commands.

Facts about the rover travel on the bus: link health on `link/*`, what the drive node selected on
`drive/status`, the safety flags on `safety/state`; the state document, /api/health and /metrics read those.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from roverd.bus import Bus
from roverd.clock import MONOTONIC, Clock
from roverd.config import Config

if TYPE_CHECKING:
    from roverd.nodes.safety import Safety
    from roverd.record.writer import Recorder


@dataclass
class Runtime:
    """What the HTTP layer needs to know about the running daemon besides the bus."""

    config: Config
    bus: Bus
    clock: Clock = MONOTONIC  # the daemon's one clock: monotonic live, virtual in headless runs and tests
    started_at: float = math.nan  # clock time at start (set from the clock when not given)
    token: str = ""
    accepting_commands: bool = True
    loop_lag_s: float = 0.0
    node_restarts: dict[str, int] = field(default_factory=dict)
    safety: Safety | None = None
    recorder: Recorder | None = None

    def __post_init__(self) -> None:
        if math.isnan(self.started_at):
            self.started_at = self.clock.now()

    def uptime_s(self) -> float:
        """Seconds since the daemon started."""
        return self.clock.now() - self.started_at
