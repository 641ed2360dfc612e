"""What assembly needs of the process that runs it: `ServiceHost`, `RunOptions` (what to connect, which clock),
and `ServiceGroup`, the ServiceHost of a tool that runs the components around one job of its own.

`wiring.build` and `sim.service.start_simulator` take a ServiceHost, not the Daemon, so the components and
the simulator can be assembled by anything that owns services and stop hooks (the daemon, a test, a tool).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable, Coroutine, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from roverd.clock import MONOTONIC, Clock
from roverd.config import ShutdownConfig

log = logging.getLogger(__name__)

Hook = Callable[[], Awaitable[None]]
T = TypeVar("T")
STAGES = ("refuse", "stop_motors", "close_websockets", "cancel", "close_ports")


class ServiceHost(Protocol):
    """Owns long-lived coroutines and runs hooks at the named stop stages."""

    def add_service(self, name: str, factory: Callable[[], Awaitable[None]], restart: bool = True) -> None:
        """Own a long-lived coroutine (restarted on crash when restart is True)."""

    def add_hook(self, stage: str, name: str, hook: Hook) -> None:
        """Run hook during the named stop stage."""


@dataclass(frozen=True)
class RunOptions:
    """How `roverd run` was asked to connect (simulator or serial device, phones, recording) and on which clock."""

    sim: bool = True
    serial: str | None = None
    phone_urls: tuple[str, ...] = ()
    record: str | None = None
    hil: bool = False
    clock: Clock = MONOTONIC  # what every component reads the time from (a VirtualClock: virtual time)


class ServiceFailed(RuntimeError):
    """A service of a ServiceGroup crashed (or ended) while the job still needed it."""


class ServiceGroup:
    """Runs the services next to one job and stops them in the daemon's stages when the job ends.

    Unlike the daemon it restarts nothing: a tool's job (a calibration, a measurement) is only worth its
    result if every component ran throughout, so a crashed service ends the job with ServiceFailed. Services in
    `disabled` are not started at all (`calibrate pid` drives the motors itself, without the drive node).
    """

    def __init__(self, shutdown: ShutdownConfig, clock: Clock = MONOTONIC, disabled: Sequence[str] = ()) -> None:
        self.shutdown = shutdown
        self.clock = clock
        self.disabled = frozenset(disabled)
        self.services: list[tuple[str, Callable[[], Awaitable[None]], bool]] = []
        self.hooks: dict[str, list[tuple[str, Hook]]] = {stage: [] for stage in STAGES}

    def add_service(self, name: str, factory: Callable[[], Awaitable[None]], restart: bool = True) -> None:
        """Own a long-lived coroutine, started by run() (not when its name is disabled)."""
        if name in self.disabled:
            log.info("event=service_disabled service=%s", name)
            return
        self.services.append((name, factory, restart))

    def add_hook(self, stage: str, name: str, hook: Hook) -> None:
        """Run hook during the named stop stage (see STAGES)."""
        if stage not in self.hooks:
            raise ValueError(f"unknown stage {stage!r}; stages are {', '.join(STAGES)}")
        self.hooks[stage].append((name, hook))

    async def run(self, job: Coroutine[Any, Any, T]) -> T:
        """Start every service, await job, stop in stages (motors first); job's result, or its exception."""
        tasks = {asyncio.create_task(_awaited(factory), name=name): (name, restart)
                 for name, factory, restart in self.services}
        job_task = asyncio.create_task(job, name="job")
        try:
            pending: set[asyncio.Task[Any]] = {job_task, *tasks}
            while not job_task.done():
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for task in done - {job_task}:
                    name, restart = tasks[task]
                    if task.cancelled() or (task.exception() is None and not restart):
                        continue  # a one-shot service that finished its work
                    job_task.cancel()
                    await asyncio.gather(job_task, return_exceptions=True)
                    raise ServiceFailed(f"service {name} {'crashed' if task.exception() else 'ended'}") \
                        from task.exception()
            return job_task.result()
        finally:
            if not job_task.done():
                job_task.cancel()
                await asyncio.gather(job_task, return_exceptions=True)
            await self._stop(list(tasks))

    async def _stop(self, tasks: list[asyncio.Task[None]]) -> None:
        for stage in STAGES:
            limit_s = getattr(self.shutdown, f"{stage}_timeout_s")
            if stage == "cancel":
                for task in tasks:
                    task.cancel()
                if tasks:
                    _, still = await asyncio.wait(tasks, timeout=limit_s)
                    if still:
                        log.warning("event=stop_stage_timeout stage=cancel still_running=%s",
                                    ",".join(sorted(t.get_name() for t in still)))
                continue
            hooks = [(name, asyncio.ensure_future(hook())) for name, hook in self.hooks[stage]]
            if not hooks:
                continue
            done, still = await asyncio.wait([f for _, f in hooks], timeout=limit_s)
            for name, fut in hooks:
                if fut in still:
                    log.warning("event=stop_stage_timeout stage=%s hook=%s timeout_s=%.2f", stage, name, limit_s)
                    fut.cancel()
                elif not fut.cancelled() and fut.exception() is not None:
                    log.error("event=stop_hook_failed stage=%s hook=%s error=%r", stage, name, fut.exception())
            if still:
                await asyncio.wait(still, timeout=0.1)


async def _awaited(factory: Callable[[], Awaitable[None]]) -> None:
    await factory()
