"""The API app in-process over aiohttp's TestServer, with a runtime and a subscription to cmd/vel.

The server runs on the daemon's own runner (roverd.api.http.make_runner: its protocol class, no access log, no
handler cancellation), so what a test sees on the socket and in the log is what the daemon does.
"""

from __future__ import annotations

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


async def make_rig(token: str, config: Config | None = None) -> AsyncIterator[Rig]:
    """One app on a fresh bus with safety; config defaults to just the token."""
    cfg = config or parse({"api": {"token": token}})
    bus = Bus()
    rt = Runtime(config=cfg, bus=bus, token=token)
    rt.safety = Safety(bus)
    cmds = bus.get(CMD_VEL).subscribe("test", policy="all", maxlen=10_000)
    app = create_app(bus, cfg, rt)
    async with TestClient(DaemonTestServer(app)) as client:
        yield Rig(client, app, bus, rt, cmds)


def rig_fixture(token: str) -> Any:
    """A pytest fixture: a fresh rig with `token` for each test (`rig = rig_fixture(TOKEN)` in a test module)."""

    @pytest.fixture
    async def rig() -> AsyncIterator[Rig]:
        async for r in make_rig(token):
            yield r

    return rig
