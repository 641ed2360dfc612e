"""GET /api/health and GET /metrics on the app factory (no daemon needed)."""

from __future__ import annotations

from aiohttp.test_utils import TestClient, TestServer

from roverd.api.server import create_app
from roverd.bus import Bus
from roverd.config import Config
from roverd.messages import ArduinoHealth, EncoderTicks, PhoneHealth
from roverd.runtime import Runtime
from roverd.topics import ARDUINO_ENCODERS, LINK_ARDUINO, LINK_PHONE


async def test_health_reports_links_and_degraded_when_one_is_down() -> None:
    bus = Bus()
    rt = Runtime(config=Config(), bus=bus)
    async with TestClient(TestServer(create_app(bus, Config(), rt))) as client:
        resp = await client.get("/api/health")
        body = await resp.json()
        assert resp.status == 200 and body["status"] == "ok" and body["uptime_s"] >= 0
        bus.get(LINK_ARDUINO).publish(ArduinoHealth(t=1.0, connected=True, port="/dev/arduino", frames=10))
        bus.get(LINK_PHONE).publish(PhoneHealth(t=1.0, connected=False, configured=True))
        body = await (await client.get("/api/health")).json()
        assert body["status"] == "degraded"
        assert body["links"]["arduino"] == {"connected": True, "frames": 10, "crc_errors": 0, "decode_errors": 0,
                                            "lost_frames": 0, "reconnects": 0, "resets": 0}


async def test_metrics_expose_bus_counters_and_loop_lag() -> None:
    bus = Bus()
    topic = bus.get(ARDUINO_ENCODERS)
    sub = topic.subscribe("odometry", policy="latest", maxlen=1)
    for i in range(3):
        topic.publish(EncoderTicks(t=i, device_ms=i, left_ticks=0, right_ticks=0))
    rt = Runtime(config=Config(), bus=bus)
    rt.loop_lag_s = 0.012
    async with TestClient(TestServer(create_app(bus, Config(), rt))) as client:
        resp = await client.get("/metrics")
        text = await resp.text()
    assert resp.status == 200 and resp.content_type == "text/plain"
    assert 'roverd_bus_published_total{topic="arduino/encoders"} 3.0' in text
    assert 'roverd_bus_dropped_total{policy="latest",subscriber="odometry",topic="arduino/encoders"} 2.0' in text
    assert "roverd_loop_lag_seconds 0.012" in text
    sub.close()
