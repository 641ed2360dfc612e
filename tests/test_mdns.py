"""mDNS: the daemon's `_roverd._tcp` advertisement, found by a real zeroconf browser in this process, a fake
SensorServer advertised exactly as the Android app does it, and a daemon that runs on without multicast."""

from __future__ import annotations

import asyncio
import logging
import os
import random
import socket

import pytest

from roverd import config, mdns
from roverd.app import Daemon
from roverd.config import MdnsConfig
from roverd.host import RunOptions


def _lan_addresses() -> list[str]:
    return mdns.advertised_addresses("0.0.0.0")


async def _zeroconf_or_skip() -> object:
    """A working AsyncZeroconf on this machine's interfaces; skip (never under CI=true) without multicast."""
    from zeroconf import IPVersion
    from zeroconf.asyncio import AsyncZeroconf

    reason = None
    if not _lan_addresses():
        reason = "no non-loopback IPv4 interface to send multicast on"
    else:
        try:
            return AsyncZeroconf(ip_version=IPVersion.V4Only)
        except OSError as exc:
            reason = f"multicast sockets refused here: {exc}"
    if os.environ.get("CI") == "true":
        pytest.fail(f"mDNS cannot be tested: {reason}")
    pytest.skip(reason)


def test_advertised_addresses_follow_the_api_bind_address() -> None:
    assert mdns.advertised_addresses("127.0.0.1") == []  # nothing on the network can reach a loopback page
    assert mdns.advertised_addresses("::1") == []
    assert mdns.advertised_addresses("192.168.43.100") == ["192.168.43.100"]
    assert mdns.advertised_addresses("0.0.0.0", ["127.0.0.1", "192.168.1.5", "10.42.0.1"]) == ["192.168.1.5",
                                                                                                  "10.42.0.1"]
    assert all(not a.startswith("127.") for a in _lan_addresses())


def test_the_advertisement_names_the_page_and_version_and_never_the_token() -> None:
    cfg = config.load(None, env={"ROVERD_TOKEN": "s3cret-token-value"})
    info = mdns.service_info(mdns.instance_name(cfg.mdns), ["192.168.1.5"], 8080, "0.1.0")
    assert info.type == "_roverd._tcp.local."
    assert info.name == f"roverd on {socket.gethostname().split('.')[0]}._roverd._tcp.local."
    assert info.port == 8080 and info.parsed_addresses() == ["192.168.1.5"]
    assert info.properties == {b"path": b"/", b"api": b"/api", b"version": b"0.1.0"}
    assert b"s3cret" not in b"".join(k + (v or b"") for k, v in info.properties.items())
    assert mdns.instance_name(MdnsConfig(name="rover one")) == "rover one"


def test_sensorserver_is_known_by_its_fixed_name() -> None:
    assert mdns.classify(mdns.WEBSOCKET_TYPE, "SensorServer") == "sensorserver"
    assert mdns.classify(mdns.WEBSOCKET_TYPE, "SensorServer (2)") == "sensorserver"  # Android's rename on a clash
    assert mdns.classify(mdns.WEBSOCKET_TYPE, "obs-websocket") == "websocket"
    assert mdns.classify(mdns.ROVERD_TYPE, "roverd on x") == "roverd"


async def test_a_real_browser_finds_the_daemon_and_a_sensorserver_phone_then_the_daemon_says_goodbye() -> None:
    from zeroconf.asyncio import AsyncServiceInfo

    phone_zc = await _zeroconf_or_skip()
    addr = _lan_addresses()[0]
    # Ports and names of our own, in case another test on this machine advertises at the same time.
    port = random.randrange(20000, 60000)
    name = f"roverd test {port}"
    phone = AsyncServiceInfo(mdns.WEBSOCKET_TYPE, f"SensorServer.{mdns.WEBSOCKET_TYPE}",  # as NsdManager registers it
                             addresses=[socket.inet_aton(addr)], port=port + 1)
    other = AsyncServiceInfo(mdns.WEBSOCKET_TYPE, f"not-a-phone-{port}.{mdns.WEBSOCKET_TYPE}",
                             addresses=[socket.inet_aton(addr)], port=port + 2)
    for info in (phone, other):
        # registering returns what completes once the probes and announcements are out: wait for that too
        await (await phone_zc.async_register_service(info, allow_name_change=True))  # type: ignore[attr-defined]
    advertiser = asyncio.create_task(mdns.run_advertiser(MdnsConfig(name=name), "0.0.0.0", port, "0.1.0"))
    try:
        await asyncio.sleep(1.5)  # the advertiser probes its name (3 x 250 ms) before it announces

        def ours(found: mdns.Discovery) -> set[int]:
            return {f.port for f in found.found if f.port in (port, port + 1, port + 2)}

        # a loaded machine may answer a browse late: browse again (at most five times) until all three show
        for _ in range(5):
            found = await mdns.browse(2.0)
            if found.error is not None or len(ours(found)) == 3:
                break
        assert found.error is None
        seen = [(f.kind, f.name, f.port) for f in found.found]  # what the last browse saw, should one be missing
        daemons = [f for f in found.of_kind("roverd") if f.port == port]
        assert [d.name for d in daemons] == [name], seen
        assert set(daemons[0].addresses) <= set(_lan_addresses()) and daemons[0].properties["path"] == "/"
        assert daemons[0].url.startswith("http://") and daemons[0].url.endswith(f":{port}/")
        phones = [f for f in found.of_kind("sensorserver") if f.port == port + 1]
        assert len(phones) == 1 and phones[0].url == f"ws://{addr}:{port + 1}", seen
        assert [f.kind for f in found.found if f.port == port + 2] == ["websocket"], seen
    finally:
        advertiser.cancel()
        await asyncio.gather(advertiser, return_exceptions=True)
        await phone_zc.async_close()  # type: ignore[attr-defined]
    # The goodbye went out: a fresh browser no longer finds the daemon.
    again = await mdns.browse(1.5)
    assert not [f for f in again.of_kind("roverd") if f.port == port]


@pytest.fixture
def no_multicast(monkeypatch: pytest.MonkeyPatch) -> None:
    """Creating a zeroconf instance fails as it does where the network refuses multicast membership."""
    import zeroconf.asyncio

    def refuse(*args: object, **kwargs: object) -> None:
        raise OSError(19, "No such device")

    monkeypatch.setattr(zeroconf.asyncio, "AsyncZeroconf", refuse)


@pytest.mark.usefixtures("no_multicast")
async def test_without_multicast_the_advertiser_warns_and_returns(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="roverd.mdns"):
        async with asyncio.timeout(1.0):
            await mdns.run_advertiser(MdnsConfig(), "0.0.0.0", 8080, "0.1.0")
    assert any("event=mdns_unavailable" in r.getMessage() and "No such device" in r.getMessage()
               for r in caplog.records)
    assert (await mdns.browse(0.1)).error == "cannot listen for mDNS: [Errno 19] No such device"


# The in-process daemon's start-up (wiring.build makes every component in one step, ~70 ms on a loaded machine)
# runs on the test's loop: a looser limit for that step; a blocking call in the advertiser would still show.
DAEMON_START_LIMIT_S = 0.5


async def _serving(daemon: Daemon) -> None:
    for _ in range(200):
        await asyncio.sleep(0.05)
        if daemon.url is not None:
            return
    raise AssertionError("the daemon did not serve within 10 s")


@pytest.mark.blocking_limit_s(DAEMON_START_LIMIT_S)
@pytest.mark.usefixtures("no_multicast")
async def test_roverd_run_on_a_network_without_multicast_serves_and_stops_cleanly(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cfg = config.load(None, env={}, overrides={"api.port": 0, "api.host": "0.0.0.0"})
    daemon = Daemon(cfg, RunOptions(sim=True))
    with caplog.at_level(logging.INFO):
        task = asyncio.create_task(daemon.run(), name="daemon")
        try:
            await _serving(daemon)
            await asyncio.sleep(0.3)
            assert not task.done()
        finally:
            daemon.request_stop("test")
            code = await asyncio.wait_for(task, 10)
    assert code == 0
    messages = [r.getMessage() for r in caplog.records]
    assert any("event=mdns_unavailable" in m for m in messages)
    assert not any(r.levelno >= logging.ERROR for r in caplog.records), messages


@pytest.mark.blocking_limit_s(DAEMON_START_LIMIT_S)
async def test_advertise_false_or_a_loopback_api_advertises_nothing(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="roverd.mdns"):
        async with asyncio.timeout(0.5):
            await mdns.run_advertiser(MdnsConfig(), "127.0.0.1", 8080, "0.1.0")
    assert any("event=mdns_skipped" in r.getMessage() for r in caplog.records)
    cfg = config.load(None, env={}, overrides={"api.port": 0, "api.host": "0.0.0.0", "mdns.advertise": False})
    daemon = Daemon(cfg, RunOptions(sim=True))
    task = asyncio.create_task(daemon.run(), name="daemon")
    try:
        await _serving(daemon)
        assert "mdns" not in {t.get_name() for t in daemon._tasks}
    finally:
        daemon.request_stop("test")
        assert await asyncio.wait_for(task, 10) == 0


async def test_the_advertisement_follows_a_network_that_comes_up_after_the_start() -> None:
    phone_zc = await _zeroconf_or_skip()
    await phone_zc.async_close()  # type: ignore[attr-defined]
    lan = _lan_addresses()
    up: list[list[str]] = [[]]  # what the interfaces offer now: nothing (the phone's tether is not up yet)
    port = random.randrange(20000, 60000)
    advertiser = asyncio.create_task(mdns.run_advertiser(MdnsConfig(name=f"roverd late {port}"), "0.0.0.0", port,
                                                         "0.1.0", addresses_of=lambda host: up[0], check_s=0.2))
    try:
        assert not [f for f in (await mdns.browse(0.6)).of_kind("roverd") if f.port == port]
        up[0] = lan[:1]  # the tether comes up
        await asyncio.sleep(1.6)  # the next check (0.2 s), then the name probe before the announcement
        found = [f for f in (await mdns.browse(1.5)).of_kind("roverd") if f.port == port]
        assert [f.addresses for f in found] == [tuple(lan[:1])]
        up[0] = []  # and goes away: the daemon says goodbye
        await asyncio.sleep(0.8)
        assert not [f for f in (await mdns.browse(1.0)).of_kind("roverd") if f.port == port]
    finally:
        advertiser.cancel()
        await asyncio.gather(advertiser, return_exceptions=True)
