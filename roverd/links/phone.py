"""The phone link: IMU and GPS from SensorServer (WebSocket), SensaGram (UDP) or NMEA (TCP/UDP).

One `PhoneLink` per configured URL; several may run at once (a WebSocket for the IMU and NMEA for the GPS).
Each reads the clock once per message (`now`), maps the phone's elapsedRealtimeNanos onto the laptop's
monotonic clock with a min-filtered `ClockSync`, converts with `roverd.core.phone` and publishes
`phone/imu` and `phone/gps`. Bad input is counted and dropped; a lost connection is reported and retried
with backoff while the rest of the daemon carries on.

URL forms: ws://HOST:PORT (SensorServer), sensagram+udp://:PORT, nmea+udp://:PORT, nmea+tcp://HOST:PORT.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import aiohttp

from roverd.bus import Bus
from roverd.config import PhoneConfig
from roverd.core.clocksync import ClockSync
from roverd.core.phone import GpsConfig, ImuConfig, ImuConverter, PhoneMount
from roverd.messages import GpsFix, ImuSample
from roverd.protocol import nmea, sensorserver
from roverd.protocol.sensorserver import LocationReading, SensorReading
from roverd.tasks import until_first_exits
from roverd.topics import PHONE_GPS, PHONE_IMU

log = logging.getLogger(__name__)

IMU_KINDS: tuple[sensorserver.SensorKind, ...] = ("accelerometer", "gyroscope", "rotation_vector")
SCHEMES = ("ws", "wss", "sensagram+udp", "nmea+udp", "nmea+tcp")
FLUSH_PERIOD_S = 0.05  # release IMU samples whose other parts never came
YIELD_EVERY = 16  # messages handled between two yields to the event loop


class PhoneUrlError(ValueError):
    """A phone URL that roverd cannot use."""


@dataclass(frozen=True)
class PhoneUrl:
    """A parsed phone URL."""

    scheme: str
    host: str
    port: int

    @classmethod
    def parse(cls, url: str) -> PhoneUrl:
        """Parse and check one URL (raises PhoneUrlError with what is allowed)."""
        parts = urlsplit(url)
        if parts.scheme not in SCHEMES:
            raise PhoneUrlError(f"{url!r}: scheme must be one of {', '.join(s + '://' for s in SCHEMES)}")
        try:
            port = parts.port
        except ValueError as exc:
            raise PhoneUrlError(f"{url!r}: {exc}") from None
        if port is None:
            port = 8080 if parts.scheme in ("ws", "wss") else None
        if port is None:
            raise PhoneUrlError(f"{url!r}: a port is required")
        host = parts.hostname or ""
        if parts.scheme in ("ws", "wss", "nmea+tcp") and not host:
            raise PhoneUrlError(f"{url!r}: a host is required")
        return cls(parts.scheme, host, port)


def imu_config(cfg: PhoneConfig) -> ImuConfig:
    """The conversion parameters from the phone config."""
    o = cfg.orientation_var_rad2
    return ImuConfig(
        mount=PhoneMount(tuple(math.radians(a) for a in cfg.mount_rpy_deg)),  # type: ignore[arg-type]
        declination_rad=math.radians(cfg.magnetic_declination_deg),
        orientation_var_rad2=(o, o, o),
        angular_velocity_var_rps2=cfg.angular_velocity_var_rad2ps2,
        linear_accel_var_mps2=cfg.linear_accel_var_m2ps4,
    )


def gps_config(cfg: PhoneConfig) -> GpsConfig:
    """The GPS covariance model from the phone config."""
    return GpsConfig(uere_m=cfg.gps_uere_m)


@dataclass
class PhoneStats:
    """Counters of all phone streams together (the state document's links.phone)."""

    streams: dict[str, bool] = field(default_factory=dict)
    imu_samples: int = 0
    gps_fixes: int = 0
    rejected: int = 0
    reconnects: int = 0

    def export(self, out: dict[str, Any], clock: ClockSync | None) -> None:
        """Write the public view into `out` (runtime.links["phone"])."""
        out.update(connected=any(self.streams.values()), configured=bool(self.streams),
                   imu_samples=self.imu_samples, gps_fixes=self.gps_fixes, rejected=self.rejected,
                   reconnects=self.reconnects, streams=dict(self.streams))
        if clock is not None:
            s = clock.stats()
            out.update(clock_locked=s.locked, clock_jitter_p50_ms=round(s.jitter_p50_s * 1e3, 2),
                       clock_jitter_p99_ms=round(s.jitter_p99_s * 1e3, 2), clock_skew_ppm=round(s.skew_ppm, 1))


class PhoneLink:
    """Every configured phone stream, feeding one converter and one clock estimator."""

    def __init__(self, bus: Bus, config: PhoneConfig, urls: list[str], stats: dict[str, Any] | None = None) -> None:
        self.config = config
        self.urls = [PhoneUrl.parse(u) for u in urls]
        self.out = stats if stats is not None else {}
        self.stats = PhoneStats(streams={u: False for u in urls})
        self.converter = ImuConverter(imu_config(config))
        self.gps_cfg = gps_config(config)
        self.clock = ClockSync()
        self._imu = bus.get(PHONE_IMU)
        self._gps = bus.get(PHONE_GPS)
        self._url_text = list(urls)
        self._last_reading = -math.inf
        self._export()

    # -- shared conversion --

    def _export(self) -> None:
        self.stats.export(self.out, self.clock)

    def _publish_imu(self, samples: list[ImuSample]) -> None:
        for s in samples:
            self._imu.publish(s)
        self.stats.imu_samples += len(samples)

    def _publish_fix(self, fix: GpsFix | None) -> None:
        if fix is not None:
            self._gps.publish(fix)
            self.stats.gps_fixes += 1

    def on_reading(self, reading: SensorReading | LocationReading, now: float) -> None:
        """Convert one decoded reading received at laptop time `now`."""
        if isinstance(reading, LocationReading):
            dev = reading.device_t_s
            # A fix arrives long after it was taken: map its time, but do not let it steer the estimator.
            t = self.clock.stamp(dev, now) if dev is not None and self.clock.locked else now
            self._publish_fix(sensorserver.fix_from_location(reading, t, self.gps_cfg))
            return
        self._last_reading = now
        dev_t = reading.device_t_s
        t = self.clock.update(dev_t, now)
        if reading.kind == "accelerometer":
            self._publish_imu(self.converter.on_accelerometer(t, dev_t, reading.xyz))
        elif reading.kind == "gyroscope":
            self._publish_imu(self.converter.on_gyroscope(t, dev_t, reading.xyz))
        elif reading.kind == "rotation_vector":
            self._publish_imu(self.converter.on_rotation_vector(
                t, dev_t, reading.values, reading.heading_accuracy_rad, reading.accuracy))
        # magnetic_field is decoded and counted but not fused: the rotation vector already uses it.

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
            if time.monotonic() - self._last_reading > FLUSH_PERIOD_S:
                self._publish_imu(self.converter.flush())
            self._export()

    async def _supervise(self, url: PhoneUrl, text: str) -> None:
        delay = self.config.reconnect_min_s
        while True:
            started = time.monotonic()
            try:
                if url.scheme in ("ws", "wss"):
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
                    self._publish_imu(self.converter.flush())
                    self.clock.reset()
                    self._export()
            if time.monotonic() - started > 10.0:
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
        scheme = "wss" if url.scheme == "wss" else "ws"
        base = f"{scheme}://{url.host}:{url.port}"
        timeout = aiohttp.ClientWSTimeout(ws_receive=5.0)
        async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(connect=3.0)) as session:
            # max_msg_size above our own limit: an oversized message is then counted, not a dropped socket.
            kw: dict[str, Any] = {"heartbeat": 2.0, "max_msg_size": 4 * self.config.max_message_bytes,
                                  "timeout": timeout}
            async with session.ws_connect(base + sensorserver.connect_path(IMU_KINDS), **kw) as imu_ws, \
                    session.ws_connect(base + "/gps", **kw) as gps_ws:
                self._connected(text)
                await until_first_exits(
                    self._read_ws(imu_ws, sensorserver.SensorServerDecoder()),
                    self._read_ws(gps_ws, sensorserver.SensorServerDecoder("android.gps")),
                    names=("phone_imu_ws", "phone_gps_ws"),
                )

    async def _read_ws(self, ws: aiohttp.ClientWebSocketResponse, decoder: sensorserver.SensorServerDecoder) -> None:
        handled = 0
        async for msg in ws:
            now = time.monotonic()
            if msg.type in (aiohttp.WSMsgType.TEXT, aiohttp.WSMsgType.BINARY):
                self._feed(decoder, msg.data, now)
            elif msg.type == aiohttp.WSMsgType.ERROR:
                break
            handled += 1
            if handled % YIELD_EVERY == 0:
                # Buffered messages are returned without suspending: after a network stall a burst of
                # hundreds would otherwise be converted in one go and hold the loop (and the PID) for tens of ms.
                await asyncio.sleep(0)
        raise ConnectionError(f"phone WebSocket closed (code {ws.close_code})")

    def _feed(self, decoder: sensorserver.SensorServerDecoder, data: str | bytes, now: float) -> None:
        if len(data) > self.config.max_message_bytes:
            self.stats.rejected += 1
            log.debug("event=phone_rejected reason=too_large bytes=%d", len(data))
            return
        before = decoder.rejected_total
        reading = decoder.feed(data)
        if reading is None:
            self.stats.rejected += decoder.rejected_total - before
            if decoder.last_rejected is not None:
                log.debug("event=phone_rejected reason=%s", decoder.last_rejected.reason)
            return
        self.on_reading(reading, now)

    async def _run_nmea_tcp(self, url: PhoneUrl, text: str) -> None:
        async with asyncio.timeout(3.0):
            reader, writer = await asyncio.open_connection(url.host, url.port)
        stream = nmea.NmeaStream(nmea.NmeaConfig(gps=self.gps_cfg))
        try:
            self._connected(text)
            while True:
                async with asyncio.timeout(10.0):  # a receiver sends every second; silence is a lost link
                    data = await reader.read(4096)
                if not data:
                    raise ConnectionError("NMEA server closed the connection")
                self._feed_nmea(stream, data, time.monotonic(), datagram=False)
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _feed_nmea(self, stream: nmea.NmeaStream, data: bytes, now: float, datagram: bool) -> None:
        before = stream.counters.rejected_total
        fixes = stream.feed_datagram(data, now) if datagram else stream.feed(data, now)
        self.stats.rejected += stream.counters.rejected_total - before
        for fix in fixes:
            self._publish_fix(fix)

    async def _run_udp(self, url: PhoneUrl, text: str) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[bytes, float]] = asyncio.Queue(maxsize=1024)
        link = self

        class Protocol(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
                try:
                    queue.put_nowait((data, time.monotonic()))
                except asyncio.QueueFull:
                    link.stats.rejected += 1

        transport, _ = await loop.create_datagram_endpoint(Protocol, local_addr=(url.host or "0.0.0.0", url.port))
        stream = nmea.NmeaStream(nmea.NmeaConfig(gps=self.gps_cfg))
        try:
            self._connected(text)  # listening; UDP has no connection to lose
            while True:
                data, now = await queue.get()
                if url.scheme == "nmea+udp":
                    self._feed_nmea(stream, data, now, datagram=True)
                elif len(data) > self.config.max_message_bytes:
                    self.stats.rejected += 1
                else:
                    r = sensorserver.decode_sensagram(data)
                    if isinstance(r, sensorserver.Rejected):
                        self.stats.rejected += 1
                        log.debug("event=phone_rejected reason=%s", r.reason)
                    else:
                        self.on_reading(r, now)
        finally:
            transport.close()
