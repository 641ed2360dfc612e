"""Misuse of the API: no token, near-miss tokens, foreign Origins, CORS, vanished peers, and the token in logs.

tests/test_api.py covers the 401/403 basics on the app factory; this file covers what a stranger on the same
Wi-Fi or a dropped phone would do: every state-changing route (including ones added later) without the token,
Origins that only look like ours, a WebSocket peer that completes the upgrade and then goes silent (never closes,
never answers pings), and the real daemon's whole log searched for the token after driving it.
"""

from __future__ import annotations

import asyncio
import functools
import json
import os
import struct
import time
from collections.abc import Iterator
from typing import Any

import aiohttp
import pytest

from roverd.api.server import CLIENTS
from roverd.config import parse
from roverd.messages import CmdVel
from tests.daemon import DaemonProcess
from tests.helpers import api_rig
from tests.helpers.api_rig import Rig

TOKEN = "security-token-5d1c9e"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}


make_rig = functools.partial(api_rig.make_rig, TOKEN)
rig = api_rig.rig_fixture(TOKEN)


# --- raw WebSocket peer ----------------------------------------------------------------------------------


def ws_frame(text: str) -> bytes:
    """A masked client text frame (RFC 6455 requires clients to mask)."""
    payload = text.encode()
    mask = os.urandom(4)
    n = len(payload)
    if n < 126:
        head = struct.pack("!BB", 0x81, 0x80 | n)
    else:
        head = struct.pack("!BBH", 0x81, 0x80 | 126, n)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


class SilentPeer:
    """A TCP client that completes the WebSocket upgrade, may send frames, and then never reads or answers."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def connect(cls, host: str, port: int, token: str) -> SilentPeer:
        """Open a socket and upgrade it on /api/ws; asserts the server answered 101."""
        reader, writer = await asyncio.open_connection(host, port)
        key = "dGhlIHNhbXBsZSBub25jZQ=="
        writer.write(
            f"GET /api/ws?token={token} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
        )
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
        assert head.startswith(b"HTTP/1.1 101"), head
        return cls(reader, writer)

    async def send(self, msg: dict[str, Any]) -> None:
        """Send one JSON message."""
        self.writer.write(ws_frame(json.dumps(msg)))
        await self.writer.drain()

    def abandon(self) -> None:
        """Drop the socket without a close frame or FIN's courtesy (used at the end of a test)."""
        self.writer.transport.abort()


async def wait_until(pred: Any, timeout_s: float, period_s: float = 0.01) -> float:
    """Seconds until pred() is true; raises AssertionError after timeout_s."""
    start = time.monotonic()
    while not pred():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        await asyncio.sleep(period_s)
    return time.monotonic() - start


# --- the token ---------------------------------------------------------------------------------------------


async def test_every_state_changing_route_refuses_a_missing_token(rig: Rig) -> None:
    # Walk the router rather than a fixed list, so an endpoint added later without @requires_token fails here.
    unsafe = sorted({(r.method, r.resource.canonical) for r in rig.app.router.routes()
                     if r.method not in SAFE_METHODS and r.resource is not None})
    assert ("POST", "/api/cmd_vel") in unsafe and ("POST", "/api/estop") in unsafe
    bodies = [{"linear": 0.5, "angular": 0.0}, {"engaged": True}, {"recording": True}, {}]
    for method, path in unsafe:
        for headers in ({}, {"Authorization": f"Bearer {TOKEN[:-1]}"}, {"Authorization": f"Basic {TOKEN}"}):
            for body in bodies:
                resp = await rig.client.request(method, f"{path}?token={TOKEN}", json=body, headers=headers)
                assert resp.status == 401, (method, path, headers, body)
    assert rig.cmds.drain() == []
    assert rig.runtime.safety is not None and not rig.runtime.safety.estop


@pytest.mark.parametrize("supplied", [TOKEN[:-1], TOKEN + "x", TOKEN.upper(), "x" + TOKEN[1:], TOKEN[::-1], ""])
async def test_near_miss_tokens_are_refused(rig: Rig, supplied: str) -> None:
    resp = await rig.client.post("/api/cmd_vel", json={"linear": 0.3, "angular": 0.0},
                                 headers={"Authorization": f"Bearer {supplied}"})
    assert resp.status == 401
    with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
        await rig.client.ws_connect(f"/api/ws?token={supplied}")
    assert exc.value.status == 401
    assert rig.cmds.drain() == []


async def test_a_wrong_bearer_header_is_not_rescued_by_a_right_query_token(rig: Rig) -> None:
    with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
        await rig.client.ws_connect(f"/api/ws?token={TOKEN}", headers={"Authorization": "Bearer wrong"})
    assert exc.value.status == 401


# --- Origin and CORS ----------------------------------------------------------------------------------------


async def test_websocket_from_a_look_alike_origin_is_refused(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    c = rig.client
    host, port = c.host, int(c.port or 0)
    foreign = [
        "http://evil.example",
        "null",  # sandboxed iframes and file:// pages
        f"http://{host}:{port + 1}",  # same host, other port: another origin
        f"https://{host}:{port}",  # other scheme
        f"http://{host}:{port}.evil.example",
        f"http://{host}.evil.example:{port}",
        f"http://evil.example/http://{host}:{port}",
    ]
    for origin in foreign:
        with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
            await c.ws_connect(f"/api/ws?token={TOKEN}", headers={"Origin": origin, **AUTH})
        assert exc.value.status == 403, origin
    assert not rig.app[CLIENTS]
    assert TOKEN not in caplog.text  # the refusal is logged with the Origin, never with the token


async def test_a_configured_extra_origin_is_accepted_and_only_it() -> None:
    cfg = parse({"api": {"token": TOKEN, "allowed_origins": ["http://rover.local:8080"]}})
    async for rig in make_rig(cfg):
        ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}", headers={"Origin": "http://rover.local:8080"})
        assert (await ws.receive_json(timeout=2))["type"] == "state"
        await ws.close()
        with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
            await rig.client.ws_connect(f"/api/ws?token={TOKEN}", headers={"Origin": "http://rover.local:8081"})
        assert exc.value.status == 403


async def test_cors_is_off_by_default(rig: Rig) -> None:
    # A page on another origin must not be allowed to read or send anything, preflight or not.
    origin = {"Origin": "http://evil.example"}
    pre = await rig.client.options("/api/cmd_vel", headers={
        **origin, "Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization"})
    assert "Access-Control-Allow-Origin" not in pre.headers
    assert "Access-Control-Allow-Headers" not in pre.headers
    for resp in (await rig.client.get("/api/state", headers={**origin, **AUTH}),
                 await rig.client.get("/api/health", headers=origin)):
        assert resp.status == 200
        assert "Access-Control-Allow-Origin" not in resp.headers


# --- WebSocket heartbeat ---------------------------------------------------------------------------------


async def test_a_silent_peer_is_detected_by_the_heartbeat_and_its_teleop_zeroed(rig: Rig) -> None:
    c = rig.client
    peer = await SilentPeer.connect(str(c.host), int(c.port or 0), TOKEN)
    clients = rig.app[CLIENTS]
    await wait_until(lambda: len(clients) == 1, 2.0)
    await peer.send({"type": "cmd_vel", "linear": 0.4, "angular": 0.0})
    await wait_until(lambda: len(rig.cmds) >= 1, 2.0)
    silent_since = time.monotonic()
    [moving] = rig.cmds.drain()
    assert moving.linear_mps == 0.4
    # From here the peer neither reads, nor answers pings, nor closes: a phone whose Wi-Fi dropped.
    got: list[CmdVel] = []

    def zeroed() -> bool:
        got.extend(rig.cmds.drain())
        return any(cmd.linear_mps == 0.0 and cmd.angular_rps == 0.0 for cmd in got)

    await wait_until(zeroed, 3.0)
    detected_s = time.monotonic() - silent_since
    heartbeat_s = rig.runtime.config.api.ws_heartbeat_s
    # aiohttp pings after heartbeat_s of silence and gives up heartbeat_s / 2 later: 0.75 s by default.
    assert heartbeat_s * 1.5 - 0.1 <= detected_s <= 1.0 + 0.3, detected_s
    assert got[-1].source == "ws"
    await wait_until(lambda: len(clients) == 0, 1.0)
    peer.abandon()


async def test_a_quiet_but_alive_client_is_not_dropped(rig: Rig) -> None:
    # aiohttp's client answers pings by itself: sending nothing for several heartbeats must not close it.
    ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    start = time.monotonic()
    frames = 0
    while time.monotonic() - start < 2.0:
        msg = await ws.receive(timeout=1.0)
        assert msg.type == aiohttp.WSMsgType.TEXT, msg
        frames += 1
    assert not ws.closed and frames >= 30
    await ws.close()


# --- the real daemon ---------------------------------------------------------------------------------------


@pytest.fixture
def daemon() -> Iterator[DaemonProcess]:
    with DaemonProcess(["-m", "roverd", "run", "--port", "0", "--log-level", "debug"]) as d:
        d.url()
        d.wait_for(r"event=arduino_connected")
        yield d


async def _state(session: aiohttp.ClientSession, url: str, token: str) -> dict[str, Any]:
    async with session.get(f"{url}api/state", headers={"Authorization": f"Bearer {token}"}) as resp:
        assert resp.status == 200
        doc: dict[str, Any] = await resp.json()
        return doc


def _commanding(doc: dict[str, Any]) -> bool:
    return any(doc["wheels"][side]["command"] not in (0, 0.0, None) for side in ("left", "right"))


async def test_daemon_stops_a_rover_whose_teleop_peer_vanished(daemon: DaemonProcess) -> None:
    url, token = daemon.url(), daemon.token()
    host, port = url.split("//")[1].rstrip("/").split(":")
    async with aiohttp.ClientSession() as http:
        peer = await SilentPeer.connect(host, int(port), token)
        # Turn in place (the obstacle hold only stops forward motion, so it cannot be what stops the rover).
        for _ in range(20):
            await asyncio.sleep(0.05)
            await peer.send({"type": "cmd_vel", "linear": 0.0, "angular": 1.5})
        silent_since = time.monotonic()
        doc = await _state(http, url, token)
        assert doc["mode"] == "teleop" and _commanding(doc), doc["wheels"]
        stopped_s = None
        while time.monotonic() - silent_since < 2.0:
            doc = await _state(http, url, token)
            if not _commanding(doc) and doc["safety"]["deadman_expired"]:
                stopped_s = time.monotonic() - silent_since
                break
            await asyncio.sleep(0.01)
        assert stopped_s is not None, "the rover kept driving after its teleop peer vanished"
        # Deadman 0.5 s after the last message, plus up to two control periods, the state document's age
        # (rebuilt at most at 30 Hz) and this poll's period.
        assert stopped_s <= 0.5 + 0.15, stopped_s
        await asyncio.to_thread(daemon.wait_for, r"event=ws_closed client=127\.0\.0\.1:\S+ code=", timeout_s=2.0)
        peer.abandon()


@pytest.mark.parametrize("source", ["generated", "ROVERD_TOKEN"])
async def test_token_is_logged_only_in_the_start_up_line(source: str) -> None:
    env = {"ROVERD_TOKEN": "env-token-Qm9yZXQ1"} if source == "ROVERD_TOKEN" else {}
    daemon = DaemonProcess(["-m", "roverd", "run", "--port", "0", "--log-level", "debug"], env=env)
    try:
        await asyncio.to_thread(daemon.wait_for, r"event=arduino_connected", 15.0)
        await _drive_every_way_and_grep(daemon, env.get("ROVERD_TOKEN"))
    finally:
        await asyncio.to_thread(daemon.stop)


async def _drive_every_way_and_grep(daemon: DaemonProcess, expected_token: str | None) -> None:
    url, token = daemon.url(), daemon.token()
    if expected_token is not None:
        assert token == expected_token
    host, port = url.split("//")[1].rstrip("/").split(":")
    auth = {"Authorization": f"Bearer {token}"}
    async with aiohttp.ClientSession() as http:
        # Drive it every way a user or a stranger would: HTTP, WebSocket (query token), wrong tokens, errors.
        for path, body in [("api/cmd_vel", {"linear": 0.2, "angular": 0.3}), ("api/estop", {"engaged": True}),
                           ("api/cmd_vel", {"linear": 0.2, "angular": 0.0}), ("api/estop", {"engaged": False}),
                           ("api/cmd_vel", {"linear": "fast"}), ("api/nope", {})]:
            async with http.post(url + path, json=body, headers=auth) as resp:
                assert resp.status in (200, 404, 409, 422), (path, resp.status)
        for bad in (token[:-1], token + "x", ""):
            async with http.post(url + "api/cmd_vel", json={"linear": 0.1, "angular": 0},
                                 headers={"Authorization": f"Bearer {bad}"}) as resp:
                assert resp.status == 401
        async with http.ws_connect(f"{url}api/ws?token={token}", headers={"Origin": url.rstrip("/")}) as ws:
            await ws.send_json({"type": "cmd_vel", "linear": 0.1, "angular": 0.0})
            await ws.send_str("not json")
            await ws.send_json({"type": "estop", "engaged": True})
            await ws.send_json({"type": "estop", "engaged": False})
            await ws.receive(timeout=2)
        with pytest.raises(aiohttp.WSServerHandshakeError):
            await http.ws_connect(f"{url}api/ws?token={token}", headers={"Origin": "http://evil.example"})
        with pytest.raises(aiohttp.WSServerHandshakeError):
            await http.ws_connect(f"{url}api/ws?token={token[:-1]}")
        peer = await SilentPeer.connect(host, int(port), token)
        await peer.send({"type": "cmd_vel", "linear": 0.0, "angular": 0.5})
        # The heartbeat closes it (the second ws_closed line; the first was the polite client above).
        await wait_until(lambda: sum("event=ws_closed" in line for line in list(daemon.lines)) >= 2, 3.0)
        peer.abandon()
        async with http.get(url + "metrics") as resp:
            assert token not in await resp.text()
        assert token not in json.dumps(await _state(http, url, token))
    assert await asyncio.to_thread(daemon.stop) == 0
    log = daemon.lines
    # The refusals were logged (one line per client per minute: the first, a wrong token, says so)...
    assert any("event=input_refused client=127.0.0.1 reason=unauthorized" in line for line in log)
    leaks = [line for line in log if token in line or token[:-1] in line]
    # ...and the token appears once: the start-up line with the page URL.
    assert len(leaks) == 1 and "event=serving url=" in leaks[0], leaks
