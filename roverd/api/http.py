"""The API's HTTP protocol layer: how a connection is served, refused and logged, below the route handlers.

aiohttp's own error path answers a malformed request with a text body quoting the offending line and logs that
line with a traceback at error level. A request line or header can carry the token (`?token=` on the
WebSocket URL, `Authorization: Bearer`), so roverd never lets that path run: `ApiRequestHandler` answers every
protocol-level refusal with the JSON error shape, logs only the remote address, the status and the kind of
error (never request text), and rate-limits that warning per client. The same class makes sure WebSocket
clients mask their frames. `ApiRunner` is the only way the daemon and the tests serve the app, so both see
the same behaviour.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Mapping
from http import HTTPStatus
from typing import Any, cast

from aiohttp import web

log = logging.getLogger("roverd.api")

WARN_PERIOD_S = 60.0
MAX_WARNED_CLIENTS = 1024


class Refusals:
    """Counts every refused input by reason; warns about a client at most once per `period_s`.

    Malformed input is expected on a network port (scanners, broken clients): each refusal is counted for
    /metrics, and a log line says that a client misbehaves, with how many refusals the previous minute hid,
    so that no sender can make the log grow faster than one line per minute.
    """

    def __init__(self, period_s: float = WARN_PERIOD_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.period_s = period_s
        self.clock = clock
        self.counts: Counter[str] = Counter()
        self._warned: dict[str, tuple[float, int]] = {}  # client -> (time of its last warning, hidden since)

    def count(self, reason: str) -> None:
        """Count one refusal that needs no log line (a client bug answered with a 4xx)."""
        self.counts[reason] += 1

    def warn(self, client: str, reason: str, **fields: object) -> None:
        """Count one refusal and log it as a warning unless this client was warned about within the period."""
        self.counts[reason] += 1
        now = self.clock()
        last = self._warned.get(client)
        if last is not None and now - last[0] < self.period_s:
            self._warned[client] = (last[0], last[1] + 1)
            return
        if last is None and len(self._warned) >= MAX_WARNED_CLIENTS:
            self._warned = {k: v for k, v in self._warned.items() if now - v[0] < self.period_s}
        self._warned[client] = (now, 0)
        extra = "".join(f" {k}={v}" for k, v in fields.items())
        log.warning("event=input_refused client=%s reason=%s%s hidden=%d", client, reason, extra,
                    last[1] if last is not None else 0)


# Fixed descriptions for the parser's errors: its own messages quote the request bytes, which may hold the token.
_PARSE_ERRORS = {
    "BadHttpMethod": "not an HTTP request",
    "BadStatusLine": "malformed request line",
    "InvalidURLError": "malformed request target",
    "LineTooLong": "request line or header too long",
    "InvalidHeader": "malformed header",
    "BadHttpMessage": "malformed request line or header",
    "ContentLengthError": "body shorter than its Content-Length",
    "TransferEncodingError": "malformed chunked body",
    "ContentEncodingError": "body does not decode with its Content-Encoding",
}


def _error_body(status: int, detail: str | None) -> web.Response:
    try:
        error = HTTPStatus(status).phrase.lower().replace(" ", "_")
    except ValueError:
        error = "error"
    return web.json_response({"error": error, "detail": detail}, status=status)


class ApiRequestHandler(web.RequestHandler):
    """aiohttp's connection protocol with roverd's refusal path and a masking check on WebSocket frames."""

    __slots__ = ("_refusals",)

    def __init__(self, manager: web.Server, refusals: Refusals, **kwargs: Any) -> None:
        super().__init__(manager, **kwargs)
        self._refusals = refusals

    def _client(self) -> str:
        peer = self.peername
        if isinstance(peer, tuple) and peer:
            return str(peer[0])
        return "unknown"

    def handle_error(self, request: Any, status: int = 500, exc: BaseException | None = None,
                     message: str | None = None) -> web.StreamResponse:
        """Answer a request aiohttp or a handler could not complete, without logging any of its text."""
        if request.writer.output_size > 0:
            # Part of a response is on the wire: nothing can be answered any more (aiohttp's own rule).
            raise ConnectionError("response already started")
        if isinstance(exc, ConnectionError):
            # The client went away mid-request: nobody to answer, nothing wrong on our side.
            log.debug("event=client_gone client=%s", self._client())
            detail = None
        elif status >= 500:
            # A bug in roverd, not bad input: the traceback is wanted. The query string is left out (the
            # WebSocket token travels there); the path is quoted, so it cannot forge a log line.
            log.error("event=http_error status=%d method=%s path=%s", status, json.dumps(request.method[:16]),
                      json.dumps(request.path[:200]), exc_info=exc)
            detail = None
        else:
            kind = type(exc).__name__ if exc is not None else "unknown"
            detail = _PARSE_ERRORS.get(kind, "malformed request")
            self._refusals.warn(self._client(), "bad_request", status=status, kind=kind)
        resp = _error_body(status, detail)
        resp.force_close()
        return resp

    def log_exception(self, *args: Any, **kwargs: Any) -> None:
        """aiohttp's last-resort log: quiet for a client's broken body or vanished socket, else an error."""
        exc = kwargs.get("exc_info")
        if isinstance(exc, web.RequestPayloadError | ConnectionError):
            # Raised while draining the unread body of a request that was already answered (a body that does
            # not decode, a peer that left): the refusal was counted when it was answered.
            log.debug("event=client_body_dropped client=%s kind=%s", self._client(), type(exc).__name__)
            return
        # aiohttp passes fixed texts here ("Unhandled exception"); a traceback is wanted: this is a bug.
        log.error("event=http_internal_error what=%s", args[0] if args else "", exc_info=exc)

    def set_parser(self, parser: Any, data_received_cb: Callable[[], None] | None = None) -> None:
        """Install a WebSocket frame parser, behind the masking check RFC 6455 asks of a server."""
        # aiohttp types the parameter as its reader class; the protocol only calls feed_data and feed_eof.
        super().set_parser(cast(Any, MaskedFramesOnly(parser)), data_received_cb)


# A text frame with a reserved opcode (0x3), masked with a zero key. RFC 6455 5.2 obliges the reader to fail
# the connection with 1002 on it; see MaskedFramesOnly for why we hand it one.
_PROTOCOL_ERROR_FRAME = b"\x83\x80\x00\x00\x00\x00"


class MaskedFramesOnly:
    """Feeds aiohttp's WebSocket reader only frames whose mask bit is set, as RFC 6455 5.1 requires of clients.

    aiohttp's reader (a compiled class in the installed version) unmasks masked frames and accepts unmasked
    ones; it has no option to refuse them and no way to be handed an error from outside. This wrapper tracks
    frame boundaries (header, extended length, mask key, payload) without copying payloads, and on the first
    unmasked frame passes the reader the shortest frame RFC 6455 obliges it to refuse: the reader then fails
    the connection itself, with close code 1002 (protocol error), exactly as for any other protocol violation.
    """

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self._head = bytearray()  # header bytes of the frame being read, once its first two bytes are known
        self._held = b""  # a frame's first byte at the end of a read: held back until its second byte arrives
        self._skip = 0  # payload bytes of the current frame still to pass through
        self._failed = False

    def feed_eof(self) -> None:
        """Pass the end of the stream on."""
        self._inner.feed_eof()

    def feed_data(self, data: bytes) -> tuple[bool, bytes]:
        """Pass `data` on up to the first unmasked frame; from there on, a protocol error."""
        if self._failed:
            return True, b""
        if self._held:
            data, self._held = self._held + bytes(data), b""
        pos, n = 0, len(data)
        while pos < n:
            if self._skip:
                step = min(self._skip, n - pos)
                self._skip -= step
                pos += step
                continue
            if not self._head:
                if n - pos < 2:
                    # Hold the first byte back, so the reader never holds half a header when we refuse.
                    self._held = bytes(data[pos:])
                    return self._pass(data[:pos]) if pos else (False, b"")
                if not data[pos + 1] & 0x80:
                    return self._refuse(data[:pos])
            need = _header_len(self._head if len(self._head) >= 2 else data[pos:pos + 2])
            take = min(need - len(self._head), n - pos)
            self._head += data[pos:pos + take]
            pos += take
            if len(self._head) == need:
                self._skip = _payload_len(self._head)
                self._head.clear()
        return self._pass(data)

    def _pass(self, data: bytes) -> tuple[bool, bytes]:
        eof, tail = self._inner.feed_data(data)
        return bool(eof), bytes(tail)

    def _refuse(self, before: bytes) -> tuple[bool, bytes]:
        self._failed = True
        if before:
            eof, _ = self._pass(before)
            if eof:
                return True, b""
        return self._pass(_PROTOCOL_ERROR_FRAME)


def _header_len(head: bytes | bytearray) -> int:
    """Bytes of a client frame's header from its first two: 2, the extended length, and the 4-byte mask key."""
    length = head[1] & 0x7F
    return 2 + (2 if length == 126 else 8 if length == 127 else 0) + (4 if head[1] & 0x80 else 0)


def _payload_len(head: bytes | bytearray) -> int:
    length = head[1] & 0x7F
    if length == 126:
        return int.from_bytes(head[2:4], "big")
    if length == 127:
        return int.from_bytes(head[2:10], "big")
    return length


PROTOCOL_ARGS = web.AppKey("protocol_args", dict[str, Any])  # RequestHandler arguments the app asks for


class ApiServer(web.Server):
    """aiohttp's low-level server, making `ApiRequestHandler` protocols from arguments it is given.

    aiohttp's Server has no parameter for the protocol class, so `__call__` builds ours; the RequestHandler
    arguments (timeouts, access log) are the ones passed here, not read back from aiohttp.
    """

    def __init__(self, app_handler: Callable[[web.BaseRequest], Awaitable[web.StreamResponse]], *,
                 request_factory: Any, refusals: Refusals, protocol_args: Mapping[str, Any],
                 handler_cancellation: bool = False) -> None:
        super().__init__(self._json_errors, request_factory=request_factory,
                         handler_cancellation=handler_cancellation, **protocol_args)
        self._app_handler = app_handler
        self._protocol_args = dict(protocol_args)
        self._protocol_loop = asyncio.get_running_loop()
        self.refusals = refusals

    async def _json_errors(self, request: web.BaseRequest) -> web.StreamResponse:
        """The app's answer; an HTTP error raised before its middlewares run, in the JSON error shape too.

        aiohttp answers an `Expect` header before any middleware: an unknown expectation (on any path, matched
        or not) raises 417 with a text body quoting the header, and one that is not UTF-8 fails while building
        that text. Only 100-continue means anything to HTTP/1.1 (RFC 9110 10.1.1): anything else is refused
        here, before aiohttp reads it.
        """
        expect = request.headers.get("Expect")
        if expect is not None and expect.strip().lower() != "100-continue":
            self.refusals.count("expectation_failed")
            resp = _error_body(417, "the only expectation understood is 100-continue")
            resp.force_close()
            return resp
        try:
            return await self._app_handler(request)
        except web.HTTPException as exc:
            if exc.status < 400:
                raise
            self.refusals.count(HTTPStatus(exc.status).phrase.lower().replace(" ", "_"))
            resp = _error_body(exc.status, None)
            for name, value in exc.headers.items():
                if name.lower() not in ("content-type", "content-length"):
                    resp.headers[name] = value
            return resp

    def __call__(self) -> ApiRequestHandler:
        """A protocol for one new connection."""
        return ApiRequestHandler(self, self.refusals, loop=self._protocol_loop, **self._protocol_args)


REFUSALS = web.AppKey("refusals", Refusals)


class ApiRunner(web.AppRunner):
    """An AppRunner whose connections use ApiRequestHandler (the app must carry a `REFUSALS` entry).

    AppRunner starts the app and makes aiohttp's own Server for it; its request handler and request factory
    (public attributes) are served by an ApiServer made with `protocol_args`.
    """

    def __init__(self, app: web.Application, protocol_args: Mapping[str, Any], **kwargs: Any) -> None:
        super().__init__(app, **kwargs)
        self._protocol_args = dict(protocol_args)

    async def _make_server(self) -> web.Server:
        plain = await super()._make_server()
        return ApiServer(plain.request_handler, request_factory=plain.request_factory, refusals=self.app[REFUSALS],
                         protocol_args=self._protocol_args, handler_cancellation=False)


_RUNNER_ARGS = frozenset({"shutdown_timeout"})  # BaseRunner's own; every other argument is the protocol's


def make_runner(app: web.Application, **kwargs: Any) -> ApiRunner:
    """The runner the daemon and the tests serve the API with.

    No access log: request lines carry the WebSocket token. No handler cancellation (aiohttp's default): a
    handler that started something (a recording) finishes it even if its client left; reads from a vanished
    client fail at once and are answered without a traceback. Each connection's RequestHandler gets the app's
    `PROTOCOL_ARGS` (its timeouts), then `kwargs` but `shutdown_timeout`, which is the runner's.
    """
    runner_args = {k: v for k, v in kwargs.items() if k in _RUNNER_ARGS}
    kwargs.pop("handler_cancellation", None)  # never: see above
    app_args: dict[str, Any] = app[PROTOCOL_ARGS] if PROTOCOL_ARGS in app else {}
    protocol = {"access_log": None, "debug": False, **app_args,
                **{k: v for k, v in kwargs.items() if k not in _RUNNER_ARGS}}
    return ApiRunner(app, protocol, handle_signals=False, **runner_args)
