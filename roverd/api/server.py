"""The HTTP and WebSocket API (contract in DESIGN.md): `create_app(bus, config)` builds it, app.py runs it.

Safety rules that shape this file:
- nothing that moves the rover works without the token (constant-time compare), and a WebSocket from a
  foreign Origin is refused before the upgrade;
- every body is validated by a pydantic model; invalid input answers 4xx with {"error", "detail"} and
  publishes nothing;
- a motion command only holds for the deadman timeout (the drive node enforces it); a WebSocket teleop client
  that disconnects publishes a zero command at once instead of waiting for the deadman;
- a slow WebSocket client misses state frames (latest-value semantics) and never slows anyone else.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any, Literal

from aiohttp import WSCloseCode, WSMsgType, web
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry
from pydantic import BaseModel, ConfigDict, Field, StrictBool, TypeAdapter, ValidationError

from roverd.api import metrics
from roverd.api.state import build_state
from roverd.bus import Bus
from roverd.config import Config
from roverd.messages import CmdVel
from roverd.runtime import Runtime
from roverd.topics import CMD_VEL

log = logging.getLogger(__name__)

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
RUNTIME = web.AppKey("runtime", Runtime)
REGISTRY = web.AppKey("registry", CollectorRegistry)
CLIENTS: web.AppKey[set[web.WebSocketResponse]] = web.AppKey("clients")
LIMITER = web.AppKey("limiter", dict[str, "TokenBucket"])


MAX_LINEAR_MPS = 5.0  # far above the rover's 1.26 m/s: anything larger is a client bug, refused with 422
MAX_ANGULAR_RPS = 20.0
SLOW_CLIENT_BUFFER_BYTES = 256 * 1024
WS_CLOSE_UNAUTHORIZED = 4401


# --- request models ------------------------------------------------------------------------------------


class _Body(BaseModel):
    # strict: "0.5" and false are not speeds (lax mode would coerce them); JSON integers still are.
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class CmdVelBody(_Body):
    """A velocity request in base_link (REP-103: linear forward, angular counter-clockwise positive)."""

    linear: Annotated[float, Field(ge=-MAX_LINEAR_MPS, le=MAX_LINEAR_MPS, allow_inf_nan=False,
                                   description="forward speed, m/s")]
    angular: Annotated[float, Field(ge=-MAX_ANGULAR_RPS, le=MAX_ANGULAR_RPS, allow_inf_nan=False,
                                    description="turn rate, rad/s, counter-clockwise positive")]


class EstopBody(_Body):
    """Engage (true) or release (false) the latched emergency stop."""

    engaged: StrictBool


class RecordBody(_Body):
    """Start (true) or stop (false) recording every topic to an MCAP file in the record directory."""

    recording: StrictBool
    name: Annotated[str | None, Field(default=None, pattern=r"^[A-Za-z0-9_.-]{1,80}\.mcap$",
                                      description="file name in the record directory; default: a timestamp")]


class WsCmdVel(CmdVelBody):
    """WebSocket teleop message."""

    type: Literal["cmd_vel"]


class WsEstop(EstopBody):
    """WebSocket e-stop message."""

    type: Literal["estop"]


WS_MESSAGE: TypeAdapter[WsCmdVel | WsEstop] = TypeAdapter(
    Annotated[WsCmdVel | WsEstop, Field(discriminator="type")]
)


# --- helpers ------------------------------------------------------------------------------------------


def error_response(status: int, error: str, detail: Any = None) -> web.Response:
    """The JSON error body every 4xx/5xx answer carries."""
    return web.json_response({"error": error, "detail": detail}, status=status)


def _validation_detail(err: ValidationError) -> list[dict[str, Any]]:
    return [{"field": ".".join(str(p) for p in e["loc"]), "problem": e["msg"]} for e in err.errors()]


class TokenBucket:
    """Per-client command rate limit: `rate_hz` sustained, bursts up to one second's worth."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.tokens = rate_hz
        self.stamp = time.monotonic()

    def take(self) -> bool:
        """True when the client may send one more command now."""
        now = time.monotonic()
        self.tokens = min(self.rate_hz, self.tokens + (now - self.stamp) * self.rate_hz)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class StateCache:
    """Builds the state document at most once per `min_period_s`, shared by every client."""

    def __init__(self, bus: Bus, runtime: Runtime, min_period_s: float) -> None:
        self.bus, self.runtime, self.min_period_s = bus, runtime, min_period_s
        self._doc: dict[str, Any] | None = None
        self._text = ""
        self._built = -1.0

    def text(self) -> str:
        """The current `{"type": "state", ...}` message, serialised."""
        now = time.monotonic()
        if self._doc is None or now - self._built >= self.min_period_s:
            self._doc = build_state(self.bus, self.runtime)
            self._text = json.dumps({"type": "state", **self._doc}, separators=(",", ":"))
            self._built = now
        return self._text

    def doc(self) -> dict[str, Any]:
        """The current state document."""
        self.text()
        assert self._doc is not None
        return self._doc


STATE_CACHE = web.AppKey("state_cache", StateCache)


def _token_ok(request: web.Request, allow_query: bool) -> bool:
    expected = request.app[RUNTIME].token.encode()
    header = request.headers.get("Authorization", "")
    supplied = ""
    if header.startswith("Bearer "):
        supplied = header[len("Bearer "):].strip()
    elif allow_query:
        supplied = request.query.get("token", "")
    # compare_digest: the time taken does not reveal how much of the token was right.
    return bool(supplied) and hmac.compare_digest(supplied.encode(), expected)


Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def requires_token(handler: Handler) -> Handler:
    """Answer 401 unless the request carries the bearer token."""

    async def wrapped(request: web.Request) -> web.StreamResponse:
        if not _token_ok(request, allow_query=request.path == "/api/ws"):
            resp = error_response(401, "unauthorized", "send Authorization: Bearer TOKEN (the token is in the "
                                  "daemon's start-up log line event=serving)")
            resp.headers["WWW-Authenticate"] = 'Bearer realm="roverd"'
            return resp
        return await handler(request)

    wrapped.__name__ = handler.__name__
    wrapped.__doc__ = handler.__doc__
    return wrapped


@web.middleware
async def json_errors(request: web.Request, handler: Handler) -> web.StreamResponse:
    """Turn aiohttp's HTTP errors (404, 405, 413, ...) into the JSON error shape."""
    try:
        return await handler(request)
    except web.HTTPException as exc:
        if exc.status < 400:
            raise
        detail = exc.text if exc.text and not exc.text.startswith(f"{exc.status}:") else None
        resp = error_response(exc.status, exc.reason.lower().replace(" ", "_"), detail)
        # Keep the headers the error carries (405's Allow is required by RFC 9110), not its text body's type.
        for name, value in exc.headers.items():
            if name.lower() not in ("content-type", "content-length"):
                resp.headers[name] = value
        return resp


def _client_key(request: web.Request) -> str:
    return request.remote or "unknown"


def _allow_command(request: web.Request) -> web.Response | None:
    """None if a motion command may be processed now; else the error response to send."""
    rt = request.app[RUNTIME]
    if not rt.accepting_commands:
        return error_response(503, "shutting_down", "the daemon is stopping and refuses motion commands")
    buckets = request.app[LIMITER]
    key = _client_key(request)
    bucket = buckets.get(key)
    if bucket is None:
        if len(buckets) > 1000:
            buckets.clear()  # bound memory against a client that rotates addresses
        bucket = buckets[key] = TokenBucket(rt.config.api.cmd_rate_limit_hz)
    if not bucket.take():
        return error_response(429, "rate_limited", f"at most {rt.config.api.cmd_rate_limit_hz:g} commands/s")
    return None


async def _read_body(request: web.Request, model: type[_Body]) -> _Body | web.Response:
    try:
        raw = await request.read()
    except web.HTTPRequestEntityTooLarge:
        limit = request.app[RUNTIME].config.api.max_body_bytes
        return error_response(413, "body_too_large", f"request bodies are limited to {limit} bytes")
    try:
        data = json.loads(raw or b"null")
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return error_response(422, "invalid_json", str(exc))
    try:
        return model.model_validate(data)
    except ValidationError as err:
        return error_response(422, "invalid_body", _validation_detail(err))


def publish_cmd(rt: Runtime, linear: float, angular: float, source: Literal["api", "ws"]) -> None:
    """Publish a teleop command on cmd/vel and note it for the state document's mode."""
    rt.bus.get(CMD_VEL).publish(CmdVel(t=time.monotonic(), linear_mps=linear, angular_rps=angular, source=source))
    rt.last_teleop_t = time.monotonic()


def set_estop(rt: Runtime, engaged: bool, source: str) -> None:
    """Engage or release the latched e-stop."""
    if rt.safety is None:
        raise web.HTTPServiceUnavailable(text="no safety node in this daemon")
    if engaged:
        rt.safety.engage_estop(source)
    else:
        rt.safety.release_estop(source)


# --- handlers -------------------------------------------------------------------------------------------


async def health(request: web.Request) -> web.Response:
    """GET /api/health: ok when every configured link is connected, degraded otherwise."""
    rt = request.app[RUNTIME]
    links = {name: dict(info) for name, info in rt.links.items()}
    ok = all(bool(info.get("connected")) for info in links.values() if info.get("configured", True))
    return web.json_response(
        {"status": "ok" if ok else "degraded", "links": links, "uptime_s": round(rt.uptime_s(), 3)}
    )


async def metrics_handler(request: web.Request) -> web.Response:
    """GET /metrics: Prometheus text format."""
    body = metrics.render(request.app[REGISTRY])
    return web.Response(body=body, headers={"Content-Type": CONTENT_TYPE_LATEST})


@requires_token
async def get_state(request: web.Request) -> web.Response:
    """GET /api/state: the state document."""
    return web.json_response(request.app[STATE_CACHE].doc())


@requires_token
async def post_cmd_vel(request: web.Request) -> web.Response:
    """POST /api/cmd_vel: hold a velocity for the deadman timeout."""
    body = await _read_body(request, CmdVelBody)
    if isinstance(body, web.Response):
        return body
    refused = _allow_command(request)
    if refused is not None:
        return refused
    assert isinstance(body, CmdVelBody)
    rt = request.app[RUNTIME]
    if rt.safety is not None and rt.safety.estop and (body.linear or body.angular):
        return error_response(409, "estop_engaged", "release the e-stop first (POST /api/estop engaged=false)")
    publish_cmd(rt, body.linear, body.angular, "api")
    return web.json_response({"accepted": True, "hold_s": rt.config.drive.deadman_timeout_s})


@requires_token
async def post_estop(request: web.Request) -> web.Response:
    """POST /api/estop: engage or release the latched e-stop."""
    body = await _read_body(request, EstopBody)
    if isinstance(body, web.Response):
        return body
    assert isinstance(body, EstopBody)
    set_estop(request.app[RUNTIME], body.engaged, f"http:{_client_key(request)}")
    return web.json_response({"estop": body.engaged})


def _record_status(rt: Runtime) -> dict[str, Any]:
    if rt.recorder is None:
        return {"recording": False, "available": False}
    st = rt.recorder.status()
    return {"recording": st.recording, "available": True, "path": st.path, "files": st.files,
            "messages": st.messages, "bytes": st.bytes, "dropped": st.dropped, "error": st.error}


@requires_token
async def get_record(request: web.Request) -> web.Response:
    """GET /api/record: the recorder's state."""
    return web.json_response(_record_status(request.app[RUNTIME]))


@requires_token
async def post_record(request: web.Request) -> web.Response:
    """POST /api/record: start or stop a recording."""
    body = await _read_body(request, RecordBody)
    if isinstance(body, web.Response):
        return body
    assert isinstance(body, RecordBody)
    rt = request.app[RUNTIME]
    if rt.recorder is None:
        return error_response(503, "no_recorder", "this daemon has no recorder")
    if body.recording:
        name = body.name or time.strftime("roverd-%Y%m%d-%H%M%S.mcap")
        directory = Path(rt.config.record.directory)
        try:
            await asyncio.to_thread(directory.mkdir, parents=True, exist_ok=True)
            # On the loop: it subscribes to the bus. A chosen name never replaces a recording; the default
            # (a timestamp, the same for two starts in one second) takes a free variant instead.
            path = rt.recorder.start(directory / name, unique=body.name is None)
        except FileExistsError:
            return error_response(409, "recording_exists", f"{name} already exists in the record directory: "
                                  "choose another name (recordings are never overwritten)")
        except OSError as exc:
            return error_response(507, "cannot_record", f"{directory / name}: {exc.strerror or exc}")
        log.info("event=recording_started path=%s", path)
    else:
        files = rt.recorder.stop()
        log.info("event=recording_stopped files=%s", ",".join(str(f) for f in files))
    return web.json_response(_record_status(rt))


def _origin_allowed(request: web.Request) -> bool:
    origin = request.headers.get("Origin")
    if origin is None:
        return True  # not a browser (curl, python scripts): the token still guards it
    own = f"{request.scheme}://{request.host}"
    allowed = {own, *request.app[RUNTIME].config.api.allowed_origins}
    return origin in allowed


@requires_token
async def websocket(request: web.Request) -> web.StreamResponse:
    """GET /api/ws: state pushed at state_rate_hz; teleop and e-stop messages from the client."""
    if not _origin_allowed(request):
        log.warning("event=ws_refused reason=origin origin=%s", request.headers.get("Origin"))
        return error_response(403, "forbidden_origin", "WebSocket Origin must be this server's own")
    rt = request.app[RUNTIME]
    cfg = rt.config.api
    ws = web.WebSocketResponse(heartbeat=cfg.ws_heartbeat_s, max_msg_size=cfg.max_body_bytes)
    await ws.prepare(request)
    request.app[CLIENTS].add(ws)
    client = f"{_client_key(request)}:{id(ws):x}"
    log.info("event=ws_open client=%s", client)
    bucket = TokenBucket(cfg.cmd_rate_limit_hz)
    sent_motion = False
    sender = asyncio.create_task(_run_state_sender(ws, request, client), name=f"ws_sender_{client}")
    try:
        async for msg in ws:
            if msg.type != WSMsgType.TEXT:
                if msg.type == WSMsgType.BINARY:
                    await ws.send_json({"type": "error", "error": "binary_not_supported", "detail": None})
                continue
            reply = _handle_ws_text(rt, msg.data, bucket, client)
            if reply is not None:
                await ws.send_json(reply)
            elif '"cmd_vel"' in msg.data:
                sent_motion = True
    finally:
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sender
        request.app[CLIENTS].discard(ws)
        if sent_motion and rt.accepting_commands:
            # The teleop client is gone: stop now rather than wait for the deadman.
            publish_cmd(rt, 0.0, 0.0, "ws")
        log.info("event=ws_closed client=%s code=%s", client, ws.close_code)
    return ws


def _handle_ws_text(rt: Runtime, text: str, bucket: TokenBucket, client: str) -> dict[str, Any] | None:
    """Apply one client message; returns an error message to send back, or None when accepted."""
    try:
        msg = WS_MESSAGE.validate_json(text)
    except ValidationError as err:
        return {"type": "error", "error": "invalid_message", "detail": _validation_detail(err)}
    if isinstance(msg, WsEstop):
        set_estop(rt, msg.engaged, f"ws:{client}")
        return None
    if not rt.accepting_commands:
        return {"type": "error", "error": "shutting_down", "detail": None}
    if not bucket.take():
        return {"type": "error", "error": "rate_limited", "detail": f"at most {bucket.rate_hz:g} commands/s"}
    if rt.safety is not None and rt.safety.estop and (msg.linear or msg.angular):
        return {"type": "error", "error": "estop_engaged", "detail": "release the e-stop first"}
    publish_cmd(rt, msg.linear, msg.angular, "ws")
    return None


async def _run_state_sender(ws: web.WebSocketResponse, request: web.Request, client: str) -> None:
    """Push state at the configured rate; skip frames while the client's buffer is full; close if it lags."""
    rt = request.app[RUNTIME]
    cache = request.app[STATE_CACHE]
    period = 1.0 / min(rt.config.api.state_rate_hz, 30.0)
    lag_since: float | None = None
    loop = asyncio.get_running_loop()
    next_tick = loop.time()
    transport = request.transport
    while not ws.closed:
        buffered = transport.get_write_buffer_size() if transport is not None else 0
        if buffered > SLOW_CLIENT_BUFFER_BYTES:
            lag_since = lag_since or time.monotonic()
            if time.monotonic() - lag_since > rt.config.api.ws_lag_close_s:
                log.warning("event=ws_slow_client_closed client=%s buffered=%d", client, buffered)
                await ws.close(code=WSCloseCode.TRY_AGAIN_LATER, message=b"too slow")
                return
        else:
            lag_since = None
            try:
                await ws.send_str(cache.text())
            except (ConnectionError, RuntimeError):
                return
        next_tick += period
        delay = next_tick - loop.time()
        if delay < -period:
            next_tick = loop.time()
        await asyncio.sleep(max(delay, 0.0))


async def page(request: web.Request) -> web.StreamResponse:
    """GET / and its static files: the joystick page (no build step, nothing from a CDN)."""
    name = request.match_info.get("name", "index.html")
    path = (WEB_DIR / name).resolve()
    if path.parent != WEB_DIR or not path.is_file():
        raise web.HTTPNotFound()
    resp = web.FileResponse(path)
    resp.headers["Cache-Control"] = "no-cache"
    resp.headers["X-Content-Type-Options"] = "nosniff"
    return resp


async def openapi(request: web.Request) -> web.Response:
    """GET /api/openapi.json: the OpenAPI 3 description of the API."""
    return web.json_response(openapi_document())


async def _close_websockets(app: web.Application) -> None:
    registered: set[web.WebSocketResponse] = app[CLIENTS]
    clients = list(registered)
    await asyncio.gather(
        *(ws.close(code=WSCloseCode.GOING_AWAY, message=b"server shutdown") for ws in clients),
        return_exceptions=True,
    )


def create_app(bus: Bus, config: Config, runtime: Runtime | None = None) -> web.Application:
    """Build the aiohttp application for a bus and config (tests build it without running the daemon)."""
    rt = runtime if runtime is not None else Runtime(config=config, bus=bus)
    if not rt.token:
        rt.token = config.api.token or ""
    app = web.Application(client_max_size=config.api.max_body_bytes, middlewares=[json_errors])
    app[RUNTIME] = rt
    app[REGISTRY] = metrics.make_registry(rt)
    app[CLIENTS] = set()
    app[LIMITER] = {}
    app[STATE_CACHE] = StateCache(bus, rt, min_period_s=1 / 30)
    app.on_shutdown.append(_close_websockets)
    r = app.router
    r.add_get("/", page)
    r.add_get("/api/health", health)
    r.add_get("/api/state", get_state)
    r.add_post("/api/cmd_vel", post_cmd_vel)
    r.add_post("/api/estop", post_estop)
    r.add_get("/api/record", get_record)
    r.add_post("/api/record", post_record)
    r.add_get("/api/openapi.json", openapi)
    r.add_get("/api/ws", websocket)
    r.add_get("/metrics", metrics_handler)
    r.add_get("/{name:[A-Za-z0-9_.-]+\\.(?:js|css|html|svg|png|ico|webmanifest)}", page)
    return app


def openapi_document() -> dict[str, Any]:
    """OpenAPI 3.1 for every endpoint, request bodies generated from the pydantic models."""
    schemas: dict[str, Any] = {}
    for model in (CmdVelBody, EstopBody, RecordBody):
        schemas[model.__name__] = model.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas["Error"] = {
        "type": "object",
        "required": ["error", "detail"],
        "properties": {"error": {"type": "string"}, "detail": {}},
    }
    err = {"description": "error", "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}
    auth: list[dict[str, list[str]]] = [{"bearer": []}]

    def body(name: str) -> dict[str, Any]:
        return {"required": True,
                "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{name}"}}}}

    json_ok = {"description": "ok", "content": {"application/json": {"schema": {"type": "object"}}}}
    return {
        "openapi": "3.1.0",
        "info": {"title": "roverd", "version": "1", "description": "Drive and watch the rover."},
        "components": {
            "schemas": schemas,
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
        },
        "paths": {
            "/api/health": {"get": {"summary": "link health", "responses": {"200": json_ok}}},
            "/api/state": {"get": {"summary": "the state document", "security": auth,
                                   "responses": {"200": json_ok, "401": err}}},
            "/api/cmd_vel": {"post": {
                "summary": "hold a velocity for the deadman timeout (default 0.5 s)", "security": auth,
                "requestBody": body("CmdVelBody"),
                "responses": {"200": json_ok, "401": err, "409": err, "413": err, "422": err, "429": err,
                              "503": err}}},
            "/api/estop": {"post": {
                "summary": "engage or release the latched e-stop", "security": auth,
                "requestBody": body("EstopBody"),
                "responses": {"200": json_ok, "401": err, "413": err, "422": err}}},
            "/api/record": {
                "get": {"summary": "the recorder's state", "security": auth, "responses": {"200": json_ok, "401": err}},
                "post": {"summary": "start or stop recording to MCAP", "security": auth,
                         "requestBody": body("RecordBody"),
                         "responses": {"200": json_ok, "401": err, "409": err, "413": err, "422": err,
                                       "503": err, "507": err}}},
            "/api/openapi.json": {"get": {"summary": "this document", "responses": {"200": json_ok}}},
            "/api/ws": {"get": {"summary": "WebSocket: state at up to 30 Hz; send cmd_vel and estop messages",
                                "security": auth, "parameters": [{"name": "token", "in": "query",
                                                                  "schema": {"type": "string"}}],
                                "responses": {"101": {"description": "upgrade"}, "400": err, "401": err,
                                              "403": err}}},
            "/metrics": {"get": {"summary": "Prometheus metrics",
                                 "responses": {"200": {"description": "text",
                                                       "content": {"text/plain": {"schema": {"type": "string"}}}}}}},
        },
    }

