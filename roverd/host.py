"""What assembly needs of the process that runs it: `ServiceHost`, and `RunOptions` (what to connect).

`wiring.build` and `sim.service.start_simulator` take a ServiceHost, not the Daemon, so the components and
the simulator can be assembled by anything that owns services and stop hooks (the daemon, a test, a tool).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol

Hook = Callable[[], Awaitable[None]]


class ServiceHost(Protocol):
    """Owns long-lived coroutines and runs hooks at the named stop stages."""

    def add_service(self, name: str, factory: Callable[[], Awaitable[None]], restart: bool = True) -> None:
        """Own a long-lived coroutine (restarted on crash when restart is True)."""

    def add_hook(self, stage: str, name: str, hook: Hook) -> None:
        """Run hook during the named stop stage."""


@dataclass(frozen=True)
class RunOptions:
    """How `roverd run` was asked to connect: the built-in simulator or a serial device, phones, recording."""

    sim: bool = True
    serial: str | None = None
    phone_urls: tuple[str, ...] = ()
    record: str | None = None
    hil: bool = False
