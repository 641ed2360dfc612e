"""Releasing the e-stop leaves the rover stopped until a command given after the release, over HTTP and WebSocket.

The real daemon against its simulator: the drive node, the API and the state document together.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import aiohttp
import pytest

from tests.daemon import DaemonProcess

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def daemon() -> Iterator[DaemonProcess]:
    with DaemonProcess(["-m", "roverd", "run", "--port", "0"]) as d:
        d.url()
        d.wait_for(r"event=arduino_connected")
        yield d


async def _state(http: aiohttp.ClientSession, url: str, token: str) -> dict[str, Any]:
    async with http.get(f"{url}api/state", headers={"Authorization": f"Bearer {token}"}) as resp:
        assert resp.status == 200
        doc: dict[str, Any] = await resp.json()
        return doc


def _still(doc: dict[str, Any]) -> bool:
    wheels = doc["wheels"]
    return all(wheels[s]["target_mps"] == 0.0 and wheels[s]["command"] == 0.0 for s in ("left", "right"))


async def _check_release(http: aiohttp.ClientSession, url: str, token: str,
                         cmd: Callable[[float], Awaitable[None]], estop: Callable[[bool], Awaitable[None]]) -> None:
    for _ in range(5):  # drive: the target ramps towards 0.3 m/s
        await cmd(0.3)
        await asyncio.sleep(0.05)
    assert (await _state(http, url, token))["wheels"]["left"]["target_mps"] > 0.05
    await estop(True)
    await estop(False)
    # The old command is 0.05 s old at the release: inside its 0.5 s deadman. Watch the rover for 0.6 s.
    docs = []
    for _ in range(12):
        await asyncio.sleep(0.05)
        docs.append(await _state(http, url, token))
    assert all(_still(d) for d in docs), [d["wheels"] for d in docs if not _still(d)]
    assert {d["mode"] for d in docs} == {"idle"}
    await cmd(0.3)  # a command after the release moves the rover again
    await asyncio.sleep(0.1)
    assert (await _state(http, url, token))["wheels"]["left"]["target_mps"] > 0.0
    await cmd(0.0)
    await asyncio.sleep(0.3)


async def test_release_over_http_does_not_resume_the_old_command(daemon: DaemonProcess) -> None:
    url, token = daemon.url(), daemon.token()
    auth = {"Authorization": f"Bearer {token}"}
    async with aiohttp.ClientSession() as http:

        async def cmd(v: float) -> None:
            async with http.post(f"{url}api/cmd_vel", json={"linear": v, "angular": 0.0}, headers=auth) as r:
                assert r.status == 200

        async def estop(engaged: bool) -> None:
            async with http.post(f"{url}api/estop", json={"engaged": engaged}, headers=auth) as r:
                assert r.status == 200

        for _ in range(3):
            await _check_release(http, url, token, cmd, estop)


async def test_release_over_websocket_does_not_resume_the_old_command(daemon: DaemonProcess) -> None:
    url, token = daemon.url(), daemon.token()
    async with aiohttp.ClientSession() as http, http.ws_connect(
            f"{url.replace('http', 'ws', 1)}api/ws?token={token}", origin=url.rstrip("/")) as ws:

        async def cmd(v: float) -> None:
            await ws.send_json({"type": "cmd_vel", "linear": v, "angular": 0.0})

        async def estop(engaged: bool) -> None:
            await ws.send_json({"type": "estop", "engaged": engaged})

        async def drain() -> None:
            async for _ in ws:  # state messages; the test reads the state over HTTP
                pass

        reader = asyncio.create_task(drain())
        try:
            for _ in range(3):
                await _check_release(http, url, token, cmd, estop)
        finally:
            reader.cancel()
            await asyncio.gather(reader, return_exceptions=True)
