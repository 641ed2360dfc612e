"""The daemon's lifecycle: build everything from the config, run it in one TaskGroup, stop in stages.

Stop order matters for safety. A stop (first SIGTERM/SIGINT, or a node that keeps crashing) goes:

1. refuse   - new motion commands are refused (the API answers 503, the drive node forces zero);
2. stop_motors - zero wheel speed is commanded and we wait, bounded, for the Arduino to acknowledge it;
3. close_websockets - clients get GOING_AWAY;
4. cancel   - every remaining task is cancelled;
5. close_ports - serial ports and sockets are closed.

Each stage has a timeout and logs what was still running when it expired. After the first signal the default
handlers are restored, so a second signal ends the process at once even if a stage hangs.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from aiohttp import web

from roverd import apitoken, qr, wiring
from roverd.api.http import make_runner
from roverd.api.server import create_app
from roverd.bus import Bus
from roverd.config import Config
from roverd.host import STAGES, Hook, RunOptions
from roverd.notify import Notifier
from roverd.runtime import Runtime

log = logging.getLogger(__name__)


class FatalError(Exception):
    """A node failed too often; the daemon stops the motors and exits non-zero so systemd restarts it."""


@dataclass
class Service:
    """A long-lived coroutine owned by the daemon; restarted with backoff when it crashes."""

    name: str
    factory: Callable[[], Awaitable[None]]
    restart: bool = True
    failures: list[float] = field(default_factory=list)


class Daemon:
    """One roverd process: bus, runtime state, services, HTTP server and the staged stop."""

    MAX_FAILURES = 5
    FAILURE_WINDOW_S = 30.0
    BACKOFF_MAX_S = 5.0

    def __init__(self, config: Config, options: RunOptions | None = None, bus: Bus | None = None) -> None:
        self.config = config
        self.options = options or RunOptions()
        self.bus = bus or Bus()
        self.clock = self.options.clock
        self.runtime = Runtime(config=config, bus=self.bus, clock=self.clock)
        self.runtime.token = apitoken.resolve(config)
        self.notifier = Notifier()
        self.services: list[Service] = []
        self.hooks: dict[str, list[tuple[str, Hook]]] = {stage: [] for stage in STAGES}
        self.exit_code = 0
        self.url: str | None = None
        self._stop = asyncio.Event()
        self._runner: web.AppRunner | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._signals_installed: list[int] = []
        self.components: wiring.Components | None = None  # what run() built

    # -- building --

    def add_service(self, name: str, factory: Callable[[], Awaitable[None]], restart: bool = True) -> None:
        """Own a long-lived coroutine: started with the daemon, restarted on crash, cancelled on stop."""
        self.services.append(Service(name, factory, restart))

    def add_hook(self, stage: str, name: str, hook: Hook) -> None:
        """Run hook during the named stop stage (see STAGES)."""
        if stage not in self.hooks:
            raise ValueError(f"unknown stage {stage!r}; stages are {', '.join(STAGES)}")
        self.hooks[stage].append((name, hook))

    def request_stop(self, reason: str) -> None:
        """Begin the staged stop (idempotent)."""
        if not self._stop.is_set():
            log.info("event=stop_requested reason=%s", reason)
            self._stop.set()

    # -- running --

    async def run(self) -> int:
        """Run until stopped; returns the process exit code."""
        self._install_signals()
        try:
            self.components = wiring.build(self, self.bus, self.config, self.runtime, self.options)
            async with asyncio.TaskGroup() as tg:
                for service in self.services:
                    self._tasks.append(tg.create_task(self._supervise(service), name=service.name))
                self._tasks.append(tg.create_task(self._run_loop_monitor(), name="loop_monitor"))
                if self.notifier.watchdog_s:
                    self._tasks.append(tg.create_task(self._run_watchdog(), name="watchdog"))
                await self._start_http()
                if self.config.mdns.advertise:
                    self._tasks.append(tg.create_task(self._supervise(self._mdns_service()), name="mdns"))
                # Everything built so far lives as long as the daemon: move it out of the collector's sight,
                # so a full collection (tens of ms over the imported libraries' objects) cannot stall the
                # control loop later. (No gc.collect() first: that would be the very pause we avoid.)
                gc.freeze()
                self.notifier.ready(f"serving {self.url}")
                await self._stop.wait()
                self.notifier.stopping()
                await self._stop_in_stages()
        finally:
            self._remove_signals()
            self.notifier.close()
        log.info("event=stopped exit_code=%d", self.exit_code)
        return self.exit_code

    async def _start_http(self) -> None:
        app = create_app(self.bus, self.config, self.runtime)
        self._runner = make_runner(app, shutdown_timeout=0.5)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.config.api.host, self.config.api.port)
        await site.start()
        host, port = self._runner.addresses[0][:2]
        self.url = f"http://{host}:{port}/"
        # The only place the token is ever logged: the link a user opens to drive. The QR code of the same link
        # goes to a terminal only, never to a journal.
        log.info("event=serving url=%s#token=%s", self.url, self.runtime.token)
        qr.print_if_terminal(host, port, self.runtime.token)
        self.add_hook("close_websockets", "http_shutdown", self._runner.shutdown)
        self.add_hook("close_ports", "http_cleanup", self._runner.cleanup)

    def _mdns_service(self) -> Service:
        """The mDNS advertisement of the page, once the server listens (it knows its port then)."""
        from roverd import __version__, mdns

        assert self._runner is not None
        port = int(self._runner.addresses[0][1])
        return Service("mdns", lambda: mdns.run_advertiser(self.config.mdns, self.config.api.host, port, __version__),
                       restart=False)

    async def _supervise(self, service: Service) -> None:
        """Run one service, restarting it with exponential backoff; too many failures are fatal."""
        attempt = 0
        while True:
            try:
                await service.factory()
                if not service.restart or self._stop.is_set():
                    return
                log.warning("event=service_returned service=%s", service.name)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("event=service_crashed service=%s", service.name)
                if not service.restart:
                    self.exit_code = 1
                    self.request_stop(f"{service.name}_failed")
                    return
            now = self.clock.now()
            service.failures = [t for t in service.failures if now - t < self.FAILURE_WINDOW_S] + [now]
            self.runtime.node_restarts[service.name] = self.runtime.node_restarts.get(service.name, 0) + 1
            if len(service.failures) >= self.MAX_FAILURES:
                log.error(
                    "event=service_failing service=%s failures=%d window_s=%.0f action=stop",
                    service.name,
                    len(service.failures),
                    self.FAILURE_WINDOW_S,
                )
                self.exit_code = 1
                self.request_stop(f"{service.name}_keeps_failing")
                return
            delay = min(0.1 * 2**attempt, self.BACKOFF_MAX_S)
            attempt += 1
            log.info("event=service_restart service=%s delay_s=%.1f", service.name, delay)
            await self.clock.sleep(delay)

    async def _run_loop_monitor(self, period_s: float = 0.05) -> None:
        """Measure event-loop lag: how late a short sleep wakes up (a blocked loop shows here)."""
        clock = self.clock
        worst = 0.0
        while True:
            start = clock.now()
            await clock.sleep(period_s)
            lag = max(0.0, clock.now() - start - period_s)
            worst = max(lag, worst * 0.9)  # decays over about a second
            self.runtime.loop_lag_s = worst

    def healthy(self) -> bool:
        """True when the loop is responsive and no service is in a crash loop."""
        crash_looping = any(len(s.failures) >= self.MAX_FAILURES - 1 for s in self.services)
        return self.runtime.loop_lag_s < 0.25 and not crash_looping and not self._stop.is_set()

    async def _run_watchdog(self) -> None:
        """Pet systemd's watchdog at half its period, only while healthy: a stuck loop is never petted."""
        assert self.notifier.watchdog_s is not None
        interval = self.notifier.watchdog_s / 2
        while True:
            await asyncio.sleep(interval)
            if self.healthy():
                self.notifier.watchdog()
            else:
                log.warning("event=watchdog_withheld loop_lag_s=%.3f", self.runtime.loop_lag_s)

    async def _stop_in_stages(self) -> None:
        self.runtime.accepting_commands = False
        timeouts = self.config.shutdown
        for stage in STAGES:
            timeout = getattr(timeouts, f"{stage}_timeout_s")
            started = self.clock.now()
            if stage == "cancel":
                await self._cancel_tasks(timeout)
            else:
                await self._run_hooks(stage, timeout)
            log.info("event=stop_stage stage=%s took_s=%.3f", stage, self.clock.now() - started)

    async def _run_hooks(self, stage: str, limit_s: float) -> None:
        hooks = self.hooks[stage]
        if not hooks:
            return
        pending = {asyncio.ensure_future(hook()): name for name, hook in hooks}
        done, still = await asyncio.wait(pending, timeout=limit_s)
        for fut in done:
            if not fut.cancelled() and fut.exception() is not None:
                log.error("event=stop_hook_failed stage=%s hook=%s error=%r", stage, pending[fut], fut.exception())
        if still:
            log.warning(
                "event=stop_stage_timeout stage=%s timeout_s=%.2f still_running=%s",
                stage,
                limit_s,
                ",".join(sorted(pending[f] for f in still)),
            )
            for fut in still:
                fut.cancel()
            await asyncio.wait(still, timeout=0.1)

    async def _cancel_tasks(self, limit_s: float) -> None:
        running = [t for t in self._tasks if not t.done()]
        for task in running:
            task.cancel()
        if running:
            _, still = await asyncio.wait(running, timeout=limit_s)
            if still:
                log.warning(
                    "event=stop_stage_timeout stage=cancel still_running=%s",
                    ",".join(sorted(t.get_name() for t in still)),
                )

    # -- signals --

    def _install_signals(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self._on_signal, sig)
                self._signals_installed.append(sig)

    def _on_signal(self, sig: int) -> None:
        log.info("event=signal signal=%s action=graceful_stop", signal.Signals(sig).name)
        # A second signal must work even if a stage hangs: give both signals back their default action.
        self._remove_signals()
        self.request_stop(signal.Signals(sig).name.lower())

    def _remove_signals(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in self._signals_installed:
            with contextlib.suppress(Exception):
                loop.remove_signal_handler(sig)
            signal.signal(sig, signal.SIG_DFL)
        self._signals_installed.clear()
