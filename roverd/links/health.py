"""Link health on the bus: `link/arduino` and `link/phone`, published by the links themselves.

A link keeps its counters where it updates them and offers a health message whenever they may have changed;
`HealthPublisher` passes it on at once when a flag that a reader acts on changed (connected, problem, ...),
and otherwise at most every `period_s`, so counters that move at sensor rates cost a few messages a second.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping
from operator import attrgetter
from typing import Any, Generic, TypeVar

from roverd.bus import Topic
from roverd.messages import PhoneHealth

H = TypeVar("H")

HEALTH_PERIOD_S = 0.5


class HealthPublisher(Generic[H]):
    """Publishes offered health messages on `topic`: on a change of `flags(msg)`, else every `period_s`."""

    def __init__(self, topic: Topic[H], flags: Callable[[H], Hashable], stamp: Callable[[H], float],
                 period_s: float = HEALTH_PERIOD_S) -> None:
        self._topic = topic
        self._flags = flags
        self._stamp = stamp
        self.period_s = period_s
        self._last: H | None = None

    def wants(self, t: float, flags: Hashable) -> bool:
        """Whether a message stamped t with these flags would be published (the rule `offer` applies), without
        building it: a link offering at its data rate builds the message only when it goes out."""
        last = self._last
        return last is None or flags != self._flags(last) or not t - self._stamp(last) < self.period_s

    def offer(self, msg: H) -> bool:
        """Publish msg if its flags differ from the last published one's or period_s has passed; True if sent."""
        if not self.wants(self._stamp(msg), self._flags(msg)):
            return False
        self._last = msg
        self._topic.publish(msg)
        return True


def _int(stats: Mapping[str, Any], key: str) -> int:
    v = stats.get(key, 0)
    return v if isinstance(v, int) and not isinstance(v, bool) else 0


def _float(stats: Mapping[str, Any], key: str) -> float:
    v = stats.get(key)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else float("nan")


def phone_stats_flags(stats: Mapping[str, Any]) -> tuple[bool, bool, tuple[tuple[str, bool], ...], bool, str | None,
                                                         str | None]:
    """`phone_flags` of the message `phone_health` makes of the view `stats`, without making it."""
    streams = stats.get("streams") or {}
    problem = stats.get("problem")
    source = stats.get("orientation_source")
    return (bool(stats.get("connected")), bool(stats.get("configured")),
            tuple((str(k), bool(v)) for k, v in streams.items()), bool(stats.get("clock_locked")),
            problem if isinstance(problem, str) else None, source if isinstance(source, str) else None)


def phone_health(t: float, stats: Mapping[str, Any]) -> PhoneHealth:
    """The typed message of the phone link's public view (`PhoneLink.out`) at laptop time t, s."""
    connected, configured, streams, clock_locked, problem, source = phone_stats_flags(stats)
    return PhoneHealth(
        t=t, connected=connected, configured=configured,
        imu_samples=_int(stats, "imu_samples"), gps_fixes=_int(stats, "gps_fixes"), rejected=_int(stats, "rejected"),
        overrun=_int(stats, "overrun"), refused_senders=_int(stats, "refused_senders"),
        reconnects=_int(stats, "reconnects"), streams=streams,
        clock_locked=clock_locked, clock_jitter_p50_ms=_float(stats, "clock_jitter_p50_ms"),
        clock_jitter_p99_ms=_float(stats, "clock_jitter_p99_ms"), clock_skew_ppm=_float(stats, "clock_skew_ppm"),
        problem=problem, orientation_source=source,
    )


# What a reader of link/phone acts on, published at once when it changes; `phone_stats_flags` reads the same
# fields, in this order, from the link's view before a message is built.
PHONE_FLAG_FIELDS = ("connected", "configured", "streams", "clock_locked", "problem", "orientation_source")
phone_flags: Callable[[PhoneHealth], Hashable] = attrgetter(*PHONE_FLAG_FIELDS)
