"""The API app in-process over aiohttp's TestServer, with a runtime and a subscription to cmd/vel.

With `drive=True` the drive node runs as in the daemon, so the state document's mode is what it selected
(`drive/status`); without it nothing consumes cmd/vel and the mode stays idle.

The server runs on the daemon's own runner (roverd.api.http.make_runner: its protocol class, no access log, no
handler cancellation), so what a test sees on the socket and in the log is what the daemon does.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

import pytest
from aiohttp import web
from aiohttp.test_utils import BaseRunner, TestClient, TestServer

from roverd.api.http import make_runner
from roverd.api.server import create_app
from roverd.bus import Bus, Subscription
from roverd.config import Config, parse
from roverd.messages import CmdVel
from roverd.nodes.drive import DriveNode
from roverd.nodes.safety import Safety
from roverd.runtime import Runtime
from roverd.topics import CMD_VEL


class DaemonTestServer(TestServer):
    """TestServer on the daemon's runner instead of a plain AppRunner."""

    async def _make_runner(self, **kwargs: Any) -> BaseRunner:
        kwargs.pop("handler_cancellation", None)  # make_runner decides, as for the daemon
        return make_runner(self.app, **kwargs)


@dataclass
class Rig:
    client: TestClient[web.Request, web.Application]
    app: web.Application
    bus: Bus
    runtime: Runtime
    cmds: Subscription[CmdVel]
    drive: DriveNode | None


async def make_rig(token: str, config: Config | None = None, drive: bool = False) -> AsyncIterator[Rig]:
    """One app on a fresh bus with safety (and the drive node if `drive`); config defaults to just the token."""
    cfg = config or parse({"api": {"token": token}})
    bus = Bus()
    rt = Runtime(config=cfg, bus=bus, token=token)
    rt.safety = Safety(bus)
    cmds = bus.get(CMD_VEL).subscribe("test", policy="all", maxlen=10_000)
    node = DriveNode(bus, cfg, rt.safety, rt) if drive else None
    drive_task = asyncio.create_task(node.run(), name="rig_drive") if node is not None else None
    app = create_app(bus, cfg, rt)
    try:
        async with TestClient(DaemonTestServer(app)) as client:
            yield Rig(client, app, bus, rt, cmds, node)
    finally:
        if drive_task is not None:
            drive_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await drive_task
        if node is not None:
            node.close()


def rig_fixture(token: str) -> Any:
    """A pytest fixture: a fresh rig with `token` for each test (`rig = rig_fixture(TOKEN)` in a test module)."""

    @pytest.fixture
    async def rig() -> AsyncIterator[Rig]:
        async for r in make_rig(token):
            yield r

    return rig
