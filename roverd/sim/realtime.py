"""Step a SimRover against the host's clock (times a speed factor) and hand each step to the interfaces.

The simulated Arduino and phone attach step hooks; after every physics step each hook gets the readings that
fell due, so all of them share one simulated clock. The host's clock is the daemon's (`roverd.clock`): the
monotonic wall clock live, virtual time in headless runs and tests. Simulated time never runs ahead of it
(x speed); if the machine falls behind it catches up in bounded bursts instead of stalling the event loop.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from roverd.clock import MONOTONIC, Clock
from roverd.sim.rover import SimRover
from roverd.sim.sensors import SensorReading

log = logging.getLogger(__name__)

StepHook = Callable[[float, list[SensorReading]], None]


class RealTimeRunner:
    """Owns the stepping of one SimRover; `run()` is the long-lived coroutine (cancel it to stop)."""

    def __init__(
        self,
        rover: SimRover,
        speed: float = 1.0,
        tick_s: float = 0.005,
        max_burst_s: float = 0.05,  # 10 physics steps: a catch-up never holds the daemon's loop for long
        follow: Callable[[], float] | None = None,
        clock: Clock = MONOTONIC,
    ) -> None:
        """clock: the host's clock, followed x speed; follow: an external simulated clock (s) to follow instead
        (HIL: simavr's)."""
        if speed <= 0:
            raise ValueError("speed must be > 0")
        self.follow = follow
        self.clock = clock
        self.rover = rover
        self.speed = speed
        self.tick_s = tick_s  # wall-clock wake-up period
        self.max_burst_s = max_burst_s  # most simulated time stepped in one wake-up
        self.behind_s = 0.0  # simulated time dropped because the machine could not keep up
        self._hooks: list[StepHook] = []

    def add_hook(self, hook: StepHook) -> Callable[[], None]:
        """Call hook(t_s, readings) after every physics step; returns the function that removes it."""
        self._hooks.append(hook)

        def remove() -> None:
            if hook in self._hooks:
                self._hooks.remove(hook)

        return remove

    def step(self) -> None:
        """One physics step, dispatched to the hooks (a failing hook is logged, the others still run)."""
        readings = self.rover.step()
        t = self.rover.t_s
        for hook in tuple(self._hooks):
            try:
                hook(t, readings)
            except Exception:
                log.exception("event=sim_hook_failed hook=%r", hook)

    def advance_to(self, t_s: float) -> int:
        """Step until simulated time reaches t_s (s); returns the number of steps."""
        n = 0
        dt = self.rover.dt_s
        while self.rover.t_s + 0.5 * dt <= t_s:
            self.step()
            n += 1
        return n

    def _now_s(self) -> float:
        if self.follow is not None:
            return self.follow()
        return self.clock.now() * self.speed

    async def run(self) -> None:
        """Step in real time x speed (or after the external clock) forever."""
        start = self._now_s()
        sim0 = self.rover.t_s - self.behind_s
        while True:
            target = sim0 + (self._now_s() - start) - self.behind_s
            if target - self.rover.t_s > self.max_burst_s:
                # Too far behind (a stalled loop, a slow machine): skip ahead in the wall-clock mapping.
                self.behind_s += target - self.rover.t_s - self.max_burst_s
                target = self.rover.t_s + self.max_burst_s
            self.advance_to(target)
            await self.clock.sleep(self.tick_s)
