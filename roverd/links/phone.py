"""The phone link: IMU and GPS from SensorServer (WebSocket), SensaGram (UDP) or NMEA (TCP/UDP).

One `PhoneLink` per configured URL; several may run at once (a WebSocket for the IMU and NMEA for the GPS).
Each reads the clock once per message (`now`), decodes it and hands the reading to the link's one
`PhoneConversion` (`links/phone_conversion.py`: the clock mapping, the IMU pairing, the heading fallbacks and
the GPS gate), which publishes `phone/imu` and `phone/gps`. Bad input is counted and dropped; a lost
connection is reported and retried with backoff while the rest of the daemon carries on.

URL forms: ws://HOST:PORT (SensorServer), sensagram+udp://[HOST]:PORT, nmea+udp://[HOST]:PORT,
nmea+tcp://HOST:PORT. A UDP URL names the local address to listen on: empty means 127.0.0.1 (this machine
only), 0.0.0.0 or an interface address listens on the network. `?from=ADDR[,CIDR...]` accepts datagrams only
from those senders; the others are dropped and counted (`refused_senders`).

Bounded work, whatever the peers send: a datagram callback only appends to a bounded queue (the oldest is
dropped when it is full); the consumers handle at most `BATCH` messages per wake-up and then yield; and the
decoding itself is rate-limited per stream (NMEA lines, JSON messages per KiB, GPS fixes), far above what a
phone or receiver sends but far below a flood. Everything dropped unread is counted as `overrun`.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal
from urllib.parse import parse_qs, urlsplit, urlunsplit

import aiohttp

from roverd.bus import Bus
from roverd.clock import MONOTONIC, Clock
from roverd.config import PhoneConfig
from roverd.core.clocksync import ClockSync
from roverd.core.phone import ImuConverter
from roverd.links.health import HealthPublisher, phone_flags, phone_health, phone_stats_flags
from roverd.links.phone_conversion import FLUSH_PERIOD_S, HEADING_SOURCES, PhoneConversion, PhoneStats, RateBudget
from roverd.links.silence import silence_limit
from roverd.protocol import nmea, sensorserver
from roverd.protocol.sensorserver import LocationReading, SensorReading
from roverd.topics import LINK_PHONE

log = logging.getLogger(__name__)

# The heading sources (phone_conversion.HEADING_SOURCES) as links.phone.problem names them.
HEADING_WORDS: dict[str, str] = {
    "rotation_vector": "the rotation vector",
    "game_rotation_vector+magnetometer": "the game rotation vector, turned to north by the magnetometer",
    "geomagnetic_rotation_vector": "the geomagnetic rotation vector",
    "accelerometer+magnetometer": "the accelerometer and magnetometer",
}
# SensorServer 5 and later serve /gps; 3.x-4.0 serve /location (and answer /gps with 4002).
GPS_PATHS = ("/gps", "/location?provider=gps")
ACCEPTED_AFTER_S = 1.0  # a socket open this long without a close was accepted by the app
Role = Literal["imu", "gps"]
SCHEMES = ("ws", "sensagram+udp", "nmea+udp", "nmea+tcp")
YIELD_EVERY = 16  # messages handled between two yields to the event loop
BATCH = YIELD_EVERY  # datagrams handled per wake-up of a UDP consumer
UDP_QUEUE = 256  # datagrams waiting for the consumer; beyond, the oldest is dropped (a flood's backlog is stale)
WS_SILENCE_S = 5.0  # a socket that delivers no frame (data, ping or pong) for this long is lost
NMEA_TCP_SILENCE_S = 10.0  # a receiver sends every second; silence is a lost link
JSON_COST_BYTES = 1024  # a JSON message costs one unit of the message budget per started KiB
DEFAULT_UDP_HOST = "127.0.0.1"

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


class PhoneUrlError(ValueError):
    """A phone URL that roverd cannot use."""


@dataclass(frozen=True)
class PhoneUrl:
    """A parsed phone URL."""

    scheme: str
    host: str
    port: int
    allowed_from: tuple[Network, ...] = ()  # UDP: accepted senders (empty: any)

    @classmethod
    def parse(cls, url: str) -> PhoneUrl:
        """Parse and check one URL (raises PhoneUrlError with what is allowed)."""
        parts = urlsplit(url)
        url = without_credentials(url)  # as the errors show it
        if parts.scheme == "wss":
            raise PhoneUrlError(f"{url!r}: SensorServer serves plain WebSocket only: use ws://")
        if parts.scheme not in SCHEMES:
            raise PhoneUrlError(f"{url!r}: scheme must be one of {', '.join(s + '://' for s in SCHEMES)}")
        try:
            port = parts.port
        except ValueError as exc:
            raise PhoneUrlError(f"{url!r}: {exc}") from None
        if port is None:
            port = 8080 if parts.scheme == "ws" else None
        if port is None:
            raise PhoneUrlError(f"{url!r}: a port is required")
        host = parts.hostname or ""
        if parts.scheme in ("ws", "nmea+tcp") and not host:
            raise PhoneUrlError(f"{url!r}: a host is required")
        allowed: tuple[Network, ...] = ()
        if parts.scheme.endswith("+udp"):
            allowed = _parse_from(url, parts.query)
        return cls(parts.scheme, host, port, allowed)

    @property
    def bind_host(self) -> str:
        """The local address a UDP URL listens on: loopback unless the URL names one."""
        return self.host or DEFAULT_UDP_HOST

    def sender_allowed(self, address: str) -> bool:
        """True if a datagram from `address` is accepted (any sender when no ?from= was given)."""
        if not self.allowed_from:
            return True
        try:
            ip = ipaddress.ip_address(address.split("%", 1)[0])
        except ValueError:
            return False
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped  # a dual-stack socket reports IPv4 senders as ::ffff:a.b.c.d
        return any(ip in net for net in self.allowed_from)


def without_credentials(url: str) -> str:
    """The URL with any user:password@ removed, for logs and link statistics."""
    parts = urlsplit(url)
    if "@" not in parts.netloc:
        return url
    return urlunsplit(parts._replace(netloc=parts.netloc.rsplit("@", 1)[1]))


def _parse_from(url: str, query: str) -> tuple[Network, ...]:
    try:
        q = parse_qs(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise PhoneUrlError(f"{url!r}: the query must be ?from=ADDRESS[,CIDR...]") from None
    unknown = set(q) - {"from"}
    if unknown:
        raise PhoneUrlError(f"{url!r}: unknown query key {sorted(unknown)[0]!r} (allowed: from)")
    nets: list[Network] = []
    for item in (a.strip() for v in q.get("from", []) for a in v.split(",")):
        try:
            nets.append(ipaddress.ip_network(item, strict=False))
        except ValueError:
            raise PhoneUrlError(f"{url!r}: from={item!r} is not an IP address or CIDR "
                                "(e.g. ?from=192.168.43.1 or ?from=192.168.43.0/24)") from None
    return tuple(nets)


class PhoneLink:
    """Every configured phone stream, feeding one conversion (and so one clock estimator)."""

    def __init__(self, bus: Bus, config: PhoneConfig, urls: list[str], stats: dict[str, Any] | None = None,
                 clock: Clock = MONOTONIC) -> None:
        self.config = config
        self.wall = clock  # the laptop's clock (self.clock is the phone's clock estimator)
        self.urls = [PhoneUrl.parse(u) for u in urls]
        self.out = stats if stats is not None else {}
        # URLs as logged and reported: credentials in a URL (ws://user:pass@phone) are never shown
        self._url_text = [without_credentials(u) for u in urls]
        self.stats = PhoneStats(streams={u: False for u in self._url_text})
        self.conversion = PhoneConversion(bus, config, self.stats)
        self._health = HealthPublisher(bus.get(LINK_PHONE), phone_flags, lambda h: h.t)
        self._ws_up: dict[str, set[Role]] = {t: set() for t in self._url_text}
        self._app_refusal: dict[Role, str | None] = {}
        self._gps_path = GPS_PATHS[0]
        self.out["orientation_source"] = self.orientation_source
        self._export()

    @property
    def converter(self) -> ImuConverter:
        """The IMU converter (pairs the per-sensor readings into samples)."""
        return self.conversion.converter

    @property
    def clock(self) -> ClockSync:
        """The phone's clock estimator."""
        return self.conversion.clock

    def _export(self) -> None:
        self.stats.export(self.out, self.conversion.clock)
        self.out["problem"] = self.problem
        now = self.wall.now()
        # the flush exports 20 times a second; the message is built only when the publisher sends it
        if self._health.wants(now, phone_stats_flags(self.out)):
            self._health.offer(phone_health(now, self.out))

    def _json_budget(self) -> RateBudget:
        return RateBudget(self.config.max_sensor_messages_per_s)

    def on_reading(self, reading: SensorReading | LocationReading, now: float) -> None:
        """Convert one decoded reading received at laptop time `now`."""
        self.conversion.on_reading(reading, now)

    # -- running --

    async def run(self) -> None:
        """Run every stream until cancelled."""
        async with asyncio.TaskGroup() as tg:
            for url, text in zip(self.urls, self._url_text, strict=True):
                tg.create_task(self._supervise(url, text), name=f"phone {text}")
            tg.create_task(self._run_flush(), name="phone_flush")

    async def _run_flush(self) -> None:
        while True:
            await asyncio.sleep(FLUSH_PERIOD_S)
            # A sample still waiting for parts after the readings stopped is released as it is.
            self.conversion.flush_if_idle(self.wall.now(), FLUSH_PERIOD_S)
            self._export()

    async def _supervise(self, url: PhoneUrl, text: str) -> None:
        delay = self.config.reconnect_min_s
        while True:
            started = self.wall.now()
            try:
                if url.scheme == "ws":
                    await self._run_sensorserver(url, text)
                elif url.scheme == "nmea+tcp":
                    await self._run_nmea_tcp(url, text)
                else:
                    await self._run_udp(url, text)
            except (OSError, aiohttp.ClientError, TimeoutError, ConnectionError) as exc:
                log.log(logging.WARNING if self.stats.streams[text] else logging.DEBUG,
                        "event=phone_disconnected url=%s reason=%r", text, exc)
            finally:
                if self.stats.streams[text]:
                    self.stats.streams[text] = False
                    self.conversion.stream_lost()
                    self._export()
            if self.wall.now() - started > 10.0:
                delay = self.config.reconnect_min_s
            self.stats.reconnects += 1
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.config.reconnect_max_s)

    def _connected(self, text: str) -> None:
        if not self.stats.streams[text]:
            log.info("event=phone_connected url=%s", text)
        self.stats.streams[text] = True
        self._export()

    async def _run_sensorserver(self, url: PhoneUrl, text: str) -> None:
        # The app serves each socket on its own and refuses each on its own (a GPS socket without the
        # location permission, a sensor the phone lacks): one socket's close must not end the other.
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._supervise_ws(url, text, "imu"), name=f"phone_imu {text}")
            tg.create_task(self._supervise_ws(url, text, "gps"), name=f"phone_gps {text}")
        raise ConnectionError("phone sockets ended")  # not reached: both supervisors run until cancelled

    async def _supervise_ws(self, url: PhoneUrl, text: str, role: Role) -> None:
        delay = self.config.reconnect_min_s
        while True:
            started = self.wall.now()
            close: tuple[int, str] | None = None
            try:
                close = await self._run_ws(url, text, role)
            except (OSError, aiohttp.ClientError, TimeoutError, ConnectionError) as exc:
                log.log(logging.WARNING if role in self._ws_up[text] else logging.DEBUG,
                        "event=phone_disconnected url=%s socket=%s reason=%r", text, role, exc)
                # The app's last word stays (a stopped app is then unreachable too) until a socket is accepted.
            finally:
                self._socket_down(text, role)
            before = self._app_refusal.get(role)
            retry_now = close is not None and self._on_close(role, *close)
            if close is not None:
                # A refusal repeats at every retry: warn when it changes, not every time it comes back.
                level = logging.WARNING if self._app_refusal.get(role) != before else logging.DEBUG
                log.log(level, "event=phone_closed url=%s socket=%s code=%d reason=%r", text, role, *close)
            self._export()
            if self.wall.now() - started > 10.0 or retry_now:
                delay = self.config.reconnect_min_s
            self.stats.reconnects += 1
            await asyncio.sleep(0.0 if retry_now else delay)
            if not retry_now:
                delay = min(delay * 2, self.config.reconnect_max_s)

    def _socket_down(self, text: str, role: Role) -> None:
        up = self._ws_up[text]
        if role not in up:
            return
        up.discard(role)
        if role == "imu":
            self.conversion.stream_lost(app_restarted=True)  # the phone app may have restarted
        self.stats.streams[text] = bool(up)
        self._export()

    def _ws_path(self, role: Role) -> str:
        if role == "gps":
            return self._gps_path
        return sensorserver.connect_path(list(self.conversion.imu_kinds))

    async def _run_ws(self, url: PhoneUrl, text: str, role: Role) -> tuple[int, str] | None:
        """One socket until it closes: (code, reason) of the app's close, None if the network dropped it."""
        if role == "imu" and not self.conversion.imu_kinds:
            await asyncio.sleep(self.config.reconnect_max_s)  # nothing left to ask for; look again later
            self._ask_for_everything()
        base = f"ws://{url.host}:{url.port}"
        # No per-read timeout (aiohttp would build one per frame): _read_ws keeps one SilenceWatchdog per socket.
        timeout = aiohttp.ClientWSTimeout(ws_receive=None)
        async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(connect=3.0)) as session:
            # max_msg_size above our own limit: an oversized message is then counted, not a dropped socket.
            # autoping off: pings and pongs come back from receive(), so they too count as life for the watchdog.
            async with session.ws_connect(base + self._ws_path(role), heartbeat=2.0, autoping=False,
                                          max_msg_size=4 * self.config.max_message_bytes, timeout=timeout) as ws:
                if role == "gps":
                    decoder = sensorserver.SensorServerDecoder("android.gps")
                elif len(kinds := self.conversion.imu_kinds) == 1:  # /sensor/connect?type=T: no T in messages
                    decoder = sensorserver.SensorServerDecoder(sensorserver.TYPE_OF_KIND[kinds[0]])
                else:
                    decoder = sensorserver.SensorServerDecoder()
                # The app refuses a request by completing the handshake and closing at once; a socket still
                # open after ACCEPTED_AFTER_S was accepted, and the refusal it replaced is over.
                handle = asyncio.get_running_loop().call_later(
                    ACCEPTED_AFTER_S, self._accepted, text, role)
                try:
                    return await self._read_ws(ws, decoder, self._json_budget(), text, role)
                finally:
                    handle.cancel()

    def _accepted(self, text: str, role: Role) -> None:
        if role not in self._ws_up[text]:
            self._ws_up[text].add(role)
            # What the link does instead (a sensor left out, another GPS path) stays reported while it lasts.
            if role == "imu":
                conv = self.conversion
                self._app_refusal[role] = (_missing_problem(conv.missing, conv.imu_kinds, conv.orientation_source)
                                           if conv.missing else None)
            elif self._gps_path == GPS_PATHS[0]:
                self._app_refusal[role] = None
            self._connected(text)

    def _on_close(self, role: Role, code: int, reason: str) -> bool:
        """Decode the app's close into `problem`; True when roverd changed its request and retries at once."""
        C = sensorserver.CloseCode
        if role == "imu" and code == C.SENSOR_NOT_FOUND:
            kind = sensorserver.missing_sensor(reason)
            conv = self.conversion
            if kind is not None and conv.sensor_missing(kind):
                self.out["orientation_source"] = conv.orientation_source
                self._app_refusal[role] = _missing_problem(conv.missing, conv.imu_kinds, conv.orientation_source)
                return True
            self._app_refusal[role] = f"the phone app has no sensor it was asked for ({reason[:80]}): retrying"
            return False
        if role == "gps" and code == C.UNSUPPORTED_REQUEST:
            if self._gps_path == GPS_PATHS[0]:
                self._gps_path = GPS_PATHS[1]
                self._app_refusal[role] = ("the phone app serves no /gps (SensorServer before 5): "
                                           "using /location for the GPS")
                return True
            self._gps_path = GPS_PATHS[0]
            self._app_refusal[role] = "the phone app serves neither /gps nor /location: no GPS from it, IMU only"
            return False
        self._app_refusal[role] = _close_problem(role, code, reason, self.config.reconnect_max_s)
        if code == C.SERVER_STOPPED:
            # The app may come back on another phone, or with its sensors: ask for everything again.
            self._ask_for_everything()
        return False

    def _ask_for_everything(self) -> None:
        self.conversion.ask_for_everything()
        self.out["orientation_source"] = self.conversion.orientation_source

    @property
    def orientation_source(self) -> str | None:
        """Where the phone's heading comes from now (PhoneConversion.orientation_source)."""
        return self.conversion.orientation_source

    @property
    def problem(self) -> str | None:
        """What the phone app refused or lacks and what roverd does instead, in one line; None when nothing."""
        # Both sockets report an app that stopped: one line says it once.
        parts = dict.fromkeys(p for p in (self._app_refusal.get("imu"), self._app_refusal.get("gps")) if p)
        return "; ".join(parts) or None

    async def _read_ws(self, ws: aiohttp.ClientWebSocketResponse, decoder: sensorserver.SensorServerDecoder,
                       budget: RateBudget, text: str, role: Role) -> tuple[int, str] | None:
        handled = 0
        async with silence_limit(WS_SILENCE_S, self.wall) as watchdog:
            while True:
                watchdog.restart()
                msg = await ws.receive()
                if msg.type is aiohttp.WSMsgType.PING:
                    await ws.pong(msg.data)
                    continue
                if msg.type is aiohttp.WSMsgType.PONG:
                    continue
                result = self._on_ws_message(ws, msg, decoder, budget, text, role)
                if result is not None:
                    return result
                handled += 1
                if handled % YIELD_EVERY == 0:
                    # Buffered messages are returned without suspending: after a network stall a burst of
                    # hundreds would otherwise be converted in one go and hold the loop (and the PID) for
                    # tens of ms.
                    await asyncio.sleep(0)

    def _on_ws_message(self, ws: aiohttp.ClientWebSocketResponse, msg: aiohttp.WSMessage,
                       decoder: sensorserver.SensorServerDecoder, budget: RateBudget, text: str,
                       role: Role) -> tuple[int, str] | None:
        """Handle one frame; the app's (code, reason) when it closed the socket with one, else None."""
        now = self.wall.now()
        if msg.type in (aiohttp.WSMsgType.TEXT, aiohttp.WSMsgType.BINARY):
            self._accepted(text, role)  # data flows: the request was accepted
            if budget.take(now, _json_cost(msg.data)):
                self._feed(decoder, msg.data, now)
            else:
                self.stats.overrun += 1
        elif msg.type == aiohttp.WSMsgType.CLOSE:
            code = int(msg.data) if isinstance(msg.data, int) else int(ws.close_code or 0)
            if code >= 4000:
                return code, str(msg.extra or "")
            raise ConnectionError(f"phone WebSocket closed (code {code})")
        elif msg.type in (aiohttp.WSMsgType.CLOSING, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
            raise ConnectionError(f"phone WebSocket closed (code {ws.close_code})")
        return None

    def _feed(self, decoder: sensorserver.SensorServerDecoder, data: str | bytes, now: float) -> None:
        if len(data) > self.config.max_message_bytes:
            self.stats.rejected += 1
            log.debug("event=phone_rejected reason=too_large bytes=%d", len(data))
            return
        reading = decoder.feed(data)
        if reading is None:  # one message, one rejection counted by the decoder
            self.stats.rejected += 1
            if decoder.last_rejected is not None:
                log.debug("event=phone_rejected reason=%s", decoder.last_rejected.reason)
            return
        self.on_reading(reading, now)

    async def _run_nmea_tcp(self, url: PhoneUrl, text: str) -> None:
        async with asyncio.timeout(3.0):
            reader, writer = await asyncio.open_connection(url.host, url.port)
        stream = nmea.NmeaStream(nmea.NmeaConfig(gps=self.conversion.gps_cfg))
        budget = RateBudget(self.config.max_nmea_lines_per_s)
        try:
            self._connected(text)
            async with silence_limit(NMEA_TCP_SILENCE_S, self.wall) as watchdog:
                while True:
                    watchdog.restart()
                    data = await reader.read(4096)
                    if not data:
                        raise ConnectionError("NMEA server closed the connection")
                    self._feed_nmea(stream, data, self.wall.now(), budget, datagram=False)
                    # read() returns buffered bytes without suspending: a fast sender would otherwise keep
                    # us here.
                    await asyncio.sleep(0)
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _feed_nmea(self, stream: nmea.NmeaStream, data: bytes, now: float, budget: RateBudget,
                   datagram: bool) -> None:
        c = stream.counters
        before_rejected, before_lines, before_overrun = c.rejected_total, c.lines, c.overrun
        allowed = budget.available(now)
        fixes = stream.feed_datagram(data, now, allowed) if datagram else stream.feed(data, now, allowed)
        budget.spend(c.lines - before_lines)
        self.stats.rejected += c.rejected_total - before_rejected
        self.stats.overrun += c.overrun - before_overrun
        for fix in fixes:
            self.conversion.publish_fix(fix, now)

    async def _run_udp(self, url: PhoneUrl, text: str) -> None:
        loop = asyncio.get_running_loop()
        queue = DatagramQueue(url, self.stats, clock=self.wall)
        transport, _ = await loop.create_datagram_endpoint(lambda: queue, local_addr=(url.bind_host, url.port))
        try:
            log.info("event=phone_listening url=%s bind=%s:%d from=%s", text, url.bind_host, url.port,
                     ",".join(str(n) for n in url.allowed_from) or "any")
            self._connected(text)  # listening; UDP has no connection to lose
            await self.consume_datagrams(url, queue)
        finally:
            transport.close()

    async def consume_datagrams(self, url: PhoneUrl, queue: DatagramQueue) -> None:
        """Decode queued datagrams until cancelled: at most BATCH per wake-up, within the stream's budget."""
        stream = nmea.NmeaStream(nmea.NmeaConfig(gps=self.conversion.gps_cfg))
        if url.scheme == "nmea+udp":
            budget = RateBudget(self.config.max_nmea_lines_per_s)
        else:
            budget = self._json_budget()
        while True:
            await queue.wait()
            handled = 0
            while queue.items:
                data, now = queue.items.popleft()
                self.handle_datagram(url, stream, budget, data, now)
                handled += 1
                if handled % BATCH == 0:
                    await asyncio.sleep(0)

    def handle_datagram(self, url: PhoneUrl, stream: nmea.NmeaStream, budget: RateBudget, data: bytes,
                        now: float) -> None:
        """Decode one datagram received at `now`, counting what is rejected or over the budget."""
        if url.scheme == "nmea+udp":
            self._feed_nmea(stream, data, now, budget, datagram=True)
        elif len(data) > self.config.max_message_bytes:
            self.stats.rejected += 1
        elif not budget.take(now, _json_cost(data)):
            self.stats.overrun += 1
        else:
            r = sensorserver.decode_sensagram(data)
            if isinstance(r, sensorserver.Rejected):
                self.stats.rejected += 1
                log.debug("event=phone_rejected reason=%s", r.reason)
            else:
                self.on_reading(r, now)


def _names(kinds: Sequence[sensorserver.SensorKind]) -> str:
    words = [k.replace("_", " ") for k in kinds]
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def _missing_problem(missing: Sequence[sensorserver.SensorKind], left: Sequence[sensorserver.SensorKind],
                     source: str | None) -> str:
    """The problem line for sensors the phone lacks, saying what the link streams instead."""
    if not left:
        return f"phone has no {_names(missing)}: no IMU from it (asking again later)"
    effects: list[str] = []
    if "gyroscope" in missing:
        effects.append("no yaw rate from the phone")
    if "accelerometer" in missing:
        effects.append("no acceleration from the phone")
    if source is None:
        effects.append("no heading from the phone")
    elif source != HEADING_SOURCES[0][0]:
        effects.append("heading from " + HEADING_WORDS[source])
    return f"phone has no {_names(missing)}: using {_names(left)} ({'; '.join(effects)})"


def _close_problem(role: str, code: int, reason: str, retry_s: float) -> str | None:
    """The problem line for an app close that roverd cannot work around by changing its request."""
    C = sensorserver.CloseCode
    if code == C.PERMISSION_DENIED:
        return ("location permission missing on the phone (allow Location for SensorServer in Android's app "
                f"settings): no GPS from the phone, the IMU goes on; asking again every {retry_s:g} s")
    if code == C.SERVER_STOPPED:
        return "the phone app's server was stopped (Stop pressed or the app closed): reconnecting when it runs"
    if code == C.CLOSED_BY_APP_USER:
        return f"the {role} connection was closed from the phone app: reconnecting"
    if code == C.UNSUPPORTED_REQUEST:
        return f"the phone app does not serve the {role} path (an unknown app version): retrying"
    if code in (C.PARAMETER_MISSING, C.INVALID_JSON_ARRAY, C.TOO_FEW_SENSORS, C.NO_SENSOR_SPECIFIED):
        return f"the phone app refused roverd's {role} request (code {code}: {reason[:80]}): retrying"
    return f"the phone app closed the {role} socket (code {code}: {reason[:80]}): retrying"


def _json_cost(data: str | bytes) -> int:
    """Budget units of one JSON message: one per started KiB, so big messages cannot buy more decoding."""
    return 1 + len(data) // JSON_COST_BYTES


class DatagramQueue(asyncio.DatagramProtocol):
    """The UDP socket's protocol: checks the sender, stamps and enqueues; all decoding is left to the consumer."""

    def __init__(self, url: PhoneUrl, stats: PhoneStats, maxlen: int = UDP_QUEUE, clock: Clock = MONOTONIC) -> None:
        """A bounded queue of (datagram, receipt time); drops are counted in `stats`."""
        self.clock = clock
        self.url = url
        self.stats = stats
        self.items: deque[tuple[bytes, float]] = deque(maxlen=maxlen)
        self._ready = asyncio.Event()
        self._senders: dict[str, bool] = {}  # verdict per sender address, bounded below

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        """Enqueue one datagram (the oldest waiting one is dropped and counted when the queue is full)."""
        host = str(addr[0])
        ok = self._senders.get(host)
        if ok is None:
            ok = self.url.sender_allowed(host)
            if len(self._senders) < 1024:  # a spoofing flood must not grow the cache
                self._senders[host] = ok
        if not ok:
            self.stats.refused_senders += 1
            return
        if len(self.items) == self.items.maxlen:
            self.stats.overrun += 1
        self.items.append((data, self.clock.now()))
        self._ready.set()

    def error_received(self, exc: Exception) -> None:
        """ICMP errors on a listening socket say nothing about the stream."""
        log.debug("event=phone_udp_error reason=%r", exc)

    async def wait(self) -> None:
        """Until at least one datagram is queued."""
        while not self.items:
            self._ready.clear()
            await self._ready.wait()
