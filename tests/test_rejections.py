"""Per-sensor tallies: fused and rejected counts, the rejection streak, and one warning per long streak."""

from __future__ import annotations

import numpy as np
import pytest

from roverd.core.rejections import RESEED_MIN_FIXES, Rejections, reseed_offset


def test_counts_and_the_streak_runs_from_the_last_fused_one_to_the_last_rejected_one() -> None:
    r = Rejections({"gps": "fixes", "odom": "measurements"}, warn_after_s=10.0)
    r.fused("gps", 1.0)
    for k in range(1, 9):
        assert not r.rejected("gps", 1.0 + k)  # 8 s: not yet
    gps = r.tallies["gps"]
    assert (gps.fused, gps.rejected, gps.in_a_row) == (1, 8, 8)
    assert gps.streak_s == pytest.approx(8.0)
    assert r.tallies["odom"].streak_s == 0.0 and r.warnings() == ()


def test_a_long_streak_warns_once_and_a_fused_measurement_ends_it() -> None:
    r = Rejections({"gps": "fixes"}, warn_after_s=10.0)
    r.fused("gps", 0.0)
    warned = [r.rejected("gps", 0.4 * k) for k in range(1, 41)]  # 16 s of fixes at 2.5 Hz, all refused
    assert warned.count(True) == 1 and warned.index(True) == 25  # the first past 10 s: 26 fixes in a row
    assert r.warnings() == ("gps: 40 fixes rejected in a row",)
    assert r.fused("gps", 16.4)  # ends a reported streak
    assert r.warnings() == () and r.tallies["gps"].streak_s == 0.0
    assert not r.fused("gps", 16.8)
    # a new streak is reported again
    assert [r.rejected("gps", 16.8 + 0.4 * k) for k in range(1, 41)].count(True) == 1


def test_a_sensor_never_fused_streaks_from_its_first_rejection() -> None:
    r = Rejections({"imu": "measurements"}, warn_after_s=10.0)
    assert not r.rejected("imu", 100.0)
    assert r.tallies["imu"].streak_s == 0.0
    assert r.rejected("imu", 110.5)
    assert r.warnings() == ("imu: 2 measurements rejected in a row",)


def test_batches_count_as_many() -> None:
    r = Rejections({"gps": "fixes"}, warn_after_s=10.0)
    r.fused("gps", 5.0, 20)
    r.rejected("gps", 5.0, 3)
    assert (r.tallies["gps"].fused, r.tallies["gps"].rejected, r.tallies["gps"].in_a_row) == (20, 3, 3)


GATE_SQ = 13.8  # the 0.999 chi-square gate on 2 dimensions


def _fixes(offsets: np.ndarray, sigma_m: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    return offsets, np.tile(np.eye(2) * sigma_m**2, (len(offsets), 1, 1))


def test_fixes_agreeing_on_a_shift_a_sure_filter_denies_give_that_shift() -> None:
    rng = np.random.default_rng(4)
    offsets, covs = _fixes(np.array([30.0, -40.0]) + rng.normal(0.0, 1.5, (25, 2)))
    offsets[3] = (200.0, 5.0)  # an outlier among them changes nothing
    got = reseed_offset(offsets, covs, np.eye(2) * 0.5, GATE_SQ)
    assert got is not None and np.hypot(*(got - (30.0, -40.0))) < 1.0


def test_scattered_outliers_a_filter_unsure_of_itself_or_too_few_fixes_give_nothing() -> None:
    rng = np.random.default_rng(5)
    assert reseed_offset(*_fixes(rng.normal(0.0, 50.0, (25, 2))), np.eye(2) * 0.5, GATE_SQ) is None
    shifted = _fixes(np.array([30.0, -40.0]) + rng.normal(0.0, 1.5, (25, 2)))
    assert reseed_offset(*shifted, np.eye(2) * 1e4, GATE_SQ) is None  # 100 m sigma: it would have fused them
    few = _fixes(np.array([30.0, -40.0]) + rng.normal(0.0, 1.5, (RESEED_MIN_FIXES - 1, 2)))
    assert reseed_offset(*few, np.eye(2) * 0.5, GATE_SQ) is None
