"""Clock sync: phone clock hours off, 30 ms of one-sided network jitter, drift, jumps and stalls."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core.clocksync import ClockSync, ClockSyncConfig

OFFSET_S = 3 * 3600.0 + 17.123456  # laptop monotonic - phone elapsedRealtime
BASE_DELAY_S = 0.0008  # USB tethering floor


def simulate(
    clock: ClockSync,
    rng: np.random.Generator,
    *,
    rate_hz: float = 50.0,
    duration_s: float = 60.0,
    drift_ppm: float = 40.0,
    jitter: str = "uniform",
    jitter_s: float = 0.030,
    d0: float = 261337.004,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feed a simulated stream; return device times, true laptop times and the stamps."""
    n = int(rate_hz * duration_s)
    d = d0 + np.arange(n) / rate_hz
    truth = d0 + OFFSET_S + (d - d0) * (1.0 + drift_ppm * 1e-6)
    if jitter == "uniform":
        delay = rng.uniform(0.0, jitter_s, n)
    else:
        delay = rng.exponential(jitter_s, n)
    arrival = truth + BASE_DELAY_S + delay
    order = np.argsort(arrival)  # messages overtake each other on the way
    stamps = np.empty(n)
    for i in order:
        stamps[i] = clock.update(float(d[i]), float(arrival[i]))
    return d, truth, stamps


@pytest.mark.parametrize(
    ("jitter", "jitter_s", "drift_ppm"),
    [("uniform", 0.030, 40.0), ("uniform", 0.030, -75.0), ("exponential", 0.010, 40.0), ("exponential", 0.030, 0.0)],
)
def test_stamps_within_5_ms_of_truth(jitter: str, jitter_s: float, drift_ppm: float) -> None:
    rng = np.random.default_rng(6)
    clock = ClockSync()
    d, truth, stamps = simulate(clock, rng, jitter=jitter, jitter_s=jitter_s, drift_ppm=drift_ppm)
    settled = d - d[0] > 2.0
    err = stamps[settled] - truth[settled]
    assert np.max(np.abs(err)) < 0.005
    # the estimate sits on the delay floor: the error is the unknowable minimum delay, not the jitter
    assert np.median(err) == pytest.approx(BASE_DELAY_S, abs=0.0015)
    st_ = clock.stats()
    assert st_.locked and st_.resets == 0 and st_.samples == len(d)
    assert st_.skew_ppm == pytest.approx(drift_ppm, abs=15.0)
    assert st_.offset_s == pytest.approx(OFFSET_S + (d[-1] - d[0]) * drift_ppm * 1e-6 + BASE_DELAY_S, abs=0.003)


def test_jitter_statistics_for_metrics() -> None:
    clock = ClockSync()
    simulate(clock, np.random.default_rng(1), jitter="uniform", jitter_s=0.030)
    s = clock.stats()
    # delay above the floor is U(0, 30 ms): median 15 ms, 99th percentile 29.7 ms
    assert s.jitter_p50_s == pytest.approx(0.015, abs=0.002)
    assert s.jitter_p99_s == pytest.approx(0.0297, abs=0.002)
    assert s.jitter_max_s <= 0.032


def test_gps_rate_stream_still_tracks() -> None:
    # One fix per second: few envelope points, still well inside a GPS fix's own time error.
    clock = ClockSync()
    d, truth, stamps = simulate(clock, np.random.default_rng(2), rate_hz=1.0, duration_s=120.0)
    err = (stamps - truth)[10:]
    assert np.max(np.abs(err)) < 0.010


def test_first_stamp_is_the_arrival_and_no_stamp_is_after_it() -> None:
    clock = ClockSync()
    assert not clock.locked and math.isnan(clock.to_local(5.0))
    assert clock.update(100.0, 20100.05) == 20100.05
    assert clock.update(100.02, 20100.06) <= 20100.06
    # the lowest offset so far (20000.04 s) wins: the late third message is stamped when it was taken
    assert clock.update(100.04, 20100.2) == pytest.approx(20100.08, abs=1e-9)


def test_phone_reboot_resets_and_relocks() -> None:
    rng = np.random.default_rng(3)
    clock = ClockSync()
    simulate(clock, rng, duration_s=20.0)
    # After a reboot elapsedRealtime starts near zero again: the same laptop time is a far larger offset.
    d0 = 12.5
    t_lap0 = 261337.004 + OFFSET_S + 25.0
    errs = []
    for i in range(500):
        d = d0 + i * 0.02
        truth = t_lap0 + i * 0.02
        stamp = clock.update(d, truth + BASE_DELAY_S + rng.uniform(0.0, 0.030))
        if i > 200:
            errs.append(stamp - truth)
    assert clock.stats().resets == 1
    assert max(abs(e) for e in errs) < 0.005


def test_laptop_suspend_resets_after_a_few_agreeing_samples() -> None:
    clock = ClockSync()
    rng = np.random.default_rng(4)
    d, truth, _ = simulate(clock, rng, duration_s=10.0)
    # CLOCK_MONOTONIC stops during suspend, elapsedRealtime does not: the offset drops by the sleep.
    sleep_s = 120.0
    for k in range(ClockSyncConfig().jump_confirm):
        d_next = d[-1] + sleep_s + 0.02 * k
        t_next = truth[-1] + 0.02 * (k + 1)
        stamp = clock.update(d_next, t_next + 0.004)
        assert stamp == pytest.approx(t_next + 0.004)  # stamped on arrival, then relocked on it
    assert clock.stats().resets == 1


def test_one_absurd_stamp_changes_nothing_and_the_statistics_recover() -> None:
    clock = ClockSync()
    rng = np.random.default_rng(9)
    d, truth, _ = simulate(clock, rng, duration_s=10.0, drift_ppm=0.0)
    before = clock.stats()
    # one datagram stamped 1e30 ns, one stamped at device time zero, one NaN: none moves the estimate
    now = float(truth[-1] + 0.02)
    for bogus in (1e21, 0.0, 5e9, math.nan):
        assert clock.update(bogus, now) == now
    after = clock.stats()
    assert after.resets == 0 and after.offset_s == before.offset_s
    assert after.jitter_p99_s == before.jitter_p99_s and after.outliers == 3
    # and the stream goes on as before
    d2, truth2, stamps = simulate(clock, rng, duration_s=5.0, drift_ppm=0.0, d0=float(d[-1] + 0.04))
    assert clock.stats().resets == 0 and clock.stats().jitter_p99_s < 0.031


def test_absurd_first_stamp_is_forgotten_once_real_samples_persist() -> None:
    clock = ClockSync()
    assert clock.update(5e9, 1000.0) == 1000.0  # locks on garbage
    stamps = [clock.update(200.0 + 0.02 * i, 1000.05 + 0.02 * i) for i in range(200)]
    # late by 5e9 s on the garbage line: never believed, stamped on arrival, and the estimator resets
    assert all(abs(s - (1000.05 + 0.02 * i)) <= 0.06 for i, s in enumerate(stamps))
    assert clock.stats().resets == 1
    assert clock.stats().jitter_p99_s < 0.01


def test_network_stall_burst_keeps_estimate_and_stamps() -> None:
    clock = ClockSync()
    rng = np.random.default_rng(5)
    d, truth, _ = simulate(clock, rng, duration_s=20.0, drift_ppm=0.0)
    # WiFi stalls 2.5 s; the buffered readings arrive together afterwards.
    burst_d = d[-1] + 0.02 * np.arange(1, 126)
    burst_truth = truth[-1] + 0.02 * np.arange(1, 126)
    release = burst_truth[-1] + 0.05
    stamps = [clock.update(float(bd), float(release + 0.0001 * k)) for k, bd in enumerate(burst_d)]
    assert clock.stats().resets == 0
    assert np.max(np.abs(np.array(stamps) - burst_truth)) < 0.005


def test_known_transport_floor_is_removed() -> None:
    clock = ClockSync(ClockSyncConfig(min_delay_s=BASE_DELAY_S))
    d, truth, stamps = simulate(clock, np.random.default_rng(7), duration_s=20.0)
    assert np.median((stamps - truth)[200:]) == pytest.approx(0.0, abs=0.0008)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0.0, 1e6), st.floats(-1e6, 1e6)),
        min_size=1,
        max_size=60,
    )
)
def test_never_stamps_after_arrival_and_never_raises(pairs: list[tuple[float, float]]) -> None:
    clock = ClockSync()
    for device_t, now in pairs:
        stamp = clock.update(device_t, now)
        assert stamp <= now
        assert math.isfinite(stamp)
    s = clock.stats()
    assert s.samples == len(pairs)


def test_stamp_maps_without_learning() -> None:
    clock = ClockSync()
    assert clock.stamp(50.0, 7.0) == 7.0  # unlocked: receipt time
    d, truth, _ = simulate(clock, np.random.default_rng(8), duration_s=10.0, drift_ppm=0.0)
    before = clock.stats()
    # a GPS fix taken at device time d[-1] - 0.3 s, delivered 0.9 s after it was taken
    fix_d = float(d[-1] - 0.3)
    fix_truth = float(truth[-1] - 0.3)
    stamp = clock.stamp(fix_d, fix_truth + 0.9)
    assert stamp == pytest.approx(fix_truth, abs=0.003)
    assert clock.stats().samples == before.samples and clock.stats().offset_s == before.offset_s


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-0.5, 0.5, allow_nan=False), min_size=1, max_size=300),
       st.sampled_from([0.0, 0.01, 0.5, 0.99, 1.0]))
def test_percentile_is_numpys_to_the_bit(values: list[float], q: float) -> None:
    from roverd.core.clocksync import _percentile

    assert _percentile(sorted(values), q) == float(np.percentile(np.array(values), q * 100.0))


@pytest.mark.parametrize(("history", "jitter"), [(50, "uniform"), (2000, "exponential"), (7, "uniform")])
def test_jitter_statistics_equal_numpy_over_the_last_residuals(history: int, jitter: str) -> None:
    # The incremental window must give what percentiles over the last `history` residuals give, to the bit,
    # also after resets (a jump) and outliers, which do not enter the window.
    rng = np.random.default_rng(11)
    clock = ClockSync(ClockSyncConfig(jitter_history=history))
    checked = 0
    for k in range(3):
        d, _, _ = simulate(clock, rng, duration_s=8.0, jitter=jitter, d0=1000.0 + k * 5000.0)
        clock.update(float(d[-1]) + 0.02, float(d[-1]) + OFFSET_S + 3.0)  # one outlier, late by 3 s
        window = np.array(clock._residuals)
        assert len(window) == history if history < 399 else 399 * (k + 1) <= len(window) <= 400 * (k + 1)
        s = clock.stats()
        assert s.jitter_p50_s == float(np.percentile(window, 50.0))
        assert s.jitter_p99_s == float(np.percentile(window, 99.0))
        assert s.jitter_max_s == float(window.max())
        assert s.outliers == k + 1
        checked += 1
    assert checked == 3
