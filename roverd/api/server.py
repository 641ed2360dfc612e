"""The HTTP and WebSocket API (contract in DESIGN.md): `create_app(bus, config)` builds it, app.py runs it.

Safety rules that shape this file:
- nothing that moves the rover works without the token (constant-time compare), and a WebSocket from an
  Origin other than the addresses this server is reached at (or configured ones) is refused before the upgrade;
- every body is parsed and validated by a pydantic model in one step (bounded nesting, strict types); invalid
  input answers 4xx with {"error", "detail"}, is counted, and publishes nothing; decisions are taken on the
  parsed, typed message only, never on raw text;
- motion commands are rate-limited per client address across all its connections (roverd/api/limits.py);
- a motion command only holds for the deadman timeout (the drive node enforces it); a WebSocket teleop client
  that disconnects publishes a zero command at once instead of waiting for the deadman;
- a slow WebSocket client misses state frames (latest-value semantics) and never slows anyone else;
- what the protocol layer refuses (malformed requests, unmasked frames) is answered and logged by
  roverd/api/http.py, which never logs request text.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import logging
import socket
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any, Literal

from aiohttp import WSCloseCode, WSMsgType, web
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry
from pydantic import BaseModel, ConfigDict, Field, StrictBool, TypeAdapter, ValidationError

from roverd.api import metrics
from roverd.api.http import PROTOCOL_ARGS, REFUSALS, Refusals
from roverd.api.limits import ClientLimits
from roverd.api.state import build_state, public_links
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
LIMITS = web.AppKey("limits", ClientLimits)
STATIC: web.AppKey[dict[str, Path]] = web.AppKey("static")
PUBLIC_REGISTRY = web.AppKey("public_registry", CollectorRegistry)
ERROR_KEY = web.ResponseKey("roverd_error", str)  # error_response notes its error name here, for the counters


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
    resp = web.json_response({"error": error, "detail": detail}, status=status)
    resp[ERROR_KEY] = error
    return resp


def _validation_detail(err: ValidationError) -> list[dict[str, Any]]:
    return [{"field": ".".join(str(p) for p in e["loc"]), "problem": e["msg"]} for e in err.errors()]


class StateCache:
    """Builds the state document at most once per `min_period_s`, shared by every client."""

    def __init__(self, bus: Bus, runtime: Runtime, min_period_s: float) -> None:
        self.bus, self.runtime, self.min_period_s = bus, runtime, min_period_s
        self._doc: dict[str, Any] | None = None
        self._text = ""
        self._built = -1.0

    def text(self) -> str:
        """The current `{"type": "state", ...}` message, serialised."""
        now = self.runtime.clock.now()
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
    # Bytes that are not UTF-8 reach us as lone surrogates (aiohttp decodes headers with surrogateescape);
    # surrogatepass turns any str into bytes, which then simply do not match. compare_digest: the time taken
    # does not reveal how much of the token was right.
    return bool(supplied) and hmac.compare_digest(supplied.encode("utf-8", "surrogatepass"), expected)


Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def requires_token(handler: Handler) -> Handler:
    """Answer 401 unless the request carries the bearer token."""

    async def wrapped(request: web.Request) -> web.StreamResponse:
        if not _token_ok(request, allow_query=request.path == "/api/ws"):
            request.app[REFUSALS].warn(_client_key(request), "unauthorized", route=_route(request))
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
    """Turn aiohttp's HTTP errors (404, 405, 413, ...) into the JSON error shape; count every refusal."""
    try:
        resp = await handler(request)
    except web.HTTPException as exc:
        if exc.status < 400:
            raise
        detail = exc.text if exc.text and not exc.text.startswith(f"{exc.status}:") else None
        resp = error_response(exc.status, exc.reason.lower().replace(" ", "_"), detail)
        # Keep the headers the error carries (405's Allow is required by RFC 9110), not its text body's type.
        for name, value in exc.headers.items():
            if name.lower() not in ("content-type", "content-length"):
                resp.headers[name] = value
    error = resp.get(ERROR_KEY)
    if error is not None and error != "unauthorized":  # 401s were counted where they were refused
        request.app[REFUSALS].count(error)
    return resp


def _client_key(request: web.Request) -> str:
    return request.remote or "unknown"


def _route(request: web.Request) -> str:
    """The matched route's own pattern, for logs: fixed text, unlike the client's path."""
    resource = request.match_info.route.resource
    return resource.canonical if resource is not None else "?"


def _allow_command(request: web.Request) -> web.Response | None:
    """None if a motion command may be processed now; else the error response to send."""
    rt = request.app[RUNTIME]
    if not rt.accepting_commands:
        return error_response(503, "shutting_down", "the daemon is stopping and refuses motion commands")
    if not request.app[LIMITS].take_command(_client_key(request)):
        return error_response(429, "rate_limited",
                              f"at most {rt.config.api.cmd_rate_limit_hz:g} commands/s per client")
    return None


async def _read_body(request: web.Request, model: type[_Body]) -> _Body | web.Response:
    cfg = request.app[RUNTIME].config.api
    try:
        async with asyncio.timeout(cfg.body_timeout_s):
            raw = await request.read()
    except web.HTTPRequestEntityTooLarge:
        return error_response(413, "body_too_large", f"request bodies are limited to {cfg.max_body_bytes} bytes")
    except TimeoutError:
        request.app[REFUSALS].warn(_client_key(request), "body_timeout", route=_route(request))
        resp = error_response(408, "body_timeout", f"the body must arrive within {cfg.body_timeout_s:g} s")
        resp.force_close()  # the rest of the body may still come: this connection cannot be reused
        return resp
    except web.RequestPayloadError:
        # Content-Encoding that does not decode, a broken chunked encoding, a body cut short.
        resp = error_response(400, "invalid_body_encoding", "the body does not decode as its headers declare")
        resp.force_close()
        return resp
    try:
        # One step, in pydantic's JSON parser: nesting is bounded there (a deep document is invalid JSON,
        # not a RecursionError), and no intermediate Python object is built.
        return model.model_validate_json(raw)
    except ValidationError as err:
        if any(e["type"] == "json_invalid" for e in err.errors()):
            return error_response(422, "invalid_json", err.errors()[0]["msg"])
        return error_response(422, "invalid_body", _validation_detail(err))


def publish_cmd(rt: Runtime, linear: float, angular: float, source: Literal["api", "ws"]) -> None:
    """Publish a teleop command on cmd/vel, stamped on the daemon's clock (the drive node decides the mode)."""
    now = rt.clock.now()
    rt.bus.get(CMD_VEL).publish(CmdVel(t=now, linear_mps=linear, angular_rps=angular, source=source))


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
    """GET /api/health (public): ok when every configured link is connected; connected flags and counts only."""
    rt = request.app[RUNTIME]
    links = public_links(rt.bus)
    ok = all(info["connected"] for info in links.values() if info.get("configured", True))
    return web.json_response(
        {"status": "ok" if ok else "degraded", "links": links, "uptime_s": round(rt.uptime_s(), 3)}
    )


async def metrics_handler(request: web.Request) -> web.Response:
    """GET /metrics: Prometheus text; link and bus health for anyone, everything with the bearer token."""
    registry = request.app[REGISTRY] if _token_ok(request, allow_query=False) else request.app[PUBLIC_REGISTRY]
    return web.Response(body=metrics.render(registry), headers={"Content-Type": CONTENT_TYPE_LATEST})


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


LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_HOSTS = ("", "0.0.0.0", "::")


def _own_origins(request: web.Request) -> set[str]:
    """The Origins a page served by this socket can have, from what the server knows, never what the client says.

    The local address of the connection (for a wildcard bind: the interface address the client reached), the
    loopback names when that address is loopback, the configured host name, and this machine's host name
    (plain and mDNS `.local`); each with the local port.
    """
    api = request.app[RUNTIME].config.api
    sock = request.transport.get_extra_info("sockname") if request.transport is not None else None
    if not isinstance(sock, tuple) or len(sock) < 2:
        return set()
    address, port = str(sock[0]).split("%", 1)[0], int(sock[1])
    names = {address, socket.gethostname(), f"{socket.gethostname()}.local"}
    with contextlib.suppress(ValueError):
        if ipaddress.ip_address(address).is_loopback:
            names.update(LOOPBACK_NAMES)
    if api.host not in WILDCARD_HOSTS:
        names.add(api.host)
    origins = set()
    for name in names:
        host = f"[{name}]" if ":" in name else name
        origins.add(f"{request.scheme}://{host}:{port}".lower())
        if port == (443 if request.scheme == "https" else 80):
            origins.add(f"{request.scheme}://{host}".lower())
    return origins


def _origin_allowed(request: web.Request) -> bool:
    origin = request.headers.get("Origin")
    if origin is None:
        return True  # not a browser (curl, python scripts): the token still guards it
    configured = {o.lower() for o in request.app[RUNTIME].config.api.allowed_origins}
    return origin.lower() in configured or origin.lower() in _own_origins(request)


@requires_token
async def websocket(request: web.Request) -> web.StreamResponse:
    """GET /api/ws: state pushed at state_rate_hz; teleop and e-stop messages from the client."""
    key = _client_key(request)
    refusals = request.app[REFUSALS]
    if not _origin_allowed(request):
        refusals.warn(key, "ws_origin", origin=json.dumps(request.headers.get("Origin", "")[:200]))
        return error_response(403, "forbidden_origin", "WebSocket Origin must be this server's own")
    rt = request.app[RUNTIME]
    cfg = rt.config.api
    limits = request.app[LIMITS]
    full = limits.open_websocket(key)
    if full is not None:
        refusals.warn(key, f"ws_limit_{full}")
        if full == "total":
            return error_response(503, "too_many_websockets", f"at most {cfg.ws_max_total} WebSockets in all")
        return error_response(429, "too_many_websockets", f"at most {cfg.ws_max_per_client} WebSockets per client")
    try:
        return await _serve_websocket(request, rt, key)
    finally:
        limits.close_websocket(key)


async def _serve_websocket(request: web.Request, rt: Runtime, key: str) -> web.WebSocketResponse:
    cfg = rt.config.api
    refusals = request.app[REFUSALS]
    ws = web.WebSocketResponse(heartbeat=cfg.ws_heartbeat_s, max_msg_size=cfg.max_body_bytes)
    await ws.prepare(request)
    request.app[CLIENTS].add(ws)
    client = f"{key}:{id(ws):x}"
    log.info("event=ws_open client=%s", client)
    sent_motion = False
    sender = asyncio.create_task(_run_state_sender(ws, request, client), name=f"ws_sender_{client}")
    try:
        async for msg in ws:
            if msg.type == WSMsgType.TEXT:
                reply, moved = _handle_ws_text(request.app, msg.data, key, client)
                sent_motion = sent_motion or moved
                if reply is not None:
                    refusals.count(f"ws_{reply['error']}")
                    await ws.send_json(reply)
            elif msg.type == WSMsgType.BINARY:
                refusals.count("ws_binary_not_supported")
                await ws.send_json({"type": "error", "error": "binary_not_supported", "detail": None})
            elif msg.type == WSMsgType.ERROR:
                # aiohttp has already closed with the matching code (1002 protocol error, 1007 bad UTF-8,
                # 1009 too big); the exception's text is not logged, it may quote the frame.
                refusals.warn(key, "ws_protocol_error", code=ws.close_code)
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


def _handle_ws_text(app: web.Application, text: str, key: str, client: str) -> tuple[dict[str, Any] | None, bool]:
    """Apply one client message: (an error message to send back or None, whether a motion command went out)."""
    rt = app[RUNTIME]
    try:
        msg = WS_MESSAGE.validate_json(text)
    except ValidationError as err:
        return {"type": "error", "error": "invalid_message", "detail": _validation_detail(err)}, False
    if isinstance(msg, WsEstop):
        set_estop(rt, msg.engaged, f"ws:{client}")
        return None, False
    if not rt.accepting_commands:
        return {"type": "error", "error": "shutting_down", "detail": None}, False
    if not app[LIMITS].take_command(key):
        rate = rt.config.api.cmd_rate_limit_hz
        return {"type": "error", "error": "rate_limited", "detail": f"at most {rate:g} commands/s per client"}, False
    if rt.safety is not None and rt.safety.estop and (msg.linear or msg.angular):
        return {"type": "error", "error": "estop_engaged", "detail": "release the e-stop first"}, False
    publish_cmd(rt, msg.linear, msg.angular, "ws")
    return None, True


async def _run_state_sender(ws: web.WebSocketResponse, request: web.Request, client: str) -> None:
    """Push state at the configured rate; skip frames while the client's buffer is full; close if it lags."""
    rt = request.app[RUNTIME]
    cache = request.app[STATE_CACHE]
    period = 1.0 / min(rt.config.api.state_rate_hz, 30.0)
    lag_since: float | None = None
    clock = rt.clock
    next_tick = clock.now()
    transport = request.transport
    while not ws.closed:
        buffered = transport.get_write_buffer_size() if transport is not None else 0
        if buffered > SLOW_CLIENT_BUFFER_BYTES:
            lag_since = lag_since or clock.now()
            if clock.now() - lag_since > rt.config.api.ws_lag_close_s:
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
        delay = next_tick - clock.now()
        if delay < -period:
            next_tick = clock.now()
        await clock.sleep(max(delay, 0.0))


async def page(request: web.Request) -> web.StreamResponse:
    """GET / and its static files: the joystick page (no build step, nothing from a CDN)."""
    # Only the files listed when the app was built: a requested name never reaches the file system.
    path = request.app[STATIC].get(request.match_info.get("name", "index.html"))
    if path is None:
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
    api = config.api
    # aiohttp's keep-alive timer runs from the connection's start and from each answer, and closes the
    # connection if no complete request head has arrived by then: idle and stalled-header peers alike.
    # An unread body of a refused request is drained for at most the body timeout, then the connection closes.
    protocol_args = {"keepalive_timeout": api.idle_timeout_s, "lingering_time": api.body_timeout_s}
    app = web.Application(client_max_size=api.max_body_bytes, middlewares=[json_errors], handler_args=protocol_args)
    app[PROTOCOL_ARGS] = protocol_args  # what make_runner gives each connection
    refusals = Refusals()
    app[RUNTIME] = rt
    app[REFUSALS] = refusals
    app[REGISTRY] = metrics.make_registry(rt, refusals, public=False)
    app[PUBLIC_REGISTRY] = metrics.make_registry(rt, refusals, public=True)
    app[CLIENTS] = set()
    app[LIMITS] = ClientLimits(api.cmd_rate_limit_hz, api.ws_max_per_client, api.ws_max_total, clock=rt.clock)
    app[STATIC] = {p.name: p for p in WEB_DIR.iterdir() if p.is_file()}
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
                "responses": {"200": json_ok, "400": err, "401": err, "408": err, "409": err, "413": err,
                              "422": err, "429": err, "503": err}}},
            "/api/estop": {"post": {
                "summary": "engage or release the latched e-stop", "security": auth,
                "requestBody": body("EstopBody"),
                "responses": {"200": json_ok, "400": err, "401": err, "408": err, "413": err, "422": err}}},
            "/api/record": {
                "get": {"summary": "the recorder's state", "security": auth, "responses": {"200": json_ok, "401": err}},
                "post": {"summary": "start or stop recording to MCAP", "security": auth,
                         "requestBody": body("RecordBody"),
                         "responses": {"200": json_ok, "400": err, "401": err, "408": err, "409": err, "413": err,
                                       "422": err, "503": err, "507": err}}},
            "/api/openapi.json": {"get": {"summary": "this document", "responses": {"200": json_ok}}},
            "/api/ws": {"get": {"summary": "WebSocket: state at up to 30 Hz; send cmd_vel and estop messages",
                                "security": auth, "parameters": [{"name": "token", "in": "query",
                                                                  "schema": {"type": "string"}}],
                                "responses": {"101": {"description": "upgrade"}, "400": err, "401": err,
                                              "403": err, "429": err, "503": err}}},
            "/metrics": {"get": {"summary": "Prometheus metrics (the bearer token adds command and API counters)",
                                 "responses": {"200": {"description": "text",
                                                       "content": {"text/plain": {"schema": {"type": "string"}}}}}}},
        },
    }

