"""Per-client limits of the API: motion commands per second and open WebSockets, keyed by remote address.

A client is its remote address, not its connection: one client that opens many connections or many HTTP
requests shares one command budget and one WebSocket quota. Commands beyond the budget are refused at once
(never queued), so the rover only ever acts on the newest commands a client was allowed to send.
"""

from __future__ import annotations

from roverd.clock import MONOTONIC, Clock

MAX_TRACKED_CLIENTS = 1024


class TokenBucket:
    """`rate_hz` sustained, bursts up to one second's worth; the clock is passed in so tests can hold it still."""

    def __init__(self, rate_hz: float, now: float) -> None:
        self.rate_hz = rate_hz
        self.tokens = rate_hz
        self.stamp = now

    def take(self, now: float) -> bool:
        """True when one more command may pass at time `now` (s)."""
        self.tokens = min(self.rate_hz, self.tokens + (now - self.stamp) * self.rate_hz)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False

    def full_at(self, now: float) -> bool:
        """True when the bucket has refilled completely by `now` (s): forgetting it then changes nothing."""
        return self.tokens + (now - self.stamp) * self.rate_hz >= self.rate_hz


class ClientLimits:
    """Command budgets and WebSocket counts per client, shared by every connection and request of that client."""

    def __init__(self, cmd_rate_hz: float, ws_per_client: int, ws_total: int,
                 clock: Clock = MONOTONIC) -> None:
        self.cmd_rate_hz = cmd_rate_hz
        self.ws_per_client = ws_per_client
        self.ws_total = ws_total
        self.clock = clock
        self._buckets: dict[str, TokenBucket] = {}
        self._ws_open: dict[str, int] = {}

    def take_command(self, client: str) -> bool:
        """True when `client` may send one more motion command now; False: refuse it."""
        now = self.clock.now()
        bucket = self._buckets.get(client)
        if bucket is None:
            if len(self._buckets) >= MAX_TRACKED_CLIENTS:
                self._forget_full_buckets(now)
            bucket = self._buckets[client] = TokenBucket(self.cmd_rate_hz, now)
        return bucket.take(now)

    def _forget_full_buckets(self, now: float) -> None:
        # A refilled bucket is the same as a new one, so dropping those bounds memory against a client that
        # rotates addresses without giving anyone a fresh burst.
        for key in [k for k, b in self._buckets.items() if b.full_at(now)]:
            del self._buckets[key]

    def open_websocket(self, client: str) -> str | None:
        """Count one more WebSocket for `client`; None when allowed, else why not ("per_client" or "total")."""
        if sum(self._ws_open.values()) >= self.ws_total:
            return "total"
        if self._ws_open.get(client, 0) >= self.ws_per_client:
            return "per_client"
        self._ws_open[client] = self._ws_open.get(client, 0) + 1
        return None

    def close_websocket(self, client: str) -> None:
        """Release one WebSocket counted by open_websocket."""
        left = self._ws_open.get(client, 0) - 1
        if left > 0:
            self._ws_open[client] = left
        else:
            self._ws_open.pop(client, None)

    def websockets(self, client: str | None = None) -> int:
        """Open WebSockets of one client, or of all clients."""
        if client is None:
            return sum(self._ws_open.values())
        return self._ws_open.get(client, 0)
