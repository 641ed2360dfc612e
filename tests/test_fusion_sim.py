"""The thesis's Table 6.1 on the simulator: the 5.5-minute field loop through the three fusion configurations.

One headless run of the loop (default simulator noise, seed 1), the README's recording line, is recorded once per
session (tests/helpers/shared_runs.py) and replayed; the assertions are the issue's goals: loop-closure errors
and the global filter's covariance matching its error. The GPS error families (sim.gps_preset) on a short loop
are tests/test_gps_families_sim.py.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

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
    # In this process: the forked split (replay.jobs) gives the same result (tests/test_record_replay.py), and
    # here its workers would only take the core the other pytest worker runs on.
    result = replay(str(path), config_mod.Config(), jobs=1)
    print("\n" + table(result))
    truth = [msg for _, msg in read_log(path, [SIM_TRUTH.name])]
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
    at_50_hz = [msg for _, msg in read_log(path, [FUSION_LOCAL.name])]
    timing = PhoneTiming(rate_hz=5.0, offsets_s=(("accelerometer", 0.0), ("gyroscope", 0.150),
                                                 ("rotation_vector", 0.140), ("magnetic_field", 0.075)))
    at_5_hz: list[FusedState] = []
    run_headless(config_mod.Config(), field_loop(), phone_timing=timing,
                 watch=lambda bus: bus.get(FUSION_LOCAL).listen("test", at_5_hz.append))
    assert config_mod.Config().fusion.local == "wheel+imu"
    assert len(at_5_hz) == pytest.approx(len(at_50_hz), rel=0.01)  # 30 Hz either way
    assert _local_closure(at_5_hz) == pytest.approx(_local_closure(at_50_hz), rel=0.10)
