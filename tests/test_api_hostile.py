"""Hostile input at the HTTP/WebSocket API: bytes a parser chokes on, tokens in bad request lines, floods,
stalled peers and protocol violations. Every one must end in a clean 4xx (JSON `{"error", "detail"}`) or a
counted refusal, with no traceback and no token in the log, and no motion that was not a valid command.

The rig serves the app on the daemon's own runner (tests/helpers/api_rig.py), over real sockets; raw sockets
send what aiohttp's client refuses to.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import math
import os
import struct
from typing import Any

import aiohttp
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roverd.api.http import REFUSALS, MaskedFramesOnly
from roverd.api.server import CLIENTS, LIMITS, MAX_ANGULAR_RPS, MAX_LINEAR_MPS
from roverd.clock import VirtualClock
from roverd.config import parse
from roverd.messages import ArduinoHealth, CmdVel, MotorCmd, PhoneHealth
from roverd.topics import LINK_ARDUINO, LINK_PHONE, MOTOR_CMD
from tests.helpers import api_rig
from tests.helpers.api_rig import Rig
from tests.test_api_security import SilentPeer, wait_until

TOKEN = "hostile-token-7Hq2xZ"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
AUTH_RAW = [("Authorization", f"Bearer {TOKEN}".encode())]


make_rig = functools.partial(api_rig.make_rig, TOKEN)
rig = api_rig.rig_fixture(TOKEN)


@pytest.fixture
def logs(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    """Every log record of every logger, at every level."""
    caplog.set_level(logging.DEBUG)
    return caplog


def assert_clean_log(logs: pytest.LogCaptureFixture) -> None:
    """No error-level line, no traceback, no token anywhere in the log."""
    errors = [r.getMessage() for r in logs.records if r.levelno >= logging.ERROR]
    assert errors == []
    assert [r.getMessage() for r in logs.records if r.exc_info] == []
    assert "Traceback" not in logs.text
    assert TOKEN not in logs.text


def roverd_warnings(logs: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in logs.records if r.name.startswith("roverd") and r.levelno == logging.WARNING]


async def raw_request(rig: Rig, data: bytes, local_host: str | None = None) -> tuple[int, dict[str, Any], bytes]:
    """Send raw bytes on a new connection; the answer's status, its JSON body (or {}) and all bytes read."""
    host, port = str(rig.client.host), int(rig.client.port or 0)
    local = (local_host, 0) if local_host else None
    reader, writer = await asyncio.open_connection(host, port, local_addr=local)
    try:
        writer.write(data)
        await writer.drain()
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
        status = int(head.split(b" ", 2)[1])
        length = next((int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                       if line.lower().startswith(b"content-length:")), 0)
        body = await asyncio.wait_for(reader.readexactly(length), 5) if length else b""
        try:
            doc = json.loads(body)
        except ValueError:
            doc = {}
        return status, doc, head + body
    finally:
        writer.close()


def http(rig: Rig, request_line: str, headers: list[tuple[str, bytes]], body: bytes = b"") -> bytes:
    """A request as bytes, with Host and Content-Length filled in; header values are raw bytes."""
    lines = [request_line.encode(), f"Host: {rig.client.host}:{rig.client.port}".encode()]
    lines += [name.encode() + b": " + value for name, value in headers]
    if body:
        lines.append(f"Content-Length: {len(body)}".encode())
    return b"\r\n".join(lines) + b"\r\n\r\n" + body


def assert_json_error(status: int, doc: dict[str, Any], expected: int) -> None:
    assert status == expected, (status, doc)
    assert set(doc) == {"error", "detail"} and isinstance(doc["error"], str), doc


# --- four inputs that gave 500s ----------------------------------------------------------------------------


@pytest.mark.parametrize("path", ["/api/state", "/api/cmd_vel", "/metrics"])
async def test_non_utf8_bytes_in_authorization_answer_401(rig: Rig, logs: pytest.LogCaptureFixture,
                                                          path: str) -> None:
    method = "GET" if path != "/api/cmd_vel" else "POST"
    for value in (b"Bearer \xff\xfe\xfd", b"Bearer " + TOKEN.encode() + b"\xe9", b"\xc3\x28 Bearer"):
        status, doc, _ = await raw_request(rig, http(rig, f"{method} {path} HTTP/1.1", [("Authorization", value)],
                                                     b'{"linear": 0.3, "angular": 0}' if method == "POST" else b""))
        if path == "/metrics":
            assert status == 200  # public metrics; the bad header only fails to unlock the full view
        else:
            assert_json_error(status, doc, 401)
    assert rig.cmds.drain() == []
    assert_clean_log(logs)


@pytest.mark.parametrize("path", ["/api/cmd_vel", "/api/estop", "/api/record"])
@pytest.mark.parametrize("depth", [1000, 2000])
async def test_deeply_nested_json_answers_422(rig: Rig, logs: pytest.LogCaptureFixture, path: str, depth: int) -> None:
    cfg = parse({"api": {"token": TOKEN, "max_body_bytes": 8192}})
    async for big in make_rig(cfg):
        for body in ("[" * depth + "]" * depth, '{"linear": ' + "[" * depth + "]" * depth + ', "angular": 0}'):
            resp = await big.client.post(path, data=body, headers={**AUTH, "Content-Type": "application/json"})
            assert_json_error(resp.status, await resp.json(), 422)
        assert big.cmds.drain() == []
    assert_clean_log(logs)


@pytest.mark.parametrize("length", [256, 300, 4000])
async def test_a_very_long_static_file_name_answers_404(rig: Rig, logs: pytest.LogCaptureFixture, length: int) -> None:
    for suffix in (".js", ".css", ".html"):
        status, doc, _ = await raw_request(rig, http(rig, f"GET /{'a' * length}{suffix} HTTP/1.1", []))
        assert_json_error(status, doc, 404)
    resp = await rig.client.get("/app.js")  # the real files are still served
    assert resp.status == 200
    assert_clean_log(logs)


async def test_expect_100_continue_still_drives(rig: Rig) -> None:
    body = b'{"linear": 0.2, "angular": 0.0}'
    head = http(rig, "POST /api/cmd_vel HTTP/1.1", [("Expect", b"100-continue"), *AUTH_RAW,
                                                    ("Content-Length", str(len(body)).encode())])
    reader, writer = await asyncio.open_connection(str(rig.client.host), int(rig.client.port or 0))
    try:
        writer.write(head)
        await writer.drain()
        interim = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
        assert interim.startswith(b"HTTP/1.1 100")
        writer.write(body)
        await writer.drain()
        final = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
        assert final.startswith(b"HTTP/1.1 200")
    finally:
        writer.close()
    assert [(c.linear_mps, c.angular_rps) for c in rig.cmds.drain()] == [(0.2, 0.0)]


@pytest.mark.parametrize("value", [b"!", b"\xed\xa0\x80", b"102-processing"])
@pytest.mark.parametrize(("method", "path"), [("GET", "/api/cmd_vel"), ("POST", "/api/cmd_vel"), ("GET", "/nope")])
async def test_an_unknown_expectation_answers_417_in_the_json_shape(
        rig: Rig, logs: pytest.LogCaptureFixture, method: str, path: str, value: bytes) -> None:
    # aiohttp answers Expect before any middleware runs, matched route or not; not UTF-8, it failed with a 500.
    status, doc, _ = await raw_request(rig, http(rig, f"{method} {path} HTTP/1.1", [("Expect", value), *AUTH_RAW]))
    assert_json_error(status, doc, 417)
    assert rig.cmds.drain() == []
    assert_clean_log(logs)


@pytest.mark.parametrize("encoding", ["gzip", "deflate", "br"])
async def test_a_body_that_does_not_decode_answers_400(rig: Rig, logs: pytest.LogCaptureFixture,
                                                       encoding: str) -> None:
    for body in (b"0123456789", b"\x1f\x8b\x08\x00garbage", os.urandom(64)):
        status, doc, _ = await raw_request(rig, http(rig, "POST /api/cmd_vel HTTP/1.1", [
            ("Authorization", f"Bearer {TOKEN}".encode()), ("Content-Encoding", encoding.encode()),
            ("Content-Type", b"application/json")], body))
        # 400 when decoding fails; a truncated stream may decode to a few bytes that are then invalid JSON (422).
        assert status == 400 if body == b"0123456789" else 400 <= status < 500, (encoding, body, status)
        assert set(doc) == {"error", "detail"}
    assert rig.cmds.drain() == []
    assert_clean_log(logs)


# --- the token never reaches the log -----------------------------------------------------------------------


async def test_bad_request_lines_and_headers_carrying_the_token_are_never_logged(
        rig: Rig, logs: pytest.LogCaptureFixture) -> None:
    t = TOKEN.encode()
    host = f"Host: {rig.client.host}:{rig.client.port}\r\n".encode()
    requests = [
        b"GET /api/state HTTP/1.1\r\n" + host + b"Authorization: Bearer " + t + b"\x00x\r\n\r\n",
        b"GET /api/ws?token=" + t + b"\x01 HTTP/1.1\r\n" + host + b"\r\n",
        b"GET /api/ws?token=" + t + b" HTTP/1.1\r\n" + host + b"Upgrade: websocket\x7f\r\n\r\n",
        b"G\x00T /api/ws?token=" + t + b" HTTP/1.1\r\n" + host + b"\r\n",
        b"GET /api/ws?token=" + t + b"&pad=" + b"x" * 9000 + b" HTTP/1.1\r\n" + host + b"\r\n",
        b"GET /api/state HTTP/1.1\r\n" + host + b"Authorization: Bearer " + t + b"y" * 9000 + b"\r\n\r\n",
        b"GET /api/state HTTP/1.1\r\n" + host + b"Bad Header Name\x01: Bearer " + t + b"\r\n\r\n",
        b"GET /api/ws?token=" + t + b" HTTP/9.9\r\n" + host + b"\r\n",
    ]
    for data in requests:
        status, doc, raw = await raw_request(rig, data)
        assert 400 <= status < 500, (data[:40], status)
        assert set(doc) == {"error", "detail"}
        assert t not in raw  # the answer does not quote the request either
    assert_clean_log(logs)


# --- /api/health and /metrics without the token ----------------------------------------------------------


def _sensitive_links(rig: Rig) -> None:
    rig.bus.get(LINK_ARDUINO).publish(ArduinoHealth(
        t=1.0, connected=True, port="/dev/ttyACM0", frames=120, crc_errors=1, last_motor=(300, -300),
        firmware="1.4.0", rtt_ms=3.2))
    rig.bus.get(LINK_PHONE).publish(PhoneHealth(
        t=1.0, connected=True, configured=True, imu_samples=50, gps_fixes=2, rejected=0,
        streams=(("ws://user:s3cret@10.0.0.7:8080", True),), clock_jitter_p99_ms=4.0))


async def test_public_health_shows_link_flags_and_counts_only(rig: Rig) -> None:
    _sensitive_links(rig)
    resp = await rig.client.get("/api/health")
    text = await resp.text()
    body = json.loads(text)
    assert resp.status == 200 and set(body) == {"status", "links", "uptime_s"}
    assert body["status"] == "ok"
    assert body["links"] == {"arduino": {"connected": True, "frames": 120, "crc_errors": 1, "decode_errors": 0,
                                         "lost_frames": 0, "reconnects": 0, "resets": 0},
                             "phone": {"connected": True, "configured": True, "imu_samples": 50, "gps_fixes": 2,
                                       "rejected": 0, "reconnects": 0}}
    for secret in ("s3cret", "user:", "/dev/ttyACM0", "last_motor", "1.4.0"):
        assert secret not in text
    # The details are in the state document, behind the token.
    state = await (await rig.client.get("/api/state", headers=AUTH)).json()
    assert state["links"]["arduino"]["port"] == "/dev/ttyACM0"


async def test_health_always_names_both_links_and_ignores_an_unconfigured_one(rig: Rig) -> None:
    body = await (await rig.client.get("/api/health")).json()
    assert body["links"] == {"arduino": {"connected": False, "configured": False},
                             "phone": {"connected": False, "configured": False}}
    assert body["status"] == "ok"
    rig.bus.get(LINK_ARDUINO).publish(ArduinoHealth(t=1.0, connected=False, port="/dev/arduino"))
    assert (await (await rig.client.get("/api/health")).json())["status"] == "degraded"


async def test_public_metrics_hide_command_activity_the_token_shows_it(rig: Rig) -> None:
    _sensitive_links(rig)
    resp = await rig.client.post("/api/cmd_vel", json={"linear": 0.3, "angular": 0.0}, headers=AUTH)
    assert resp.status == 200
    rig.bus.get(MOTOR_CMD).publish(MotorCmd(t=1.0, left=0.3, right=0.3))
    await rig.client.post("/api/cmd_vel", json={"linear": "fast"}, headers=AUTH)
    public = await (await rig.client.get("/metrics")).text()
    assert 'roverd_link_connected{link="arduino"} 1.0' in public
    assert 'roverd_link_value{link="arduino",name="frames"} 120.0' in public
    assert 'roverd_link_value{link="phone",name="imu_samples"} 50.0' in public
    for hidden in ('topic="cmd/vel"', 'topic="drive/motor_cmd"', "rtt_ms", "clock_jitter", "roverd_api_refused"):
        assert hidden not in public, hidden
    full = await (await rig.client.get("/metrics", headers=AUTH)).text()
    assert 'roverd_bus_published_total{topic="cmd/vel"} 1.0' in full
    assert 'roverd_bus_published_total{topic="drive/motor_cmd"} 1.0' in full
    assert 'roverd_api_refused_total{reason="invalid_body"} 1.0' in full
    assert 'roverd_link_value{link="arduino",name="rtt_ms"} 3.2' in full


# --- stop on disconnect decided on the parsed message --------------------------------------------------------


@pytest.mark.parametrize("text", [
    '{"type":"cmd_\\u0076el","linear":0.3,"angular":0.0}',
    '{"type":"\\u0063\\u006d\\u0064\\u005f\\u0076\\u0065\\u006c","linear":0.3,"angular":0.0}',
    '{"linear":0.3,"angular":0.0,"type":"cmd_vel"}',
])
async def test_a_teleop_client_that_closes_is_stopped_however_it_spelled_cmd_vel(rig: Rig, text: str) -> None:
    ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    await ws.send_str(text)
    got: list[CmdVel] = []
    await wait_until(lambda: bool(got.extend(rig.cmds.drain()) or got), 2.0)
    assert [(c.linear_mps, c.angular_rps) for c in got] == [(0.3, 0.0)]
    await ws.close()
    await wait_until(lambda: bool(got.extend(rig.cmds.drain()) or len(got) > 1), 2.0)
    assert [(c.linear_mps, c.angular_rps, c.source) for c in got[1:]] == [(0.0, 0.0, "ws")]


async def test_a_client_that_only_sent_text_mentioning_cmd_vel_publishes_nothing_on_close(rig: Rig) -> None:
    ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    await ws.send_str('{"type":"estop","engaged":false,"note":"cmd_vel"}')
    await ws.send_str('"cmd_vel"')
    assert (await _next_error(ws))["error"] == "invalid_message"
    await ws.close()
    await wait_until(lambda: not rig.app[CLIENTS], 2.0)
    assert rig.cmds.drain() == []


async def _next_error(ws: aiohttp.ClientWebSocketResponse) -> dict[str, Any]:
    while True:
        msg = await ws.receive_json(timeout=2)
        if msg["type"] == "error":
            return dict(msg)


# --- per-client limits -----------------------------------------------------------------------------------


async def test_the_command_budget_is_per_client_across_connections_and_http(rig: Rig) -> None:
    limits = rig.app[LIMITS]
    clock = VirtualClock(start_s=1000.0)  # time stands still: the budget is exactly one burst, rate_hz commands
    limits.clock = clock
    budget = int(rig.runtime.config.api.cmd_rate_limit_hz)
    sockets = [await rig.client.ws_connect(f"/api/ws?token={TOKEN}") for _ in range(3)]
    per_socket = budget  # each socket alone would fit in a per-connection budget
    for ws in sockets:
        for i in range(per_socket):
            await ws.send_json({"type": "cmd_vel", "linear": 0.1 + i * 1e-4, "angular": 0.0})
    refusals = rig.app[REFUSALS].counts
    accepted: list[CmdVel] = []

    def all_answered() -> bool:
        accepted.extend(rig.cmds.drain())
        return len(accepted) + refusals["ws_rate_limited"] >= 3 * per_socket

    await wait_until(all_answered, 5.0)
    assert len(accepted) == budget
    assert refusals["ws_rate_limited"] == 2 * per_socket
    resp = await rig.client.post("/api/cmd_vel", json={"linear": 0.2, "angular": 0.0}, headers=AUTH)
    assert resp.status == 429 and (await resp.json())["error"] == "rate_limited"
    assert rig.cmds.drain() == []  # refused, not queued: nothing arrives later either
    clock.advance_to(1001.0)  # one second on: one more burst
    resp = await rig.client.post("/api/cmd_vel", json={"linear": 0.2, "angular": 0.0}, headers=AUTH)
    assert resp.status == 200
    for ws in sockets:
        await ws.close()


async def test_websockets_are_capped_per_client_and_in_all() -> None:
    cfg = parse({"api": {"token": TOKEN, "ws_max_per_client": 2, "ws_max_total": 3}})
    async for rig in make_rig(cfg):
        host, port = str(rig.client.host), int(rig.client.port or 0)
        first = [await rig.client.ws_connect(f"/api/ws?token={TOKEN}") for _ in range(2)]
        with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
            await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
        assert exc.value.status == 429
        other = await _peer_from(host, port, "127.0.0.2")
        status, doc, _ = await raw_request(rig, _upgrade(host, port), local_host="127.0.0.3")
        assert_json_error(status, doc, 503)
        await first[0].close()
        limits = rig.app[LIMITS]
        await wait_until(lambda limits=limits: limits.websockets("127.0.0.1") == 1, 2.0)
        again = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
        assert (await again.receive_json(timeout=2))["type"] == "state"
        await again.close()
        await first[1].close()
        other.abandon()
        await wait_until(lambda limits=limits: limits.websockets() == 0, 3.0)


def _upgrade(host: str, port: int, extra: str = "") -> bytes:
    return (f"GET /api/ws?token={TOKEN} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            f"Sec-WebSocket-Version: 13\r\n{extra}\r\n").encode()


async def _peer_from(host: str, port: int, local_host: str) -> SilentPeer:
    reader, writer = await asyncio.open_connection(host, port, local_addr=(local_host, 0))
    writer.write(_upgrade(host, port))
    head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
    assert head.startswith(b"HTTP/1.1 101"), head
    return SilentPeer(reader, writer)


# --- Origin: the server's own addresses, never the client's Host -------------------------------------------------


async def test_origin_is_checked_against_the_socket_not_the_host_header(rig: Rig) -> None:
    c = rig.client
    port = int(c.port or 0)
    for origin, host in [("http://evil.example", "evil.example"),
                         (f"http://evil.example:{port}", f"evil.example:{port}"), ("http://10.9.8.7:80", "10.9.8.7")]:
        with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
            await c.ws_connect(f"/api/ws?token={TOKEN}", headers={"Origin": origin, "Host": host, **AUTH})
        assert exc.value.status == 403, origin
    for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", f"http://LOCALHOST:{port}"):
        ws = await c.ws_connect(f"/api/ws?token={TOKEN}", headers={"Origin": origin, "Host": "evil.example"})
        assert (await ws.receive_json(timeout=2))["type"] == "state"
        await ws.close()


# --- log amplification, vanished and stalled peers ------------------------------------------------------------


async def test_repeated_malformed_requests_give_one_warning_per_client_per_minute(
        rig: Rig, logs: pytest.LogCaptureFixture) -> None:
    refusals = rig.app[REFUSALS]
    now = [5000.0]
    refusals.clock = lambda: now[0]
    for _ in range(20):
        status, _, _ = await raw_request(rig, b"GET / HTTP/1.1\r\nFoo\x00: bar\r\n\r\n")
        assert status == 400
    assert roverd_warnings(logs) == ["event=input_refused client=127.0.0.1 reason=bad_request status=400 "
                                     "kind=BadHttpMessage hidden=0"]
    now[0] += 61.0
    await raw_request(rig, b"GET / HTTP/1.1\r\nFoo\x00: bar\r\n\r\n")
    assert roverd_warnings(logs)[1].endswith("hidden=19")
    assert refusals.counts["bad_request"] == 21
    # Another client is warned about on its own.
    await raw_request(rig, b"GET / HTTP/1.1\r\nFoo\x00: bar\r\n\r\n", local_host="127.0.0.5")
    assert "client=127.0.0.5" in roverd_warnings(logs)[2]
    assert_clean_log(logs)


async def test_a_client_that_leaves_mid_body_leaves_no_traceback(rig: Rig, logs: pytest.LogCaptureFixture) -> None:
    host, port = str(rig.client.host), int(rig.client.port or 0)
    for _ in range(3):
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(http(rig, "POST /api/cmd_vel HTTP/1.1", [("Authorization", f"Bearer {TOKEN}".encode()),
                                                               ("Content-Length", b"100")]) + b'{"linear')
        await writer.drain()
        await asyncio.sleep(0.05)  # let the handler start reading the body
        writer.transport.abort()
    await wait_until(lambda: any("event=client_gone" in r.getMessage() for r in logs.records), 2.0)
    assert rig.cmds.drain() == []
    assert_clean_log(logs)
    assert roverd_warnings(logs) == []


async def _closed_by_server(reader: asyncio.StreamReader, within_s: float) -> bytes:
    """Everything the server sent until it closed the connection; fails if it is still open after within_s."""
    return await asyncio.wait_for(reader.read(), within_s)


@pytest.mark.parametrize("stage", ["nothing", "partial_head", "idle_after_answer"])
async def test_idle_and_stalled_header_connections_are_closed(stage: str) -> None:
    cfg = parse({"api": {"token": TOKEN, "idle_timeout_s": 0.3}})
    async for rig in make_rig(cfg):
        reader, writer = await asyncio.open_connection(str(rig.client.host), int(rig.client.port or 0))
        if stage == "partial_head":
            writer.write(b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        elif stage == "idle_after_answer":
            writer.write(b"GET /api/health HTTP/1.1\r\nHost: x\r\n\r\n")
        await writer.drain()
        sent = await _closed_by_server(reader, 5.0)
        assert sent.startswith(b"HTTP/1.1 200") == (stage == "idle_after_answer")
        writer.close()


async def test_an_open_websocket_outlives_the_idle_timeout() -> None:
    cfg = parse({"api": {"token": TOKEN, "idle_timeout_s": 0.1}})
    async for rig in make_rig(cfg):
        ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
        frames = 0
        loop = asyncio.get_running_loop()
        until = loop.time() + 0.5  # five idle timeouts
        while loop.time() < until:
            msg = await ws.receive(timeout=1.0)
            assert msg.type == aiohttp.WSMsgType.TEXT, msg
            frames += 1
        assert not ws.closed and frames >= 5
        await ws.close()


async def test_a_stalled_body_is_answered_408_and_closed(logs: pytest.LogCaptureFixture) -> None:
    cfg = parse({"api": {"token": TOKEN, "body_timeout_s": 0.3}})
    async for rig in make_rig(cfg):
        for path, auth in (("/api/cmd_vel", True), ("/api/estop", False)):
            reader, writer = await asyncio.open_connection(str(rig.client.host), int(rig.client.port or 0))
            headers = [("Content-Length", b"100")] + ([("Authorization", f"Bearer {TOKEN}".encode())] if auth else [])
            writer.write(http(rig, f"POST {path} HTTP/1.1", headers) + b'{"lin')
            await writer.drain()
            sent = await _closed_by_server(reader, 5.0)
            # With the token the handler reads the body and times out; without it the 401 goes out at once and
            # the unread body is drained for at most the body timeout before the connection closes.
            assert sent.startswith(b"HTTP/1.1 408" if auth else b"HTTP/1.1 401"), sent[:40]
            writer.close()
        assert rig.cmds.drain() == []
    assert_clean_log(logs)


# --- unmasked client frames ---------------------------------------------------------------------------------


def unmasked_frame(text: str) -> bytes:
    payload = text.encode()
    return struct.pack("!BB", 0x81, len(payload)) + payload


async def read_server_frame(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    """One frame the server sent (servers never mask): (opcode, payload)."""
    b0, b1 = await asyncio.wait_for(reader.readexactly(2), 5)
    n = b1 & 0x7F
    if n == 126:
        n = struct.unpack("!H", await reader.readexactly(2))[0]
    elif n == 127:
        n = struct.unpack("!Q", await reader.readexactly(8))[0]
    return b0 & 0x0F, await reader.readexactly(n)


async def _close_code(peer: SilentPeer) -> int:
    while True:
        opcode, payload = await read_server_frame(peer.reader)
        if opcode == 0x8:
            return int(struct.unpack("!H", payload[:2])[0])


@pytest.mark.parametrize("split", [False, True])
async def test_an_unmasked_client_frame_closes_with_1002_and_moves_nothing(
        rig: Rig, logs: pytest.LogCaptureFixture, split: bool) -> None:
    peer = await SilentPeer.connect(str(rig.client.host), int(rig.client.port or 0), TOKEN)
    await peer.send({"type": "cmd_vel", "linear": 0.2, "angular": 0.0})  # masked: accepted
    await wait_until(lambda: len(rig.cmds) >= 1, 2.0)
    frame = unmasked_frame(json.dumps({"type": "cmd_vel", "linear": 0.4, "angular": 0.0}))
    if split:  # the header's first byte alone, then the rest
        peer.writer.write(frame[:1])
        await peer.writer.drain()
        await asyncio.sleep(0.02)
        frame = frame[1:]
    peer.writer.write(frame)
    await peer.writer.drain()
    assert await _close_code(peer) == 1002
    await wait_until(lambda: not rig.app[CLIENTS], 2.0)
    cmds = [(c.linear_mps, c.angular_rps) for c in rig.cmds.drain()]
    assert cmds == [(0.2, 0.0), (0.0, 0.0)]  # the masked command, then the stop on disconnect; never 0.4
    assert rig.app[REFUSALS].counts["ws_protocol_error"] == 1
    peer.abandon()
    assert_clean_log(logs)


class _Recorder:
    """Stands in for aiohttp's reader: records what it is fed."""

    def __init__(self) -> None:
        self.fed = bytearray()

    def feed_data(self, data: bytes) -> tuple[bool, bytes]:
        self.fed += data
        return False, b""

    def feed_eof(self) -> None:
        pass


def _masked(opcode: int, payload: bytes, mask: bytes = b"\x01\x02\x03\x04") -> bytes:
    n = len(payload)
    head = bytes([0x80 | opcode]) + (bytes([0x80 | n]) if n < 126 else
                                     bytes([0x80 | 126]) + n.to_bytes(2, "big") if n < 65536 else
                                     bytes([0x80 | 127]) + n.to_bytes(8, "big"))
    if mask == bytes(4):
        return head + mask + payload
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


@settings(max_examples=60, deadline=None)
@given(payloads=st.lists(st.binary(max_size=300), max_size=4), chunk=st.integers(1, 64),
       unmasked=st.booleans(), big=st.booleans())
def test_masked_frames_only_passes_masked_frames_byte_exact_and_stops_at_an_unmasked_one(
        payloads: list[bytes], chunk: int, unmasked: bool, big: bool) -> None:
    frames = b"".join(_masked(0x2, p) for p in payloads) + (_masked(0x2, bytes(70000), bytes(4)) if big else b"")
    stream = frames + (unmasked_frame("bad") + _masked(0x1, b"after") if unmasked else b"")
    inner = _Recorder()
    wrapper = MaskedFramesOnly(inner)
    for i in range(0, len(stream), chunk):
        wrapper.feed_data(stream[i:i + chunk])
    if unmasked:
        # Every masked frame before it, then the reserved-opcode frame the reader must fail with 1002.
        assert inner.fed == frames + b"\x83\x80\x00\x00\x00\x00"
    else:
        assert inner.fed == frames


# --- property: any input -> a 4xx or a counted refusal, no 5xx, no traceback, no unrequested motion --------


def _valid_cmd(doc: object) -> tuple[float, float] | None:
    """The (linear, angular) a body asks for if it is a valid cmd_vel (checked independently of the server)."""
    if not isinstance(doc, dict) or set(doc) - {"type"} != {"linear", "angular"}:
        return None
    values = (doc["linear"], doc["angular"])
    if any(isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) for v in values):
        return None
    if abs(values[0]) > MAX_LINEAR_MPS or abs(values[1]) > MAX_ANGULAR_RPS:
        return None
    return float(values[0]), float(values[1])


def _parse(raw: bytes | str) -> object:
    try:
        return json.loads(raw)
    except (ValueError, RecursionError):
        return None


json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers(-10**30, 10**30) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=10,
)
speed = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-100, 100) | st.booleans() | st.text(max_size=4)
cmd_like = st.fixed_dictionaries({"linear": speed, "angular": speed}, optional={"type": st.sampled_from(
    ["cmd_vel", "estop", "cmd_\u0076el", "CMD_VEL"]), "engaged": st.booleans() | st.integers(0, 1)})
json_bodies = (json_values | cmd_like).map(lambda v: json.dumps(v, allow_nan=True).encode())
bodies = st.binary(max_size=200) | json_bodies | st.integers(1, 1200).map(lambda n: b"[" * n + b"]" * n)
header_values = st.binary(max_size=40).filter(lambda b: b"\r" not in b and b"\n" not in b)
header_names = st.sampled_from(["Authorization", "Content-Type", "Content-Encoding", "Origin", "Transfer-Encoding",
                                "Expect", "X-Any", "Host", "Content-Length", "Connection", "Upgrade"])
paths = st.sampled_from(["/api/cmd_vel", "/api/estop", "/api/record", "/api/state", "/api/health", "/metrics",
                         "/api/ws", "/", "/app.js", "/nope"])


FAST_TIMEOUTS = parse({"api": {"token": TOKEN, "body_timeout_s": 0.2, "idle_timeout_s": 1.0}})


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(method=st.sampled_from(["GET", "POST", "PUT", "DELETE"]), path=paths, with_token=st.booleans(),
       headers=st.lists(st.tuples(header_names, header_values), max_size=4), body=bodies)
async def test_any_http_request_gets_no_5xx_and_moves_only_on_a_valid_command(
        logs: pytest.LogCaptureFixture, method: str, path: str, with_token: bool,
        headers: list[tuple[str, bytes]], body: bytes) -> None:
    # Short timeouts: a random Content-Length or Transfer-Encoding leaves the server waiting for more body.
    async for rig in make_rig(FAST_TIMEOUTS):
        extra = [("Authorization", f"Bearer {TOKEN}".encode())] if with_token else []
        request = http(rig, f"{method} {path} HTTP/1.1", extra + headers, body)
        status, doc, _ = await raw_request(rig, request)
        assert status < 500, (status, doc)
        if status >= 400:
            assert set(doc) == {"error", "detail"}, doc
        moved = [(c.linear_mps, c.angular_rps) for c in rig.cmds.drain()]
        if moved:
            assert (method, path, status) == ("POST", "/api/cmd_vel", 200)
            assert moved == [_valid_cmd(_parse(body))]
    assert_clean_log(logs)


ws_messages = st.lists(
    st.one_of(json_bodies.map(lambda b: ("text", b.decode())), st.text(max_size=40).map(lambda t: ("text", t)),
              st.binary(max_size=40).map(lambda b: ("binary", b))),
    max_size=6,
)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(messages=ws_messages)
async def test_any_websocket_message_is_answered_or_refused_and_moves_only_on_a_valid_command(
        logs: pytest.LogCaptureFixture, messages: list[tuple[str, Any]]) -> None:
    async for rig in make_rig():
        ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
        valid = set()
        for kind, data in messages:
            if kind == "text":
                await ws.send_str(data)
                doc = _parse(data)
                cmd = _valid_cmd(doc)
                if cmd is not None and isinstance(doc, dict) and doc.get("type") == "cmd_vel":
                    valid.add(cmd)
            else:
                await ws.send_bytes(data)
        await ws.send_json({"type": "estop", "engaged": False})  # a marker: everything before it was handled
        await ws.close()
        clients = rig.app[CLIENTS]
        await wait_until(lambda clients=clients: not clients, 2.0)
        moved = [(c.linear_mps, c.angular_rps) for c in rig.cmds.drain()]
        assert all(m in valid or m == (0.0, 0.0) for m in moved), (moved, valid)
        if moved:  # any accepted command is followed by the stop on disconnect
            assert moved[-1] == (0.0, 0.0)
    assert_clean_log(logs)
