"""The GPS error families (sim.gps_preset) headless on a shorter loop: the global estimate against an oracle, raw
GPS and dead reckoning, all absolute end errors (bench/bench_fusion.py at a smaller size).

A file of its own beside tests/test_fusion_sim.py (the thesis loop's Table 6.1): the two are the suite's longest,
and pytest-xdist hands out whole files, so apart they can run on both workers at once.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from bench.bench_fusion import FAMILIES, OFFSETS_DEG, RunResult, one_run, summarize
from bench.bench_fusion import table as family_table
from roverd.sim.scenarios import field_loop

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
