"""The HTTP application factory: `create_app(bus, config)` builds it, app.py runs it."""

from __future__ import annotations

from aiohttp import web
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry

from roverd.api import metrics
from roverd.bus import Bus
from roverd.config import Config
from roverd.runtime import Runtime

RUNTIME = web.AppKey("runtime", Runtime)
REGISTRY = web.AppKey("registry", CollectorRegistry)


def link_summary(runtime: Runtime) -> dict[str, dict[str, object]]:
    """Each link's public status (connected flag and counters)."""
    return {name: dict(info) for name, info in runtime.links.items()}


async def health(request: web.Request) -> web.Response:
    """GET /api/health: ok when every configured link is connected, degraded otherwise."""
    rt = request.app[RUNTIME]
    links = link_summary(rt)
    ok = all(bool(info.get("connected")) for info in links.values())
    return web.json_response(
        {"status": "ok" if ok else "degraded", "links": links, "uptime_s": round(rt.uptime_s(), 3)}
    )


async def metrics_handler(request: web.Request) -> web.Response:
    """GET /metrics: Prometheus text format."""
    body = metrics.render(request.app[REGISTRY])
    return web.Response(body=body, headers={"Content-Type": CONTENT_TYPE_LATEST})


def create_app(bus: Bus, config: Config, runtime: Runtime | None = None) -> web.Application:
    """Build the aiohttp application for a bus and config (tests build it without running the daemon)."""
    rt = runtime if runtime is not None else Runtime(config=config, bus=bus)
    app = web.Application(client_max_size=config.api.max_body_bytes)
    app[RUNTIME] = rt
    app[REGISTRY] = metrics.make_registry(rt)
    app.router.add_get("/api/health", health)
    app.router.add_get("/metrics", metrics_handler)
    return app
