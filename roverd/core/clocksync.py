"""Device clock -> laptop monotonic clock, from arrival times alone (pure: `now` is an argument).

Every message carries the device time d at which it was measured and is stamped with the laptop time a at which
it arrived: a = d + offset + delay, with delay >= delay_min. The lower envelope of r = a - d over a sliding
window is offset + delay_min; messages above it were merely delayed in the network. The envelope is kept as
the minimum of r per device-time bucket; a straight support line under those minima (the edge of their lower
convex hull that spans the window's middle, as in Moon et al., "Estimation and removal of clock skew from
network delay measurements", 1999) tracks the slow drift between the two crystals. A stamp is d + line(d),
never later than the arrival.

Absurd device stamps (a corrupt or hostile message) must not steer the estimate: a sample far off the line is
never a jitter residual; one that arrives "before it was sent" resets the estimate only when `jump_confirm`
consecutive samples agree on the new offset, and a late one only when it stays late in both clocks. A stamp
that would place a message more than `max_delay_s` before its arrival is not trusted: it gets the arrival time.

The unknowable part is delay_min itself (one-way delays cannot be told apart from an offset); on USB or a
LAN it is about a millisecond, and `min_delay_s` removes a known floor.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ClockSyncConfig:
    """Estimator parameters; times in seconds of device time unless named otherwise."""

    window_s: float = 30.0  # how long an envelope point is remembered
    bucket_s: float = 0.5  # envelope resolution: one minimum per bucket
    min_skew_span_s: float = 5.0  # envelope must span this much before drift is estimated
    max_skew_ppm: float = 200.0  # crystals drift tens of ppm; a larger fitted skew is noise
    jump_threshold_s: float = 0.5  # a residual this large means the clock jumped (reboot, suspend)
    jump_persist_s: float = 2.0  # ... if it lasts this long in both clocks (not a burst after a stall)
    jump_confirm: int = 3  # consecutive early samples with one new offset confirm a forward jump
    max_delay_s: float = 5.0  # a stamp earlier than arrival - this is not believed: arrival instead
    min_delay_s: float = 0.0  # known transport latency floor subtracted from every stamp
    jitter_history: int = 2000  # residuals kept for the percentile statistics


@dataclass(frozen=True, slots=True)
class ClockStats:
    """Estimator state for /metrics: offset = laptop - device (s) at the newest device time, jitter > 0."""

    samples: int
    resets: int
    locked: bool
    offset_s: float
    skew_ppm: float
    jitter_p50_s: float
    jitter_p99_s: float
    jitter_max_s: float
    outliers: int  # samples off the line by more than the jump threshold (not in the jitter statistics)


class ClockSync:
    """Robust offset and drift estimator mapping one device clock onto the laptop's monotonic clock."""

    def __init__(self, config: ClockSyncConfig | None = None) -> None:
        """Start unlocked; the first sample locks the estimate."""
        self._cfg = config or ClockSyncConfig()
        self._resets = 0
        self._samples = 0
        self._outliers = 0
        # The last jitter_history residuals in arrival order, and the same values kept sorted: the percentiles
        # are then two lookups (stats() runs at every link export, many times a second).
        self._residuals: deque[float] = deque()
        self._sorted: list[float] = []
        self._clear()

    def _clear(self) -> None:
        self._buckets: dict[int, tuple[float, float]] = {}  # bucket -> (device time rel. to ref, min r)
        self._ref: float | None = None  # device time origin, for numerical headroom in the fit
        self._newest_key = -(2**62)
        self._a = 0.0  # line: r = a + s * (d - ref)
        self._s = 0.0
        self._dirty = False
        self._late_since: tuple[float, float] | None = None  # (now, d) when residuals went large
        self._early: list[float] = []  # r = now - d of consecutive early samples (a forward jump, or garbage)

    def reset(self) -> None:
        """Forget the estimate (call when the device may have rebooted, e.g. after a reconnect)."""
        self._clear()
        self._resets += 1

    @property
    def locked(self) -> bool:
        """True once at least one sample has been seen since the last reset."""
        return self._ref is not None

    def to_local(self, device_t_s: float) -> float:
        """Laptop monotonic time (s) for a device time (s), from the current estimate; NaN before locking."""
        if self._ref is None:
            return math.nan
        if self._dirty:
            self._fit()
        return device_t_s + self._a + self._s * (device_t_s - self._ref) - self._cfg.min_delay_s

    def stamp(self, device_t_s: float, now: float) -> float:
        """Laptop time (s) for a device time without learning from its arrival (for streams with extra
        latency of their own, e.g. GPS fixes delivered long after the fix, that share the IMU's estimate);
        `now` before locking."""
        if self._ref is None or not math.isfinite(device_t_s):
            return now
        return self._bounded(self.to_local(device_t_s), now)

    def _bounded(self, t: float, now: float) -> float:
        if not now - self._cfg.max_delay_s <= t:
            return now
        return min(t, now)

    def update(self, device_t_s: float, now: float) -> float:
        """Record a message measured at device time d (s) that arrived at laptop time `now` (s); return the
        laptop monotonic time (s) at which it was measured."""
        if not (math.isfinite(device_t_s) and math.isfinite(now)):
            return now
        self._samples += 1
        r = now - device_t_s
        if self._ref is not None:
            e = r - self._line(device_t_s)
            if abs(e) <= self._cfg.jump_threshold_s:
                self._late_since = None
                self._early.clear()
                self._remember(e)
            elif self._is_jump(e, r, device_t_s, now):
                self.reset()
            else:
                self._outliers += 1
                if e < 0.0:
                    return now  # not learnt from: the line says it arrived before it was measured
        if self._ref is None:
            self._ref = device_t_s
        self._add(device_t_s, r)
        return self._bounded(self.to_local(device_t_s), now)

    def stats(self) -> ClockStats:
        """Offset, drift and arrival-jitter percentiles (delay above the envelope) for /metrics."""
        v = self._sorted
        if v:
            p50, p99, pmax = _percentile(v, 0.5), _percentile(v, 0.99), v[-1]
        else:
            p50 = p99 = pmax = math.nan
        offset = math.nan
        if self._ref is not None:
            if self._dirty:
                self._fit()
            # keys grow with device time, so the newest key's bucket holds the newest envelope point
            newest = self._buckets[self._newest_key][0] + self._ref
            offset = self._line(newest)
        return ClockStats(
            samples=self._samples,
            resets=self._resets,
            locked=self.locked,
            offset_s=offset,
            skew_ppm=self._s * 1e6,
            jitter_p50_s=p50,
            jitter_p99_s=p99,
            jitter_max_s=pmax,
            outliers=self._outliers,
        )

    # --- internals -------------------------------------------------------------------------------------

    def _remember(self, e: float) -> None:
        if len(self._residuals) >= self._cfg.jitter_history:
            old = self._residuals.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, old)]
        self._residuals.append(e)
        bisect.insort(self._sorted, e)

    def _line(self, d: float) -> float:
        if self._dirty:
            self._fit()
        assert self._ref is not None
        return self._a + self._s * (d - self._ref)

    def _is_jump(self, e: float, r: float, d: float, now: float) -> bool:
        cfg = self._cfg
        if e < 0.0:
            self._late_since = None
            # Arriving long before it could have been sent: the clocks moved (laptop suspend), or the stamp is
            # garbage. Only a run of samples that agree on the new offset tells the two apart.
            if self._early and abs(r - self._early[0]) > cfg.jump_threshold_s:
                self._early.clear()
            self._early.append(r)
            return len(self._early) >= cfg.jump_confirm
        self._early.clear()
        if self._late_since is None or d < self._late_since[1]:
            self._late_since = (now, d)
            return False
        n0, d0 = self._late_since
        # A stalled link delivers a burst late: device time advances, laptop time barely does. A device
        # clock that jumped back stays late while both clocks run on.
        return now - n0 >= cfg.jump_persist_s and d - d0 >= cfg.jump_persist_s / 2.0

    def _add(self, d: float, r: float) -> None:
        cfg = self._cfg
        assert self._ref is not None
        x = d - self._ref
        key = math.floor(x / cfg.bucket_s)
        span = math.ceil(cfg.window_s / cfg.bucket_s)
        if key < self._newest_key - span:
            return  # older than the window (a straggler): it would only bend the envelope
        old = self._buckets.get(key)
        if old is None or r < old[1]:
            self._buckets[key] = (x, r)
            self._dirty = True
        if key > self._newest_key:
            self._newest_key = key
            oldest = key - span
            stale = [k for k in self._buckets if k < oldest]
            for k in stale:
                del self._buckets[k]
            if stale:
                self._dirty = True

    def _fit(self) -> None:
        self._dirty = False
        pts = sorted(self._buckets.values())
        s = 0.0
        if len(pts) >= 2 and pts[-1][0] - pts[0][0] >= self._cfg.min_skew_span_s:
            hull = _lower_hull(pts)
            mid = 0.5 * (pts[0][0] + pts[-1][0])
            for (x0, y0), (x1, y1) in zip(hull, hull[1:], strict=False):
                if x0 <= mid <= x1:
                    s = (y1 - y0) / (x1 - x0)
                    break
            lim = self._cfg.max_skew_ppm * 1e-6
            s = min(lim, max(-lim, s))
        # The support line with slope s: no envelope point lies below it.
        self._s = s
        self._a = min(y - s * x for x, y in pts)


def _percentile(v: list[float], q: float) -> float:
    """The q-quantile (0..1) of sorted finite values, as numpy's default ("linear") method computes it, to the
    bit: the same virtual index and the same two-sided interpolation."""
    n = len(v)
    virtual = (n - 1) * q
    lo = math.floor(virtual)
    gamma = virtual - lo
    hi = min(lo + 1, n - 1)
    a, b = v[lo], v[hi]
    d = b - a
    # numpy interpolates from the nearer end, so the result is exact when gamma is 0 or 1
    return b - d * (1.0 - gamma) if gamma >= 0.5 else a + d * gamma


def _lower_hull(pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Lower convex hull of points sorted by x (Andrew's monotone chain)."""
    hull: list[tuple[float, float]] = []
    for p in pts:
        while len(hull) >= 2:
            (ox, oy), (ax, ay) = hull[-2], hull[-1]
            if (ax - ox) * (p[1] - oy) - (ay - oy) * (p[0] - ox) <= 0.0:
                hull.pop()
            else:
                break
        hull.append(p)
    return hull
