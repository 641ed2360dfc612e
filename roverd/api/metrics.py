"""Prometheus metrics: bus counters, loop lag and link counters, collected on each scrape.

Two views of the same collector. The public one (GET /metrics without the token) shows the daemon's health:
bus counters of every topic except those that carry commands (their rates say when and how the rover is
driven), loop lag, uptime, node restarts, link connected flags and link health counters. The full one (with
the bearer token) adds the command topics, every numeric link statistic and the API's refusal counters.
"""

from __future__ import annotations

from collections.abc import Iterator

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from roverd.api.http import Refusals
from roverd.api.state import PUBLIC_LINK_COUNTERS, link_view, links_by_name
from roverd.runtime import Runtime
from roverd.topics import CMD_VEL, MOTOR_CMD, WHEEL_TARGETS

COMMAND_TOPICS = frozenset(t.name for t in (CMD_VEL, WHEEL_TARGETS, MOTOR_CMD))


class RoverdCollector(Collector):
    """Reads the live counters at scrape time, so nothing on the hot path updates metric objects."""

    def __init__(self, runtime: Runtime, refusals: Refusals, public: bool) -> None:
        self.runtime = runtime
        self.refusals = refusals
        self.public = public

    def collect(self) -> Iterator[CounterMetricFamily | GaugeMetricFamily]:
        rt = self.runtime
        published = CounterMetricFamily("roverd_bus_published", "Messages published per topic", labels=["topic"])
        delivered = CounterMetricFamily(
            "roverd_bus_delivered", "Messages delivered per subscriber", labels=["topic", "subscriber"]
        )
        dropped = CounterMetricFamily(
            "roverd_bus_dropped", "Messages dropped per subscriber", labels=["topic", "subscriber", "policy"]
        )
        errors = CounterMetricFamily(
            "roverd_bus_listener_errors", "Exceptions raised by listeners", labels=["topic", "subscriber"]
        )
        for topic in rt.bus.topics():
            if self.public and topic.name in COMMAND_TOPICS:
                continue
            published.add_metric([topic.name], topic.published)
            for s in topic.subscriber_stats():
                delivered.add_metric([topic.name, s.name], s.delivered)
                dropped.add_metric([topic.name, s.name, s.policy], s.dropped)
                errors.add_metric([topic.name, s.name], s.errors)
        yield from (published, delivered, dropped, errors)

        lag = GaugeMetricFamily("roverd_loop_lag_seconds", "Event loop lag measured by a periodic probe")
        lag.add_metric([], rt.loop_lag_s)
        yield lag
        up = GaugeMetricFamily("roverd_uptime_seconds", "Seconds since start")
        up.add_metric([], rt.uptime_s())
        yield up
        restarts = CounterMetricFamily("roverd_node_restarts", "Node restarts after a crash", labels=["node"])
        for node, n in rt.node_restarts.items():
            restarts.add_metric([node], n)
        yield restarts

        connected = GaugeMetricFamily("roverd_link_connected", "1 when the link is up", labels=["link"])
        numbers = GaugeMetricFamily("roverd_link_value", "Numeric link statistics", labels=["link", "name"])
        for link, health in links_by_name(rt.bus).items():
            info = link_view(health)
            connected.add_metric([link], 1.0 if info.get("connected") else 0.0)
            for key, value in info.items():
                if self.public and key not in PUBLIC_LINK_COUNTERS:
                    continue
                if isinstance(value, int | float) and not isinstance(value, bool):
                    numbers.add_metric([link, key], float(value))
        yield connected
        yield numbers
        if not self.public:
            refused = CounterMetricFamily("roverd_api_refused", "Requests and messages the API refused",
                                          labels=["reason"])
            for reason, n in sorted(self.refusals.counts.items()):
                refused.add_metric([reason], n)
            yield refused


def make_registry(runtime: Runtime, refusals: Refusals, public: bool) -> CollectorRegistry:
    """A registry of this daemon's metrics alone (no process-global state, so tests can build many apps)."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(RoverdCollector(runtime, refusals, public))
    return registry


def render(registry: CollectorRegistry) -> bytes:
    """The Prometheus text exposition of the registry."""
    return generate_latest(registry)
