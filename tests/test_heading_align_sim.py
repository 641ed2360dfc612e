"""Heading alignment on the simulator: a compass 124 degrees off and drifting 1 degree a minute, GPS at 2.5 Hz.

The GPS is the "neo-m8n" family (sim.gps_preset: the stationary u-blox log's errors, 0.02 m white and 2.2 m
wandering with tau 60 s), a receiver like the SBAS one of the real robot's recording with a compass 120
degrees off. The default chain aligns the map from motion within the first 30 m, then fuses >= 90 % of the
fixes; the map track stays within 2 m of the fixes by median and closer to the truth than the fixes are.
(Under the phone-like "bias" family the fixes are 2.6-3.8 m from the truth by median, so no track can be
within 2 m of them; bench/bench_fusion.py covers every family at compass offsets of 0, 90 and 180 degrees.)
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path

import numpy as np
import pytest

from roverd import config as config_mod
from roverd import params
from roverd.core.odometry import WheelOdometry
from roverd.core.yaw_align import wrap
from roverd.messages import EncoderTicks, FusedState, GpsFix, SimTruth
from roverd.nodes.fusion import build_engines
from roverd.nodes.odometry import to_message
from roverd.record.reader import read_log
from roverd.replay import RAW_TOPICS, nearest_truth
from roverd.sim.headless import run_headless
from roverd.sim.scenarios import field_loop

GPS = "wheel+imu+gps"
OFFSET_DEG, DRIFT_DEG_PER_MIN = 124.0, 1.0


class Drive:
    """One replay of the recording through the default map-frame chain, keeping what the test reads.

    The filters are the compiled ones, as `roverd replay`'s (tests/test_ekf_jit.py and tests/test_planar_jit.py
    hold them equal to the numpy paths).
    """

    def __init__(self, path: Path, cfg: config_mod.Config) -> None:
        engine = build_engines(cfg, [GPS], compiled=True)[GPS]
        odometry = WheelOdometry(params.odometry(cfg))
        self.states: list[FusedState] = []
        self.fixes: list[GpsFix] = []
        self.truth: list[SimTruth] = []
        self.after = self.rejected_after = 0
        period, tick = 1.0 / engine.cfg.frequency_hz, None
        for topic, msg in read_log(str(path), RAW_TOPICS):
            tick = msg.t if tick is None else tick
            while tick < msg.t:
                est = engine.step(tick)
                if est is not None:
                    self.states.append(est)
                tick += period
            if isinstance(msg, EncoderTicks):
                engine.add("odom/wheel", to_message(odometry.update(msg.t, msg.left_ticks, msg.right_ticks)))
            elif isinstance(msg, SimTruth):
                self.truth.append(msg)
            elif topic in ("phone/imu", "phone/gps"):
                if isinstance(msg, GpsFix):
                    self.fixes.append(msg)
                    if engine.aligned:
                        self.after += 1
                before = engine.rejected
                engine.add(topic, msg)
                if isinstance(msg, GpsFix) and engine.aligned:
                    est = engine.step(msg.t)  # fuse it now, so its rejection (if any) is counted here
                    self.rejected_after += engine.rejected - before
        assert engine.navsat is not None
        self.navsat = engine.navsat


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Drive:
    cfg = config_mod.load(None, overrides={
        "sim.compass_offset_deg": OFFSET_DEG, "sim.compass_drift_deg_per_min": DRIFT_DEG_PER_MIN,
        "sim.gps_rate_hz": 2.5, "sim.gps_preset": "neo-m8n"})
    path = tmp_path_factory.mktemp("align") / "loop.mcap"
    # a shorter loop than the thesis's: 200 s, 2 x (30 m + 15 m)
    run_headless(cfg, field_loop(long_leg_m=30.0, short_leg_m=15.0, duration_s=200.0), record=path)
    return Drive(path, cfg)


def _travelled(truth: list[SimTruth], until_t: float) -> float:
    d = 0.0
    for a, b in zip(truth, truth[1:], strict=False):
        if b.t > until_t:
            break
        d += math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
    return d


def test_aligned_within_30_m_with_the_offset_and_its_drift(drive: Drive) -> None:
    aligned = [s for s in drive.states if s.aligned]
    assert aligned and not drive.states[0].aligned
    assert _travelled(drive.truth, aligned[0].t) <= 30.0
    # the IMU reads true + offset + drift: the map adds minus that; the drift is followed within a few degrees
    last = drive.states[-1]
    assert last.heading_offset_rad is not None
    true_offset = -math.radians(OFFSET_DEG + DRIFT_DEG_PER_MIN * (last.t - drive.states[0].t) / 60.0)
    # (the simulated compass also has a 2-degree Gauss-Markov disturbance, which the fit partly follows)
    assert abs(math.degrees(wrap(last.heading_offset_rad - true_offset))) < 8.0
    # unaligned, the published map said so; no fix was fused through the wrong rotation
    assert all(s.heading_offset_rad == 0.0 for s in drive.states if not s.aligned)


def test_after_alignment_the_fixes_are_fused_and_the_map_follows_them(drive: Drive) -> None:
    assert drive.after > 200
    assert (drive.after - drive.rejected_after) / drive.after >= 0.90
    t_aligned = next(s.t for s in drive.states if s.aligned)
    ts = [s.t for s in drive.states]
    to_fix, to_truth, truth_to_fix = [], [], []
    for f in drive.fixes:
        if f.t < t_aligned:
            continue
        s = drive.states[min(bisect.bisect_left(ts, f.t), len(ts) - 1)]
        tr = nearest_truth(drive.truth, f.t)
        assert tr.lat_deg is not None and tr.lon_deg is not None
        fx, fy, _ = drive.navsat.geodetic_to_map(f.lat_deg, f.lon_deg, 0.0)
        tx, ty, _ = drive.navsat.geodetic_to_map(tr.lat_deg, tr.lon_deg, 0.0)
        to_fix.append(math.hypot(s.x_m - fx, s.y_m - fy))
        to_truth.append(math.hypot(s.x_m - tx, s.y_m - ty))
        truth_to_fix.append(math.hypot(tx - fx, ty - fy))
    print(f"\nmedian distance map-fixes {np.median(to_fix):.2f} m, map-truth {np.median(to_truth):.2f} m, "
          f"truth-fixes {np.median(truth_to_fix):.2f} m; fused {drive.after - drive.rejected_after}/{drive.after}")
    assert np.median(to_truth) < np.median(truth_to_fix)
    assert np.median(to_fix) <= 2.0
