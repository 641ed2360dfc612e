"""Out-of-order measurements (robot_localization's smooth_lagged_data): saved states, rewind and replay.

The filter's state is saved once per measurement timestamp, with the measurements themselves, for
history_length_s. A measurement older than the filter's time rewinds the filter to the last state before it
and replays it with every later measurement in time order, so late data (the phone's IMU arriving after the
wheels) gives the same estimate as if it had arrived in order. Pure: no clock; the node owns the queue.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Protocol

from roverd.core.ekf import EkfSnapshot
from roverd.core.measurement import Measurement


class FilterLike(Protocol):
    """What FusionHistory needs from Ekf or Ekf2d."""

    @property
    def last_time(self) -> float | None: ...

    @property
    def initialized(self) -> bool: ...

    def process(self, m: Measurement) -> bool: ...

    def snapshot(self) -> EkfSnapshot: ...

    def restore(self, snap: EkfSnapshot) -> None: ...


class FusionHistory:
    """Feeds a filter, rewinding and replaying when a measurement is older than the filter's time."""

    def __init__(self, ekf: FilterLike, history_length_s: float) -> None:
        if history_length_s < 0.0 or not math.isfinite(history_length_s):
            raise ValueError("history_length_s must be finite and >= 0")
        self._ekf = ekf
        self._history_s = history_length_s
        self._seq = 0
        # (time key, snapshot after the last measurement at that time); -inf is the filter before any data
        self._states: deque[tuple[float, EkfSnapshot]] = deque()
        self._measurements: deque[tuple[float, int, Measurement]] = deque()
        self.rewinds = 0  # times a late measurement was replayed into the history
        self.uncovered = 0  # late measurements older than the history (fused without rewinding)
        self.replayed = 0  # earlier-fused measurements run through the filter again by the rewinds
        if history_length_s > 0.0:
            start = ekf.last_time if ekf.last_time is not None and ekf.initialized else -math.inf
            self._states.append((start, ekf.snapshot()))

    @property
    def filter(self) -> FilterLike:
        """The wrapped filter."""
        return self._ekf

    @property
    def history_length_s(self) -> float:
        """How far back (s) late measurements can be replayed."""
        return self._history_s

    def process(self, m: Measurement) -> bool:
        """Fuse m at its own time, rewinding if it is late; True if the filter accepted m."""
        self._seq += 1
        last = self._ekf.last_time
        late = self._ekf.initialized and last is not None and m.t < last
        if not late or self._history_s <= 0.0:
            return self._run(m, self._seq)
        # Drop states at or after m.t: they are recomputed by the replay.
        while self._states and self._states[-1][0] >= m.t:
            self._states.pop()
        if not self._states:
            # History too short: robot_localization then corrects without predicting; do the same.
            self.uncovered += 1
            self._measurements.clear()
            accepted = self._ekf.process(m)
            self._save(self._seq, m)
            return accepted
        self.rewinds += 1
        state_t, snap = self._states[-1]
        self._ekf.restore(snap)
        replay: list[tuple[float, int, Measurement]] = [(m.t, self._seq, m)]
        while self._measurements and self._measurements[-1][0] > state_t:
            replay.append(self._measurements.pop())
        replay.sort(key=lambda item: (item[0], item[1]))
        self.replayed += len(replay) - 1
        accepted = False
        for _, seq, meas in replay:
            ok = self._run(meas, seq, expire=False)
            if seq == self._seq:
                accepted = ok
        self._expire()
        return accepted

    def amend(self) -> None:
        """The filter's state was changed at its own time outside a measurement (`set_state`): a rewind to
        that time restores the changed state, not the one saved before the change."""
        t = self._ekf.last_time
        key = -math.inf if t is None else t
        if self._states and self._states[-1][0] == key:
            self._states.pop()
        self._states.append((key, self._ekf.snapshot()))

    def _run(self, m: Measurement, seq: int, expire: bool = True) -> bool:
        accepted = self._ekf.process(m)
        if self._history_s > 0.0:
            self._save(seq, m)
            if expire:
                self._expire()
        return accepted

    def _save(self, seq: int, m: Measurement) -> None:
        t = self._ekf.last_time
        key = -math.inf if t is None else t
        self._measurements.append((m.t, seq, m))
        # one state per timestamp: the one after the last measurement at that time
        if self._states and self._states[-1][0] == key:
            self._states.pop()
        self._states.append((key, self._ekf.snapshot()))

    def _expire(self) -> None:
        last = self._ekf.last_time
        if last is None:
            return
        cutoff = last - self._history_s
        # keep the newest state at or before the cutoff, so anything newer than the cutoff can be replayed
        while len(self._states) > 1 and self._states[1][0] <= cutoff:
            self._states.popleft()
        oldest = self._states[0][0] if self._states else math.inf
        # measurements up to the oldest state's time are already inside it
        while self._measurements and self._measurements[0][0] <= oldest:
            self._measurements.popleft()
