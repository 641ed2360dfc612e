"""The thesis's Table 6.1 on the simulator: the 5.5-minute field loop through the three fusion configurations.

One headless run of the loop (default simulator noise, seed 1), the README's recording line, is recorded once per
session (tests/helpers/shared_runs.py) and replayed; the assertions are the issue's goals: loop-closure errors
and the global filter's covariance matching its error. Then the GPS error families (sim.gps_preset) on a short
loop: the global estimate against an oracle, raw GPS and dead reckoning, all absolute end errors
(bench/bench_fusion.py).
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
from roverd.messages import FusedState, SimTruth
from roverd.record.reader import read_log
from roverd.replay import ReplayResult, replay, table
from roverd.sim.headless import run_headless
from roverd.sim.phone import PhoneTiming
from roverd.sim.scenarios import field_loop
from roverd.topics import FUSION_LOCAL, SIM_TRUTH
from tests.helpers.shared_runs import field_loop_recording

GPS = "wheel+imu+gps"
# Errors of a GPS-anchored estimate are correlated over about a minute, so a 333 s run holds about 5
# independent looks at its NEES: the band for the run's mean NEES is that of 5 samples of 2 dof.
INDEPENDENT_SAMPLES = 5


def nees_band(dof: int, samples: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band for the mean of `samples` NEES values of `dof` degrees of freedom."""
    k = dof * samples
    return chi2.ppf((1 - p) / 2, k) / samples, chi2.ppf((1 + p) / 2, k) / samples


Loop = tuple[Path, ReplayResult, list[SimTruth]]


@pytest.fixture(scope="module")
def loop(tmp_path_factory: pytest.TempPathFactory) -> Loop:
    # the README's `roverd sim --scenario field_loop --record loop.mcap`, recorded once per session
    path, done = field_loop_recording(tmp_path_factory)
    assert done.returncode == 0, done.stderr
    result = replay(str(path), config_mod.Config())
    print("\n" + table(result))
    truth = [msg for topic, msg in read_log(path) if topic == SIM_TRUTH.name]
    return path, result, truth


def _closure(result: ReplayResult, name: str) -> float:
    lx, ly = result.tracks[name].loop_closure_xy()
    return math.hypot(lx, ly)


def test_truth_closes_and_the_table_has_three_rows(loop: Loop) -> None:
    _, result, truth = loop
    assert result.duration_s == pytest.approx(333.0, abs=0.5)
    assert truth[-1].t - truth[0].t == pytest.approx(333.0, abs=0.5)
    assert math.hypot(truth[-1].x_m - truth[0].x_m, truth[-1].y_m - truth[0].y_m) < 0.5
    assert list(result.tracks) == ["wheel", "wheel+imu", GPS]
    for track in result.tracks.values():
        assert 110.0 < track.path_length_m() < 160.0  # the 123 m loop, GPS jitter included


def test_wheel_only_drifts_and_the_imu_fixes_most_of_it(loop: Loop) -> None:
    _, result, _ = loop
    wheel, imu = _closure(result, "wheel"), _closure(result, "wheel+imu")
    assert wheel > 5.0  # skid-steer turns: the thesis's 97.6 m row
    assert imu <= 3.0  # the goal (thesis: 17.5 m)
    assert imu < wheel / 3


def test_gps_configuration_is_consistent(loop: Loop) -> None:
    _, result, _ = loop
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
    loop: Loop,
) -> None:
    path, _, _ = loop
    rl = config_mod.load(None, overrides={"fusion.navsat.gps_error_model": "fixed",
                                          "fusion.navsat.gps_error_correlation_s": 0.0,
                                          "fusion.navsat.uncertain_datum": False})
    result = replay(str(path), rl, [GPS])
    nees = np.array([e[3] for e in result.errors(GPS, every_s=1.0)])
    assert float(nees.mean()) > nees_band(2, INDEPENDENT_SAMPLES)[1]


# The GPS error families headless on a shorter loop (200 s), one seed each and the compass 0, 90 and 180
# degrees off in turn: bench/bench_fusion.py at a smaller size (`python -m bench fusion` runs 3 families x 6
# seeds x 3 offsets on the thesis loop and holds each family to the goals; its table is in docs/fusion.md).
# Three runs are too few to hold each family to its own goals (one run's end error is one draw of a bias that
# wanders over minutes), so the goals are held over the three together, and per run what one run does show.
SHORT_LOOP = {"long_leg_m": 30.0, "short_leg_m": 15.0, "duration_s": 200.0}


@pytest.fixture(scope="module")
def families() -> list[RunResult]:
    return [one_run(fam, k + 1, OFFSETS_DEG[k], field_loop(**SHORT_LOOP)) for k, fam in enumerate(FAMILIES)]


def test_gps_fusion_beats_raw_gps_and_dead_reckoning_and_nears_the_oracle(families: list[RunResult]) -> None:
    print("\n" + family_table(summarize(families)))
    print("largest steps of the map track (m):", [round(r.max_step_m, 3) for r in families])
    ours = np.mean([r.ours_m for r in families])
    assert ours <= 1.15 * np.mean([r.oracle_m for r in families])
    assert ours < np.mean([r.raw_m for r in families])
    assert ours < np.mean([r.dead_reckoning_m for r in families])


def test_gps_fusion_is_consistent_and_its_track_is_smooth(families: list[RunResult]) -> None:
    # the mean NEES of the three runs against the band of their independent looks (5 per 333 s)
    samples = sum(max(1, round(5 * r.duration_s / 333.0)) for r in families)
    nees = float(np.mean([r.nees for r in families]))
    assert chi2.ppf(0.025, 2 * samples) / samples < nees < chi2.ppf(0.975, 2 * samples) / samples
    # No jagged jumps: at 30 Hz the rover moves under 3 cm per estimate, and each fix's correction is taken in
    # over gps_smoothing_s (at once, each was a step of ~0.1 m, up to 0.45 m). The path of the map track is the truth's
    # within 5 % over the thesis loop (the bench); over this shorter loop the first minute after alignment,
    # while the GPS model still learns, is a larger share (measured 3.8-10.2 %).
    for r in families:
        assert r.max_step_m <= 0.15, r
    assert sum(r.path_m for r in families) <= 1.10 * sum(r.true_path_m for r in families)


def _local_closure(states: list[FusedState]) -> float:
    """How far the live local estimate (fusion/local) ended from where it started, m."""
    return math.hypot(states[-1].x_m - states[0].x_m, states[-1].y_m - states[0].y_m)


@pytest.mark.slow
def test_the_apps_default_5_hz_with_per_sensor_offsets_closes_the_loop_as_50_hz_does(
    loop: Loop,
) -> None:
    # The same loop with the phone at SensorServer's default 5 Hz, its gyroscope and rotation vector 150 and
    # 140 ms after the accelerometer: pairing by each sensor's own time keeps dead reckoning as good. Both sides
    # are the daemon's own wheel+imu estimate as it published it live (fusion/local); the 50 Hz one is the
    # recorded loop's.
    path, _, _ = loop
    at_50_hz = [msg for topic, msg in read_log(path) if topic == FUSION_LOCAL.name]
    timing = PhoneTiming(rate_hz=5.0, offsets_s=(("accelerometer", 0.0), ("gyroscope", 0.150),
                                                 ("rotation_vector", 0.140), ("magnetic_field", 0.075)))
    at_5_hz: list[FusedState] = []
    run_headless(config_mod.Config(), field_loop(), phone_timing=timing,
                 watch=lambda bus: bus.get(FUSION_LOCAL).listen("test", at_5_hz.append))
    assert config_mod.Config().fusion.local == "wheel+imu"
    assert len(at_5_hz) == pytest.approx(len(at_50_hz), rel=0.01)  # 30 Hz either way
    assert _local_closure(at_5_hz) == pytest.approx(_local_closure(at_50_hz), rel=0.10)
