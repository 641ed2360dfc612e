"""The thesis's Table 6.1 on the simulator: the 5.5-minute field loop through the three fusion configurations.

One headless run of the loop (default simulator noise, seed 1) is recorded once per session and replayed; the
assertions are the issue's goals: loop-closure errors and the global filter's covariance matching its error.
Then the GPS error families (sim.gps_preset) on a short loop: the global estimate against an oracle, raw GPS
and dead reckoning, all absolute end errors (bench/bench_fusion.py).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from bench.bench_fusion import FAMILIES, OFFSETS_DEG, RunResult, one_run, summarize
from bench.bench_fusion import table as family_table
from roverd import config as config_mod
from roverd.replay import ReplayResult, replay, table
from roverd.sim.headless import HeadlessRun, run_headless
from roverd.sim.phone import PhoneTiming
from roverd.sim.scenarios import field_loop

GPS = "wheel+imu+gps"
# Errors of a GPS-anchored estimate are correlated over about a minute, so a 333 s run holds about 5
# independent looks at its NEES: the band for the run's mean NEES is that of 5 samples of 2 dof.
INDEPENDENT_SAMPLES = 5


def nees_band(dof: int, samples: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band for the mean of `samples` NEES values of `dof` degrees of freedom."""
    k = dof * samples
    return chi2.ppf((1 - p) / 2, k) / samples, chi2.ppf((1 + p) / 2, k) / samples


@pytest.fixture(scope="module")
def loop(tmp_path_factory: pytest.TempPathFactory) -> tuple[HeadlessRun, Path, ReplayResult]:
    path = tmp_path_factory.mktemp("loop") / "field_loop.mcap"
    run = run_headless(config_mod.Config(), field_loop(), record=path)
    result = replay(str(path), config_mod.Config())
    print("\n" + table(result))
    return run, path, result


def _closure(result: ReplayResult, name: str) -> float:
    lx, ly = result.tracks[name].loop_closure_xy()
    return math.hypot(lx, ly)


def test_truth_closes_and_the_table_has_three_rows(loop: tuple[HeadlessRun, Path, ReplayResult]) -> None:
    run, _, result = loop
    assert run.duration_s == pytest.approx(333.0, abs=0.5)
    assert run.truth_closure_m < 0.5
    assert list(result.tracks) == ["wheel", "wheel+imu", GPS]
    for track in result.tracks.values():
        assert 110.0 < track.path_length_m() < 160.0  # the 123 m loop, GPS jitter included


def test_wheel_only_drifts_and_the_imu_fixes_most_of_it(loop: tuple[HeadlessRun, Path, ReplayResult]) -> None:
    _, _, result = loop
    wheel, imu = _closure(result, "wheel"), _closure(result, "wheel+imu")
    assert wheel > 5.0  # skid-steer turns: the thesis's 97.6 m row
    assert imu <= 3.0  # the goal (thesis: 17.5 m)
    assert imu < wheel / 3


def test_gps_configuration_is_consistent(loop: tuple[HeadlessRun, Path, ReplayResult]) -> None:
    _, _, result = loop
    errs = result.errors(GPS, every_s=1.0)
    assert len(errs) > 300
    nees = np.array([e[3] for e in errs])
    lo, hi = nees_band(2, INDEPENDENT_SAMPLES)
    assert lo < float(nees.mean()) < hi
    # and at the end, where the loop-closure error is read: inside the 95% band of a single 2-dof value
    assert chi2.ppf(0.025, 2) < nees[-1] < chi2.ppf(0.975, 2)
    # the filter's sigma is metres, as the GPS is, not the 0.75 m of fusing correlated fixes as white
    assert math.sqrt(result.tracks[GPS].final.cov_xy[0][0]) > 1.0


def test_robot_localization_semantics_are_overconfident_on_correlated_fixes(
    loop: tuple[HeadlessRun, Path, ReplayResult],
) -> None:
    _, path, _ = loop
    rl = config_mod.load(None, overrides={"fusion.navsat.gps_error_model": "fixed",
                                          "fusion.navsat.gps_error_correlation_s": 0.0,
                                          "fusion.navsat.uncertain_datum": False})
    result = replay(str(path), rl, [GPS])
    nees = np.array([e[3] for e in result.errors(GPS, every_s=1.0)])
    assert float(nees.mean()) > nees_band(2, INDEPENDENT_SAMPLES)[1]


# GPS error families x seeds x compass offsets, each run headless on a short loop (bench/bench_fusion.py at
# a smaller size: `python -m bench fusion` runs 3 x 6 x 3 on the thesis loop, table in docs/fusion.md). The
# phone's IMU at 10 Hz (SensorServer's default is 5) keeps the six runs cheap.
SHORT_LOOP = {"long_leg_m": 25.0, "short_leg_m": 12.5, "duration_s": 160.0}
SEEDS = (1, 2)
CHEAP = {"sim.phone_rate_hz": 10.0}


@pytest.fixture(scope="module")
def families() -> list[RunResult]:
    """Each family on two seeds, the compass 0, 90 and 180 degrees off in turn."""
    runs = [(fam, seed, OFFSETS_DEG[k % len(OFFSETS_DEG)])
            for k, (fam, seed) in enumerate((f, s) for f in FAMILIES for s in SEEDS)]
    return [one_run(fam, seed, offset, field_loop(**SHORT_LOOP), CHEAP) for fam, seed, offset in runs]


def test_gps_fusion_beats_raw_gps_and_dead_reckoning_and_nears_the_oracle_in_every_family(
    families: list[RunResult],
) -> None:
    summary = summarize(families)
    print("\n" + family_table(summary))
    assert set(summary) == set(FAMILIES)
    for fam, row in summary.items():
        assert row["ours_m"] < row["raw_gps_m"], fam
        assert row["ours_m"] < row["dead_reckoning_m"], fam
        assert row["ours_m"] <= 1.15 * row["oracle_m"] + 0.1, fam  # (+0.1 m: two short runs per family)


def test_gps_fusion_is_consistent_and_its_track_is_smooth_in_every_family(families: list[RunResult]) -> None:
    for fam, row in summarize(families).items():
        assert row["nees_lo"] < row["nees"] < row["nees_hi"], fam
        assert row["path_ratio_worst"] <= 0.05, fam  # no jagged jumps: the map's path is the truth's


@pytest.mark.slow
def test_the_apps_default_5_hz_with_per_sensor_offsets_closes_the_loop_as_50_hz_does(
    loop: tuple[HeadlessRun, Path, ReplayResult], tmp_path: Path,
) -> None:
    # The same loop with the phone at SensorServer's default 5 Hz, its gyroscope and rotation vector 150 and
    # 140 ms after the accelerometer: pairing by each sensor's own time keeps dead reckoning as good.
    _, _, at_50_hz = loop
    timing = PhoneTiming(rate_hz=5.0, offsets_s=(("accelerometer", 0.0), ("gyroscope", 0.150),
                                                 ("rotation_vector", 0.140), ("magnetic_field", 0.075)))
    path = tmp_path / "loop_5hz.mcap"
    run_headless(config_mod.Config(), field_loop(), record=path, phone_timing=timing)
    at_5_hz = replay(str(path), config_mod.Config(), ["wheel+imu"])
    assert _closure(at_5_hz, "wheel+imu") == pytest.approx(_closure(at_50_hz, "wheel+imu"), rel=0.10)
