"""mDNS / DNS-SD: the daemon advertised as `_roverd._tcp`, and a browser for daemons and SensorServer phones.

python-zeroconf is imported inside the functions that use it, so `roverd --help` and `config check` never load it.

What the phone apps advertise (read from their sources): SensorServer 6.4 and later registers itself with
Android's NsdManager as service type `_websocket._tcp`, instance name "SensorServer" (Android appends " (2)" on a
name clash), on its WebSocket port, but only while its server runs with Settings > "Discoverable" switched on (off
by default). SensaGram only sends UDP to an address typed into it and advertises nothing; neither do NMEA apps.
So a phone is found only in the first case; nothing else is guessed at.

The advertisement carries the page's path and the roverd version, never the API token.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from roverd.config import MdnsConfig

log = logging.getLogger(__name__)

ROVERD_TYPE = "_roverd._tcp.local."
WEBSOCKET_TYPE = "_websocket._tcp.local."
SENSORSERVER_NAME = "SensorServer"
RESOLVE_TIMEOUT_MS = 1000
GOODBYE_TIMEOUT_S = 0.35  # the goodbye packets take about 0.26 s; inside the daemon's 0.5 s cancel stage
ADDRESS_CHECK_S = 10.0  # with api.host 0.0.0.0: how often the advertised addresses are compared with the interfaces


def advertised_addresses(host: str, interface_addresses: Sequence[str] | None = None) -> list[str]:
    """The IPv4 addresses to advertise for an API bound to `host`: none for loopback, every LAN one for 0.0.0.0."""
    if host in ("", "0.0.0.0", "::"):
        addrs = list(interface_addresses) if interface_addresses is not None else _interface_ipv4()
        return [a for a in addrs if not ipaddress.ip_address(a).is_loopback]
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        try:
            ip = ipaddress.ip_address(socket.gethostbyname(host))
        except OSError:
            return []
    if ip.version != 4 or ip.is_loopback:
        return []
    return [str(ip)]


def _interface_ipv4() -> list[str]:
    import ifaddr  # zeroconf's own dependency: the interface list without shelling out

    return [str(ip.ip) for adapter in ifaddr.get_adapters() for ip in adapter.ips if isinstance(ip.ip, str)]


def instance_name(cfg: MdnsConfig) -> str:
    """The service's instance name: mdns.name, or "roverd on HOSTNAME"."""
    return cfg.name or f"roverd on {socket.gethostname().split('.')[0]}"


def service_info(name: str, addresses: Sequence[str], port: int, version: str) -> Any:
    """The zeroconf ServiceInfo of a daemon serving its page on `port` at `addresses` (IPv4)."""
    from zeroconf.asyncio import AsyncServiceInfo

    host = socket.gethostname().split(".")[0] or "roverd"
    return AsyncServiceInfo(
        ROVERD_TYPE,
        f"{name}.{ROVERD_TYPE}",
        addresses=[socket.inet_aton(a) for a in addresses],
        port=port,
        properties={"path": "/", "api": "/api", "version": version},
        server=f"{host}.local.",
    )


async def _advertise(info: Any, addresses: Sequence[str]) -> Any:
    """A zeroconf instance on `addresses` with `info` registered; None (one warning) where multicast fails."""
    try:
        from zeroconf import IPVersion
        from zeroconf.asyncio import AsyncZeroconf

        azc = AsyncZeroconf(ip_version=IPVersion.V4Only, interfaces=list(addresses))
    except Exception as exc:  # OSError from the multicast socket options, or zeroconf's own errors
        log.warning("event=mdns_unavailable reason=%r action=not_advertised", exc)
        return None
    try:
        await azc.async_register_service(info, allow_name_change=True)
    except Exception as exc:
        log.warning("event=mdns_unavailable reason=%r action=not_advertised", exc)
        await _close(azc)
        return None
    log.info("event=mdns_advertised name=%r type=%s addresses=%s port=%d", info.name, ROVERD_TYPE,
             ",".join(addresses), info.port)
    return azc


async def _close(azc: Any) -> None:
    """Unregister (goodbye packets) and close the sockets, bounded by GOODBYE_TIMEOUT_S."""
    try:
        async with asyncio.timeout(GOODBYE_TIMEOUT_S):
            await azc.async_close()
    except (TimeoutError, OSError):
        azc.zeroconf.close()


async def run_advertiser(cfg: MdnsConfig, host: str, port: int, version: str,
                         addresses_of: Callable[[str], list[str]] = advertised_addresses,
                         check_s: float = ADDRESS_CHECK_S) -> None:
    """Advertise the daemon until cancelled, then say goodbye (bounded); never raises but CancelledError.

    With api.host 0.0.0.0 the addresses are looked at again every check_s, s, and the advertisement follows
    them: a phone's USB tether or hotspot often comes up after the service has started. A network without
    multicast logs one warning and the daemon runs on, undiscoverable; a loopback api.host advertises nothing.
    """
    wildcard = host in ("", "0.0.0.0", "::")
    addresses = addresses_of(host)
    if not addresses and not wildcard:
        log.info("event=mdns_skipped reason=%s", f"api.host {host} is not reachable from the network")
        return
    if not addresses:
        log.info("event=mdns_waiting reason=no_network_address check_s=%g", check_s)
    azc: Any = None
    try:
        while True:
            if addresses and azc is None:
                azc = await _advertise(service_info(instance_name(cfg), addresses, port, version), addresses)
                if azc is None:
                    return
            if not wildcard:
                await asyncio.Event().wait()  # until cancelled
            await asyncio.sleep(check_s)
            now = addresses_of(host)
            if now != addresses:
                log.info("event=mdns_addresses_changed old=%s new=%s", ",".join(addresses) or "-", ",".join(now) or "-")
                addresses = now
                if azc is not None:
                    await _close(azc)
                    azc = None
    finally:
        if azc is not None:
            await _close(azc)


# --- browsing ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Found:
    """One advertised service: what it is, its instance name, addresses, port and TXT properties."""

    kind: Literal["roverd", "sensorserver", "websocket"]
    name: str  # the instance name, without the service type
    addresses: tuple[str, ...]
    port: int
    properties: dict[str, str] = field(default_factory=dict)

    @property
    def url(self) -> str:
        """How to reach it: ws://ADDR:PORT for a WebSocket server (phone.urls), http://ADDR:PORT/ for roverd."""
        addr = self.addresses[0] if self.addresses else "?"
        return f"http://{addr}:{self.port}/" if self.kind == "roverd" else f"ws://{addr}:{self.port}"


@dataclass(frozen=True)
class Discovery:
    """What a browse found, or why it could not listen (error set, found empty)."""

    seconds: float
    found: tuple[Found, ...] = ()
    error: str | None = None

    def of_kind(self, kind: str) -> list[Found]:
        """The services of one kind, in name order."""
        return [f for f in self.found if f.kind == kind]


def classify(service_type: str, name: str) -> Literal["roverd", "sensorserver", "websocket"]:
    """roverd, a SensorServer phone (its fixed instance name, perhaps with Android's " (N)"), or another WebSocket."""
    if service_type == ROVERD_TYPE:
        return "roverd"
    return "sensorserver" if name.startswith(SENSORSERVER_NAME) else "websocket"


async def browse(seconds: float, types: Sequence[str] = (ROVERD_TYPE, WEBSOCKET_TYPE)) -> Discovery:
    """Listen for `types` for `seconds`, s, then resolve each service found; errors end up in Discovery.error."""
    try:
        from zeroconf import IPVersion, ServiceStateChange
        from zeroconf.asyncio import AsyncServiceBrowser, AsyncServiceInfo, AsyncZeroconf

        azc = AsyncZeroconf(ip_version=IPVersion.V4Only)
    except Exception as exc:
        return Discovery(seconds, error=f"cannot listen for mDNS: {exc}")
    seen: set[tuple[str, str]] = set()

    def on_change(zeroconf: Any, service_type: str, name: str, state_change: Any) -> None:
        if state_change is not ServiceStateChange.Removed:
            seen.add((service_type, name))

    browser = AsyncServiceBrowser(azc.zeroconf, list(types), handlers=[on_change])
    try:
        await asyncio.sleep(seconds)

        async def resolve(service_type: str, name: str) -> Found | None:
            info = AsyncServiceInfo(service_type, name)
            if not await info.async_request(azc.zeroconf, RESOLVE_TIMEOUT_MS):
                return None
            short = name[: -len(service_type) - 1] if name.endswith("." + service_type) else name
            props = {k.decode(errors="replace"): (v or b"").decode(errors="replace")
                     for k, v in info.properties.items()}
            return Found(classify(service_type, short), short, tuple(info.parsed_addresses()), int(info.port or 0),
                         props)

        results = await asyncio.gather(*(resolve(t, n) for t, n in sorted(seen)))
    except Exception as exc:
        return Discovery(seconds, error=f"mDNS browse failed: {exc}")
    finally:
        await browser.async_cancel()
        await azc.async_close()
    return Discovery(seconds, tuple(sorted((r for r in results if r is not None), key=lambda f: (f.kind, f.name))))


def discover(seconds: float) -> Discovery:
    """`browse` from synchronous code (roverd doctor)."""
    return asyncio.run(browse(seconds))
