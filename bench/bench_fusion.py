"""The global estimate against GPS error families: ours, an oracle, raw GPS and placed dead reckoning.

The thesis's loop runs headless (the daemon's own nodes on the simulator's clock) for every GPS error family
(`sim.gps_preset`) x compass offset x seed, each run with its own seed (an independent draw of the GPS error:
`plan`). Per run, all errors are absolute, at the end, in the map frame
(ENU at the datum, so lat/lon against the truth's):

- ours: the default `wheel+imu+gps` (heading fitted from motion, GPS error model learned online);
- oracle: the same estimator told the truth: the family's white sigma, bias sigma and tau
  (`gps_error_model = "fixed"`), the simulated compass's Gauss-Markov disturbance (`oracle_model`) and the
  compass offset (`yaw_offset_rad`, prior probability 1);
- raw GPS: the mean of the last 10 fixes' errors (each fix against the truth at its time);
- dead reckoning: `wheel+imu` placed on the map where ours stood and faced when its heading became known;
- NEES of ours and of the oracle (mean over the run, sampled each second), path length of ours against the
  truth's, and the thesis's loop closure of ours (its end against where it puts the start): an error only
  where the true loop closes, as the thesis loop does (to 0.03-0.13 m); the quick mode's 200 s loop ends
  13 m from its start in the parking lot, so there that column is mostly the truth's own.

`python -m bench fusion` prints one row per family and the goals: ours <= 1.15 x oracle and below raw GPS and
dead reckoning in every family, NEES inside the 95 % band, path length within 5 %.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from roverd import config as config_mod
from roverd.bus import Bus
from roverd.core.gps_model import GpsErrorModel, GpsModelParams
from roverd.messages import FusedState, GpsFix, SimTruth
from roverd.nodes.fusion import FusionEngine, build_engines
from roverd.sim.headless import run_headless
from roverd.sim.scenarios import Scenario, field_loop
from roverd.sim.sensors import GPS_PRESETS, ImuParams
from roverd.topics import FUSION_GLOBAL, FUSION_LOCAL, ODOM_WHEEL, PHONE_GPS, PHONE_IMU, SIM_TRUTH

GPS = "wheel+imu+gps"
DR = "wheel+imu"
FAMILIES = ("white", "bias", "neo-m8n")
OFFSETS_DEG = (0.0, 90.0, 180.0)
RAW_FIXES = 10
# Errors of a GPS-anchored estimate are correlated over about a minute: a 333 s run holds about 5
# independent looks at its NEES (tests/test_fusion_sim.py uses the same count).
NEES_SAMPLES_PER_333_S = 5


@dataclass
class RunResult:
    """One headless run's end errors (m), mean NEES, path lengths (m), closure (m), fixes fused / seen."""

    family: str
    seed: int
    offset_deg: float
    ours_m: float
    oracle_m: float
    raw_m: float
    dead_reckoning_m: float
    nees: float
    path_m: float
    true_path_m: float
    closure_m: float
    duration_s: float
    max_step_m: float = 0.0  # the largest move of ours between two published estimates (30 Hz), after alignment
    oracle_nees: float = math.nan  # the oracle's, over the same seconds: what a consistent estimator reaches


def oracle_config(family: str, seed: int, offset_deg: float,
                  extra: dict[str, Any] | None = None) -> config_mod.Config:
    """The configuration whose global chain knows the family's error model and the compass offset."""
    p = GPS_PRESETS[family]
    return config_mod.load(None, overrides={
        **(extra or {}), "sim.seed": seed, "sim.gps_preset": family, "sim.compass_offset_deg": offset_deg,
        "fusion.navsat.gps_error_model": "fixed", "fusion.navsat.gps_white_sigma_m": p.noise_std_m,
        "fusion.navsat.gps_bias_sigma_m": p.bias_std_m, "fusion.navsat.gps_error_correlation_s": p.bias_tau_s,
        "fusion.navsat.yaw_offset_rad": -math.radians(offset_deg),
        "fusion.navsat.heading_prior_probability": 1.0})


def oracle_model(family: str, cfg: config_mod.Config) -> GpsErrorModel:
    """The oracle's bank of one: the family's GPS error, the configuration's odometry drift and the simulated
    compass's Gauss-Markov disturbance (the benchmark knows the simulator; the estimator under test does not)."""
    p, imu = GPS_PRESETS[family], ImuParams()
    return GpsErrorModel(GpsModelParams(
        white_sigmas_m=(p.noise_std_m,), bias_sigmas_m=(p.bias_std_m,), taus_s=(p.bias_tau_s,),
        odometry_drifts_m2_per_s=(cfg.fusion.navsat.odometry_drift_m2_per_s,),
        heading_sigmas_rad=(imu.heading_bias_std_rad,), heading_taus_s=(imu.heading_bias_tau_s,)))


class _Watch:
    """Listens to the headless bus: truth, fixes, both live chains, and feeds an oracle engine."""

    def __init__(self, oracle: FusionEngine) -> None:
        self.oracle = oracle
        self.truth: list[SimTruth] = []
        self.fixes: list[GpsFix] = []
        self.ours: list[FusedState] = []
        self.local: list[FusedState] = []
        self.oracle_states: list[FusedState] = []

    def __call__(self, bus: Bus) -> None:
        bus.get(SIM_TRUTH).listen("bench", self.truth.append)
        bus.get(ODOM_WHEEL).listen("bench", lambda m: self.oracle.add(ODOM_WHEEL.name, m))
        bus.get(PHONE_IMU).listen("bench", lambda m: self.oracle.add(PHONE_IMU.name, m))
        bus.get(PHONE_GPS).listen("bench", lambda m: self.oracle.add(PHONE_GPS.name, m))
        bus.get(PHONE_GPS).listen("bench-fixes", self.fixes.append)
        bus.get(FUSION_GLOBAL).listen("bench", self.ours.append)
        bus.get(FUSION_LOCAL).listen("bench", self._local)

    def _local(self, est: FusedState) -> None:
        self.local.append(est)
        o = self.oracle.step(est.t)  # the oracle steps when the live chains do
        if o is not None:
            self.oracle_states.append(o)


def _nearest(items: list[Any], t: float) -> Any:
    ts = [i.t for i in items]
    k = int(np.searchsorted(ts, t))
    k = min(max(k, 0), len(items) - 1)
    if k > 0 and abs(items[k - 1].t - t) < abs(items[k].t - t):
        k -= 1
    return items[k]


def one_run(family: str, seed: int, offset_deg: float, scenario: Scenario | None = None,
            extra: dict[str, Any] | None = None) -> RunResult:
    """One headless run of the loop (or `scenario`; `extra` config overrides) and every column's end error."""
    cfg = config_mod.load(None, overrides={**(extra or {}), "sim.seed": seed, "sim.gps_preset": family,
                                           "sim.compass_offset_deg": offset_deg})
    oracle_cfg = oracle_config(family, seed, offset_deg, extra)
    oracle = build_engines(oracle_cfg, [GPS], compiled=True)[GPS]
    oracle.gps_model = oracle_model(family, oracle_cfg)
    watch = _Watch(oracle)
    scenario = scenario or field_loop()
    run_headless(cfg, scenario, watch=watch)
    truth, end = watch.truth, watch.truth[-1]

    def err(states: list[FusedState], at: SimTruth) -> float:
        s = _nearest(states, at.t)
        assert s.lat_deg is not None and s.lon_deg is not None
        return math.hypot(*_enu_m(s.lat_deg, s.lon_deg, at))

    ours_m, oracle_m = err(watch.ours, end), err(watch.oracle_states, end)
    # raw GPS: the mean of the last fixes' errors (each against the truth at its time)
    last = watch.fixes[-RAW_FIXES:]
    e = np.array([_enu_m(f.lat_deg, f.lon_deg, _nearest(truth, f.t)) for f in last])
    raw_m = float(np.hypot(*e.mean(axis=0)))
    # dead reckoning placed where ours stood and faced when its heading became known
    first = next(s for s in watch.ours if s.aligned and s.lat_deg is not None)
    lo = _nearest(watch.local, first.t)
    lo_end = _nearest(watch.local, end.t)
    off = first.heading_offset_rad or 0.0
    c, s_ = math.cos(off), math.sin(off)
    dx, dy = lo_end.x_m - lo.x_m, lo_end.y_m - lo.y_m
    tr_first = _nearest(truth, first.t)
    assert first.lat_deg is not None and first.lon_deg is not None
    ex, ey = _enu_m(first.lat_deg, first.lon_deg, tr_first)  # where ours put the robot then, vs the truth
    de = (c * dx - s_ * dy) - (end.x_m - tr_first.x_m)
    dn = (s_ * dx + c * dy) - (end.y_m - tr_first.y_m)
    dr_m = math.hypot(ex + de, ey + dn)
    # from the moment ours is aligned (it says so; before, its map is dead reckoning in the compass's frame):
    # NEES each second in ENU metres, path length against the truth's over the same time
    nees, path, prev, max_step = [], 0.0, None, 0.0
    next_t = -math.inf
    for st in watch.ours:
        if st.t < first.t or st.lat_deg is None or st.lon_deg is None:
            continue
        if prev is not None:
            step = math.hypot(st.x_m - prev.x_m, st.y_m - prev.y_m)
            path += step
            max_step = max(max_step, step)
        prev = st
        if st.t >= next_t:
            next_t = st.t + 1.0
            v = np.array(_enu_m(st.lat_deg, st.lon_deg, _nearest(truth, st.t)))
            nees.append(float(v @ np.linalg.solve(np.array(st.cov_xy), v)))
    oracle_nees = []
    for st in watch.oracle_states[::30]:  # about each second (the chains step at 30 Hz)
        if st.t >= first.t and st.lat_deg is not None and st.lon_deg is not None:
            v = np.array(_enu_m(st.lat_deg, st.lon_deg, _nearest(truth, st.t)))
            oracle_nees.append(float(v @ np.linalg.solve(np.array(st.cov_xy), v)))
    after = [tr for tr in truth if tr.t >= first.t]
    true_path = sum(math.hypot(b.x_m - a.x_m, b.y_m - a.y_m) for a, b in zip(after, after[1:], strict=False))
    # the thesis's loop closure: where ours ends against where it puts the start (its first aligned position
    # moved back by the truth's travel until then; the true loop closes to centimetres)
    fin = watch.ours[-1]
    assert fin.lat_deg is not None and fin.lon_deg is not None
    end_e, end_n = _enu_m(fin.lat_deg, fin.lon_deg, tr_first)
    start_e, start_n = ex - (tr_first.x_m - truth[0].x_m), ey - (tr_first.y_m - truth[0].y_m)
    closure = math.hypot(end_e - start_e, end_n - start_n)
    return RunResult(family, seed, offset_deg, ours_m, oracle_m, raw_m, dr_m, float(np.mean(nees)), path,
                     true_path, closure, end.t, max_step,
                     float(np.mean(oracle_nees)) if oracle_nees else math.nan)


_M_PER_DEG_LAT = 111_132.0


def _enu_m(lat: float, lon: float, truth: SimTruth) -> tuple[float, float]:
    """(east, north) metres of a lat/lon from the truth's (a local tangent plane: metres apart at most)."""
    assert truth.lat_deg is not None and truth.lon_deg is not None
    k = math.cos(math.radians(truth.lat_deg))
    return (lon - truth.lon_deg) * _M_PER_DEG_LAT * k, (lat - truth.lat_deg) * _M_PER_DEG_LAT


def _star(args: tuple[str, int, float, Scenario | None]) -> RunResult:
    return one_run(*args)


def plan(families: tuple[str, ...], seeds_per_offset: int, offsets: tuple[float, ...]) -> list[tuple[str, int, float]]:
    """(family, seed, offset) of every run: each offset of a family its own seeds (1..n at the first offset,
    n+1..2n at the second, ...), so that every run is an independent draw of the GPS error.

    The seed draws the simulated GPS error, so runs of one seed at three offsets would share one draw of a bias
    that wanders over minutes: 18 runs of 6 seeds are 6 draws, too few for a family's mean end error and NEES
    (a run's mean NEES spreads from 0.4 to 7 in the bias family), and not the independent looks the NEES band
    counts.
    """
    return [(f, k * seeds_per_offset + s, o) for f in families for k, o in enumerate(offsets)
            for s in range(1, seeds_per_offset + 1)]


def run_all(runs: list[tuple[str, int, float]], scenario: Scenario | None = None, jobs: int = 1) -> list[RunResult]:
    """Every (family, seed, offset) run of `plan`, in processes when jobs > 1."""
    todo = [(f, s, o, scenario) for f, s, o in runs]
    if jobs <= 1:
        return [one_run(*a) for a in todo]
    with multiprocessing.get_context("fork").Pool(jobs) as pool:
        return pool.map(_star, todo, chunksize=1)


def summarize(results: list[RunResult]) -> dict[str, dict[str, float]]:
    """Per family: mean absolute end errors, ratios, NEES and its 95 % band, path ratio, closure."""
    from scipy.stats import chi2  # the benchmark only: never imported by the daemon

    out: dict[str, dict[str, float]] = {}
    for fam in dict.fromkeys(r.family for r in results):
        rs = [r for r in results if r.family == fam]
        samples = sum(max(1, round(NEES_SAMPLES_PER_333_S * r.duration_s / 333.0)) for r in rs)
        k = 2 * samples
        row = {
            "ours_m": float(np.mean([r.ours_m for r in rs])),
            "oracle_m": float(np.mean([r.oracle_m for r in rs])),
            "raw_gps_m": float(np.mean([r.raw_m for r in rs])),
            "dead_reckoning_m": float(np.mean([r.dead_reckoning_m for r in rs])),
            "nees": float(np.mean([r.nees for r in rs])),
            "oracle_nees": float(np.mean([r.oracle_nees for r in rs])),
            "nees_lo": float(chi2.ppf(0.025, k) / samples),
            "nees_hi": float(chi2.ppf(0.975, k) / samples),
            "path_ratio_worst": float(max(abs(r.path_m / r.true_path_m - 1.0) for r in rs)),
            "closure_m": float(np.mean([r.closure_m for r in rs])),
            "runs": float(len(rs)),
        }
        row["ours_over_oracle"] = row["ours_m"] / row["oracle_m"]
        out[fam] = row
    return out


def table(summary: dict[str, dict[str, float]]) -> str:
    """The docs/fusion.md table."""
    lines = ["| family | runs | ours (m) | oracle (m) | ours / oracle | raw GPS, last 10 (m) | dead reckoning (m) "
             "| NEES (95 % band) | oracle's NEES | path length, worst run | loop closure (m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam, r in summary.items():
        lines.append(f"| {fam} | {r['runs']:.0f} | {r['ours_m']:.2f} | {r['oracle_m']:.2f} | "
                     f"{r['ours_over_oracle']:.2f} | {r['raw_gps_m']:.2f} | {r['dead_reckoning_m']:.2f} | "
                     f"{r['nees']:.2f} ({r['nees_lo']:.2f}-{r['nees_hi']:.2f}) | {r['oracle_nees']:.2f} | "
                     f"{100 * r['path_ratio_worst']:.1f} % | {r['closure_m']:.2f} |")
    return "\n".join(lines)


def run(quick: bool = False) -> dict[str, float | int | str]:
    """3 families x offsets {0, 90, 180} deg x 6 seeds each on the thesis loop (quick: 2 seeds each, a shorter
    loop); `plan` gives every run its own seed."""
    started = time.perf_counter()
    scenario = field_loop(long_leg_m=30.0, short_leg_m=15.0, duration_s=200.0) if quick else None
    jobs = min(2, os.cpu_count() or 1)
    results = run_all(plan(FAMILIES, 2 if quick else 6, OFFSETS_DEG), scenario, jobs)
    summary = summarize(results)
    print(table(summary))
    out: dict[str, float | int | str] = {}
    for fam, r in summary.items():
        for key in ("ours_m", "oracle_m", "ours_over_oracle", "raw_gps_m", "dead_reckoning_m", "nees", "oracle_nees",
                    "path_ratio_worst", "closure_m"):
            out[f"{fam}_{key}"] = round(r[key], 3)
        out[f"{fam}_goals_met"] = "yes" if (
            r["ours_over_oracle"] <= 1.15 and r["ours_m"] < r["raw_gps_m"] and r["ours_m"] < r["dead_reckoning_m"]
            and r["nees_lo"] < r["nees"] < r["nees_hi"] and r["path_ratio_worst"] <= 0.05) else "no"
    out["runs"] = len(results)
    out["wall_s"] = round(time.perf_counter() - started, 1)
    return out


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key}: {value}")
