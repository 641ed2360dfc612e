"""Run a real Daemon with test-only misbehaviour added from outside, to exercise the lifecycle.

usage: python -m tests.helpers.daemon_harness [stall-stop] [block-loop] [crash-node]
"""

from __future__ import annotations

import asyncio
import sys
import time

from roverd import config, logs
from roverd.app import Daemon
from roverd.host import RunOptions


async def main(modes: list[str]) -> int:
    overrides = {"api.port": 0}
    if "stall-stop" in modes:
        overrides["shutdown.stop_motors_timeout_s"] = 60.0
    cfg = config.load(None, overrides=overrides)
    logs.setup("info")
    daemon = Daemon(cfg, RunOptions(sim=False, serial=None))

    if "stall-stop" in modes:

        async def stalled_stop() -> None:
            print("harness: stop stage stalled", flush=True)
            await asyncio.sleep(3600)

        daemon.add_hook("stop_motors", "stalled_arduino", stalled_stop)

    if "block-loop" in modes:

        async def blocker() -> None:
            await asyncio.sleep(1.5)
            print("harness: blocking loop", flush=True)
            time.sleep(3.0)  # noqa: ASYNC251 - the point: block the event loop
            print("harness: unblocked", flush=True)
            await asyncio.sleep(3600)

        daemon.add_service("blocker", blocker, restart=False)

    if "crash-node" in modes:

        async def crasher() -> None:
            await asyncio.sleep(0.05)
            raise RuntimeError("node bug")

        daemon.add_service("crasher", crasher)

    return await daemon.run()


if __name__ == "__main__":
    raise SystemExit(asyncio.run(main(sys.argv[1:])))
