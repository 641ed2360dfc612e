"""Schemathesis against /api/openapi.json: generated and mutated requests never get a 5xx or an undeclared answer.

The app runs on loopback in a thread of its own (schemathesis calls it with `requests`, synchronously). Every
operation gets a bounded number of examples, valid (positive) and invalid (negative), with the bearer token
supplied; the checks are schemathesis' defaults for a response: no server error, status code declared in the
document, content type and body conforming to the declared schema.
"""

from __future__ import annotations

import asyncio
import math
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
import requests
import schemathesis
from aiohttp import web
from hypothesis import HealthCheck, settings
from schemathesis import GenerationMode
from schemathesis.specs.openapi.checks import positive_data_acceptance

from roverd.api.http import make_runner
from roverd.api.server import MAX_ANGULAR_RPS, MAX_LINEAR_MPS, create_app, openapi_document
from roverd.bus import Bus, Subscription
from roverd.config import parse
from roverd.messages import CmdVel
from roverd.nodes.safety import Safety
from roverd.record.writer import Recorder
from roverd.runtime import Runtime
from roverd.topics import CMD_VEL

if os.environ.get("PYTEST_XDIST_WORKER"):
    # In a pytest-xdist worker, schemathesis runs the first API operation of each test and reports a pass.
    pytest.fail("tests/test_api_schemathesis.py runs without -n (make test runs it in a pytest of its own)",
                pytrace=False)

TOKEN = "schemathesis-token-7f3a"
MAX_EXAMPLES = 30

schema = schemathesis.openapi.from_dict(openapi_document())
schema.config.generation.update(
    modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE], max_examples=MAX_EXAMPLES, deterministic=True
)


@dataclass
class LiveApp:
    """The API on a loopback port, served from a background thread's event loop."""

    base_url: str
    runtime: Runtime
    cmds: Subscription[CmdVel]


@pytest.fixture(scope="module")
def live_app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveApp]:
    # A rate limit far above what the fuzzer sends: otherwise almost every valid command would test 429 only.
    record_dir = tmp_path_factory.mktemp("recordings")
    cfg = parse({"api": {"token": TOKEN, "cmd_rate_limit_hz": 1000}, "record": {"directory": str(record_dir)}})
    bus = Bus()
    rt = Runtime(config=cfg, bus=bus, token=TOKEN)
    rt.safety = Safety(bus)
    rt.recorder = Recorder(bus, [CMD_VEL])  # so POST /api/record is exercised, not only its 503
    cmds = bus.get(CMD_VEL).subscribe("fuzz", policy="all", maxlen=100_000)
    loop = asyncio.new_event_loop()
    started = threading.Event()
    box: dict[str, object] = {}

    async def serve() -> None:
        runner = make_runner(create_app(bus, cfg, rt))
        await runner.setup()
        site = web.TCPSite(runner, "127.0.0.1", 0)
        await site.start()
        server = site._server
        assert isinstance(server, asyncio.base_events.Server)
        box["port"] = server.sockets[0].getsockname()[1]
        box["runner"] = runner
        started.set()

    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    asyncio.run_coroutine_threadsafe(serve(), loop).result(10)
    assert started.wait(10)
    try:
        yield LiveApp(f"http://127.0.0.1:{box['port']}", rt, cmds)
    finally:
        rt.recorder.stop()
        runner = box["runner"]
        assert isinstance(runner, web.AppRunner)
        asyncio.run_coroutine_threadsafe(runner.cleanup(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


@pytest.fixture(scope="module")
def session() -> Iterator[requests.Session]:
    with requests.Session() as s:
        yield s


AUTH = {"Authorization": f"Bearer {TOKEN}"}
FUZZ = settings(max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))


@schema.exclude(path="/api/ws").parametrize()
@FUZZ
def test_api_conforms_to_its_openapi_document(
    case: schemathesis.Case[Any], live_app: LiveApp, session: requests.Session
) -> None:
    case.call_and_validate(base_url=live_app.base_url, session=session, headers=AUTH, timeout=5)


@schema.include(path="/api/ws").parametrize()
@FUZZ
def test_websocket_endpoint_answers_plain_http_as_documented(
    case: schemathesis.Case[Any], live_app: LiveApp, session: requests.Session
) -> None:
    # Plain HTTP cannot complete a WebSocket upgrade, so a schema-valid GET is still refused (400, documented);
    # every other check holds. The upgrade itself is tested with real WebSockets in test_api*.py.
    case.call_and_validate(base_url=live_app.base_url, session=session, headers=AUTH, timeout=5,
                           excluded_checks=[positive_data_acceptance])


def test_fuzzed_commands_published_only_valid_velocities(live_app: LiveApp) -> None:
    """Whatever the fuzzer sent, every command that reached cmd/vel is finite and within the model's bounds."""
    # Runs after the schemathesis test above (pytest keeps file order), so the fuzzer's commands are queued.
    cmds = live_app.cmds.drain()
    assert cmds, "the positive examples should have published some commands"
    for c in cmds:
        assert math.isfinite(c.linear_mps) and abs(c.linear_mps) <= MAX_LINEAR_MPS
        assert math.isfinite(c.angular_rps) and abs(c.angular_rps) <= MAX_ANGULAR_RPS
        assert c.source == "api"
