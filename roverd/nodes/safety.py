"""Safety state: the latched e-stop, the deadman flag and the obstacle hold, published on `safety/state`.

The e-stop is latched: once engaged it stays engaged until explicitly released, whatever else happens. The
drive node reads this object on every control period; the API engages and releases it.
"""

from __future__ import annotations

import logging
import math

from roverd.bus import Bus
from roverd.clock import MONOTONIC, Clock
from roverd.messages import SafetyState
from roverd.topics import SAFETY_STATE

log = logging.getLogger(__name__)


class Safety:
    """The rover's safety flags; every change is published at once, and the state again at 5 Hz."""

    def __init__(self, bus: Bus, clock: Clock = MONOTONIC) -> None:
        self._topic = bus.get(SAFETY_STATE)
        self._clock = clock
        self.estop = False
        self.deadman_expired = True  # nothing has commanded motion yet
        self.obstacle_hold = False
        # Monotonic time of the last e-stop release: a command stamped before it was given to a rover that
        # was then stopped, so it must never resume on release (the drive node and the state's mode void it).
        self.released_t = -math.inf

    def engage_estop(self, source: str) -> None:
        """Latch the e-stop: the motors stop until release_estop()."""
        if not self.estop:
            log.warning("event=estop_engaged source=%s", source)
        self.estop = True
        self.publish()

    def release_estop(self, source: str) -> None:
        """Release a latched e-stop; motion needs a command given after the release."""
        if self.estop:
            log.info("event=estop_released source=%s", source)
            self.released_t = self._clock.now()
        self.estop = False
        self.publish()

    def set_deadman_expired(self, expired: bool) -> None:
        """Set by the drive node when the teleop deadman runs out or a new command arrives."""
        if expired != self.deadman_expired:
            self.deadman_expired = expired
            self.publish()

    def set_obstacle_hold(self, hold: bool) -> None:
        """Set by the sonar safety check: forward motion is forbidden while True."""
        if hold != self.obstacle_hold:
            log.info("event=obstacle_hold hold=%s", hold)
            self.obstacle_hold = hold
            self.publish()

    def state(self) -> SafetyState:
        """The current flags as a message."""
        return SafetyState(t=self._clock.now(), estop=self.estop, deadman_expired=self.deadman_expired,
                           obstacle_hold=self.obstacle_hold)

    def publish(self) -> None:
        """Publish the current flags on safety/state."""
        self._topic.publish(self.state())

    async def run(self, period_s: float = 0.2) -> None:
        """Republish periodically so late subscribers and recordings always have the state."""
        while True:
            self.publish()
            await self._clock.sleep(period_s)
