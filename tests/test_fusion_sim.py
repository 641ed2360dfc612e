"""The thesis's Table 6.1 on the simulator: the 5.5-minute field loop through the three fusion configurations.

One headless run of the loop (default simulator noise, seed 1) is recorded once per session and replayed; the
assertions are the issue's goals: loop-closure errors and the global filter's covariance matching its error.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from roverd import config as config_mod
from roverd.replay import ReplayResult, nearest_truth, replay, table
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


SEEDS = range(1, 7)


@pytest.fixture(scope="module")
def six_seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[int, ReplayResult]:
    """The loop under six noise draws: one seed says little about errors correlated over minutes."""
    out = {}
    for seed in SEEDS:
        cfg = config_mod.load(None, overrides={"sim.seed": seed})
        path = tmp_path_factory.mktemp(f"seed{seed}") / "loop.mcap"
        run_headless(cfg, field_loop(), record=path)
        out[seed] = replay(str(path), cfg, ["wheel+imu", GPS])
    return out


def _raw_gps_drift(result: ReplayResult) -> float:
    """|mean fix error over the last 30 s - over the first 10 s|, m: what the GPS alone says about closure."""
    nav = result.navsat[GPS]
    errs = []
    for f in result.fixes:
        tr = nearest_truth(result.truth, f.t)
        assert tr.lat_deg is not None and tr.lon_deg is not None
        fx, fy, _ = nav.geodetic_to_map(f.lat_deg, f.lon_deg, 0.0)
        tx, ty, _ = nav.geodetic_to_map(tr.lat_deg, tr.lon_deg, 0.0)
        errs.append((f.t, fx - tx, fy - ty))
    e = np.array(errs)
    start = e[e[:, 0] < e[0, 0] + 10.0, 1:].mean(axis=0)
    end = e[e[:, 0] > e[-1, 0] - 30.0, 1:].mean(axis=0)
    return float(np.hypot(*(end - start)))


def test_gps_fusion_over_six_seeds_beats_gps_alone_and_dead_reckoning_on_average(
    six_seeds: dict[int, ReplayResult],
) -> None:
    gps = np.array([_closure(r, GPS) for r in six_seeds.values()])
    dead = np.array([_closure(r, "wheel+imu") for r in six_seeds.values()])
    raw = np.array([_raw_gps_drift(r) for r in six_seeds.values()])
    print("\nseed  raw GPS drift  wheel+imu  wheel+imu+gps (m)\n" + "\n".join(
        f"{s:4d}  {a:13.2f}  {b:9.2f}  {c:13.2f}" for s, a, b, c in zip(SEEDS, raw, dead, gps, strict=True)))
    assert gps.mean() < dead.mean() and gps.mean() < raw.mean()
    assert gps.mean() <= 1.5  # r_l's process noise and white fixes gave 2.4 m on these seeds
    # never far worse than the better of the two information sources it combines
    assert np.all(gps <= np.minimum(dead, raw) + 1.5)


@pytest.mark.xfail(strict=True, reason="the simulated GPS bias decorrelates over the loop (Gauss-Markov, tau "
                   "100 s, 1.5 m): fixes at the end disagree with those at the start by 1.2-5 m, so on some seeds "
                   "neither source closes to 0.5 m; see docs/fusion.md")
def test_gps_loop_closure_goal_half_a_metre_on_every_seed(six_seeds: dict[int, ReplayResult]) -> None:
    assert max(_closure(r, GPS) for r in six_seeds.values()) <= 0.5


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
