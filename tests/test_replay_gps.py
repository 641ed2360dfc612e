"""`roverd replay`'s GPS outputs on a headless simulator drive: per-sensor counts, the GPX with UTC times, the
plot's fused and rejected fixes, and a map pushed off by a wrong datum that GPS re-seeds."""

from __future__ import annotations

import bisect
import json
import math
import statistics
import subprocess
import sys
import xml.etree.ElementTree as ET
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

from roverd import config as config_mod
from roverd.config import Config
from roverd.replay import ReplayResult, figure, replay
from tests.daemon import ROOT
from tests.helpers.shared_runs import short_drive_recording

GPS = "wheel+imu+gps"
Outputs = tuple[dict[str, Any], Path, Path, str]  # the CLI's JSON document, GPX path, PNG path and table
NS = {"g": "http://www.topografix.com/GPX/1/1"}


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return short_drive_recording(tmp_path_factory)[0]  # made once per session, read-only here


# The counts are checked with the compass taken as true: with the map heading fitted from motion instead, the
# fixes of the first 25 m wait for it, neither fused nor rejected (tests/test_heading_align_sim.py).
TRUSTED_COMPASS = {"fusion.navsat.heading_prior_probability": 1.0}


@pytest.fixture(scope="module")
def outputs(drive: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path, Path, str]:
    out = tmp_path_factory.mktemp("gps")
    (out / "trusted.toml").write_text("[fusion.navsat]\nheading_prior_probability = 1.0\n")
    proc = subprocess.run([sys.executable, "-m", "roverd", "replay", str(drive), "--config", str(out / "trusted.toml"),
                           "--json", str(out / "r.json"), "--gpx", str(out / "r.gpx"), "--plot", str(out / "r.png")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "r.json").read_text()), out / "r.gpx", out / "r.png", proc.stdout


@pytest.fixture(scope="module")
def result(drive: Path) -> ReplayResult:
    return replay(str(drive), _with(TRUSTED_COMPASS), jobs=1)


def test_json_counts_each_sensor_of_each_configuration(outputs: tuple[dict[str, Any], Path, Path, str],
                                                       result: ReplayResult) -> None:
    doc, _, _, _ = outputs
    fusion = doc["fusion"]
    assert set(fusion["wheel"]["sensors"]) == {"odom"}
    assert set(fusion["wheel+imu"]["sensors"]) == {"odom", "imu"}
    assert set(fusion[GPS]["sensors"]) == {"odom", "imu", "gps"}
    for entry in fusion.values():
        for counts in entry["sensors"].values():
            assert set(counts) == {"fused", "rejected"}
    # every configuration sees the same odometry; the drive is clean, so nothing of it is refused
    odom = {n: (e["sensors"]["odom"]["fused"], e["sensors"]["odom"]["rejected"]) for n, e in fusion.items()}
    assert len(set(odom.values())) == 1 and odom["wheel"][0] > 2500 and odom["wheel"][1] == 0
    gps = fusion[GPS]["sensors"]["gps"]
    n_fixes = len(result.fixes)
    # every fix is fused (the datum window's too) or rejected, but those before the first odometry
    assert n_fixes - 2 <= gps["fused"] + gps["rejected"] <= n_fixes
    assert gps["fused"] > 0.9 * n_fixes and fusion[GPS]["gps_reseeds"] == 0
    # the GPS error model it learned: from the fixes it fused after the datum window (the simulator's
    # default receiver: 2 m white, 1.5 m Gauss-Markov)
    model = fusion[GPS]["gps_model"]
    assert 0.5 * gps["fused"] < model["fixes"] <= gps["fused"]
    assert 1.0 < model["white_sigma_m"] < 3.0
    assert "gps_model" not in fusion["wheel+imu"]
    # the forked replay (the CLI's default) counts as one process does
    assert result.to_json()["fusion"][GPS]["sensors"] == fusion[GPS]["sensors"]


def test_the_table_says_how_many_fixes_each_configuration_fused(outputs: Outputs) -> None:
    doc, _, _, table = outputs
    assert "GPS fused/rej" in table
    rows = {line.split()[0]: line for line in table.splitlines() if line.split() and line.split()[0] in doc["fusion"]}
    gps = doc["fusion"][GPS]["sensors"]["gps"]
    assert f"{gps['fused']}/{gps['rejected']}" in rows[GPS].split()
    assert rows["wheel"].split()[7] == "-"  # a configuration without GPS


def _utc(text: str) -> datetime:
    assert text.endswith("Z"), text
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def test_gpx_is_gpx_1_1_with_a_named_track_per_configuration_and_utc_times(
        outputs: tuple[dict[str, Any], Path, Path, str], result: ReplayResult) -> None:
    _, gpx, _, _ = outputs
    root = ET.parse(gpx).getroot()
    assert root.tag == "{http://www.topografix.com/GPX/1/1}gpx" and root.get("version") == "1.1"
    assert root.get("creator")
    # GPX 1.1's sequence: metadata?, wpt*, rte*, trk*, extensions?
    order = [child.tag.split("}")[1] for child in root]
    assert order[0] == "metadata" and set(order[1:]) == {"trk"}
    names = [trk.findtext("g:name", namespaces=NS) for trk in root.findall("g:trk", NS)]
    assert names == ["wheel", "wheel+imu", GPS, "gps fixes"]
    for trk in root.findall("g:trk", NS):
        assert [c.tag.split("}")[1] for c in trk] == ["name", "trkseg"]
        points = trk.findall("g:trkseg/g:trkpt", NS)
        assert len(points) > 10
        times = []
        for p in points:
            assert -90 <= float(p.get("lat", "nan")) <= 90 and -180 <= float(p.get("lon", "nan")) <= 180
            assert [c.tag.split("}")[1] for c in p] == ["time"]  # trkpt: ele?, time?, ... in that order
            times.append(_utc(p.findtext("g:time", namespaces=NS) or ""))
        assert times == sorted(times)
    # the simulator's phone stamps its fixes with UTC from 2017-05-08T16:00:00Z: the fixes' times are theirs
    assert result.utc_source == "gps"
    fix_times = [_utc(p.findtext("g:time", namespaces=NS) or "")
                 for p in root.findall("g:trk[g:name='gps fixes']/g:trkseg/g:trkpt", NS)]
    assert [t.timestamp() for t in fix_times] == pytest.approx([f.utc_s for f in result.fixes], abs=2e-3)
    assert fix_times[0].isoformat().startswith("2017-05-08T16:00:0")


def test_plot_draws_the_fixes_fused_and_rejected_apart(outputs: tuple[dict[str, Any], Path, Path, str],
                                                       result: ReplayResult) -> None:
    _, _, png, _ = outputs
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.pyplot as plt

    fig = figure(result, _with(TRUSTED_COMPASS))
    try:
        lines = {ln.get_gid(): ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid()}
        fixes = result.tracks[GPS].fixes
        fused = [f for f in fixes if f[3]]
        rejected = [f for f in fixes if not f[3]]
        assert len(lines[f"fixes fused {GPS}"].get_xdata()) == len(fused) > 0
        assert lines[f"fixes fused {GPS}"].get_marker() == "."
        if rejected:
            assert len(lines[f"fixes rejected {GPS}"].get_xdata()) == len(rejected)
            assert lines[f"fixes rejected {GPS}"].get_marker() == "x"
        assert not any(g.endswith(" wheel") for g in lines)  # the odom-frame configurations have no fixes
    finally:
        plt.close(fig)


def _with(overrides: dict[str, Any]) -> Config:
    return config_mod.load(None, env={}, overrides=overrides)


def _fix_to_track_m(result: ReplayResult, name: str) -> float:
    """Median distance over the drive's second half between each fix and the map estimate at its time."""
    track, nav = result.tracks[name], result.navsat[name]
    ts = [s.t for s in track.states]
    d = []
    for f in result.fixes[len(result.fixes) // 2:]:
        st = track.states[min(bisect.bisect_left(ts, f.t), len(ts) - 1)]
        x, y, _ = nav.geodetic_to_map(f.lat_deg, f.lon_deg, 0.0)
        d.append(math.hypot(x - st.x_m, y - st.y_m))
    return statistics.median(d)


def test_a_map_pushed_off_by_a_wrong_datum_recovers_to_the_fixes(drive: Path, result: ReplayResult) -> None:
    # the datum 50 m from where the robot starts: the map filter is sure it is 50 m away from every fix
    f0 = result.fixes[0]
    lat = f0.lat_deg + 40.0 / 111_320.0
    lon = f0.lon_deg + 30.0 / (111_320.0 * math.cos(math.radians(f0.lat_deg)))
    stuck = replay(str(drive), _with({"fusion.navsat.datum": [lat, lon, 0.0], "fusion.navsat.reseed_after_s": 0.0}),
                   [GPS], jobs=1)
    fixed = replay(str(drive), _with({"fusion.navsat.datum": [lat, lon, 0.0]}), [GPS], jobs=1)
    assert stuck.tracks[GPS].sensors["gps"][0] == 0  # every fix refused: dead reckoning for ever
    assert _fix_to_track_m(stuck, GPS) > 40.0
    t = fixed.tracks[GPS]
    assert t.reseeds == 1
    fused, rejected = t.sensors["gps"]
    assert rejected <= 15 and fused >= len(fixed.fixes) - rejected - 2  # refused for 10 s, then fused
    assert _fix_to_track_m(fixed, GPS) < 4.0
    _, ex, ey, _ = fixed.errors(GPS)[-1]
    assert math.hypot(ex, ey) < 5.0  # and the truth is where the fixes are
