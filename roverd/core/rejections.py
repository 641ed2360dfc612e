"""Per-sensor tallies of fused and rejected measurements, and the rejection streaks worth a warning.

A filter that refuses every measurement of a sensor still looks healthy: it dead reckons and its covariance
stays small. Counting per sensor, and measuring how long a sensor has gone without being fused while it kept
being refused, is what makes that visible. Times are the measurements' own (s), never a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(slots=True)
class SensorTally:
    """One sensor's counts and its current rejection streak."""

    noun: str  # what one measurement of it is called in a warning ("fixes", "measurements")
    fused: int = 0
    rejected: int = 0
    in_a_row: int = 0  # rejected since the last fused one
    fused_t: float = math.nan  # time of the last fused measurement
    streak_t0: float = math.nan  # where the streak starts: the last fused one, or the streak's first rejection
    rejected_t: float = math.nan  # time of the last rejected one
    warned: bool = False  # this streak has been reported

    @property
    def streak_s(self) -> float:
        """Seconds from the last fused measurement to the last rejected one while rejecting, else 0."""
        return self.rejected_t - self.streak_t0 if self.in_a_row else 0.0

    def line(self, name: str) -> str:
        """The warning line, e.g. "gps: 25 fixes rejected in a row"."""
        return f"{name}: {self.in_a_row} {self.noun} rejected in a row"


class Rejections:
    """The tallies of one configuration's sensors; a streak longer than warn_after_s is reported once."""

    def __init__(self, nouns: dict[str, str], warn_after_s: float) -> None:
        self.tallies = {name: SensorTally(noun) for name, noun in nouns.items()}
        self.warn_after_s = warn_after_s

    def fused(self, name: str, t: float, n: int = 1) -> bool:
        """Count n fused measurements of name at time t; True if that ended a reported streak."""
        tally = self.tallies[name]
        tally.fused += n
        tally.fused_t = t
        ended = tally.warned
        if tally.in_a_row:
            tally.in_a_row = 0
            tally.warned = False
        return ended

    def rejected(self, name: str, t: float, n: int = 1) -> bool:
        """Count n rejected measurements of name at time t; True the first time this streak is too long."""
        tally = self.tallies[name]
        tally.rejected += n
        if not tally.in_a_row:
            tally.streak_t0 = tally.fused_t if math.isfinite(tally.fused_t) else t
        tally.in_a_row += n
        tally.rejected_t = t
        if tally.warned or not tally.streak_s > self.warn_after_s:
            return False
        tally.warned = True
        return True

    def warnings(self) -> tuple[str, ...]:
        """A line per sensor whose current streak is longer than warn_after_s."""
        return tuple(t.line(n) for n, t in self.tallies.items() if t.warned)


RESEED_MIN_FIXES = 5  # refused fixes a re-seed needs at least: a median of fewer is one outlier away from wrong


def reseed_offset(offsets_m: NDArray[np.float64], covariances_m2: NDArray[np.float64],
                  position_cov_m2: NDArray[np.float64], gate_sq: float) -> NDArray[np.float64] | None:
    """Where refused fixes put a filter that is sure of a wrong position: their median offset (m), or None.

    offsets_m (n x 2): each refused fix minus the filter's position at its time, so the robot's motion drops
    out; covariances_m2 (n x 2 x 2): the fixes' own; position_cov_m2 (2 x 2): the filter's. Outliers scatter, a
    shifted filter makes every offset the same: the median is returned when there are RESEED_MIN_FIXES
    offsets or more, most of them are within the gate (gate_sq, squared Mahalanobis) of the median on their
    own covariance, and the filter's covariance puts the median outside the gate.
    """
    if len(offsets_m) < RESEED_MIN_FIXES:
        return None
    median: NDArray[np.float64] = np.median(offsets_m, axis=0)
    dev = offsets_m - median
    # e' R^-1 e per fix: are they agreed on one offset?
    d2 = np.einsum("ij,ij->i", dev, np.linalg.solve(covariances_m2, dev[:, :, None])[:, :, 0])
    if np.count_nonzero(d2 < gate_sq) * 2 <= len(offsets_m):
        return None
    # m' P^-1 m: does the filter deny it?
    if float(median @ np.linalg.solve(position_cov_m2, median)) < gate_sq:
        return None
    return median
