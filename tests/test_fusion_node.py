"""The fusion engine and node: synthetic drives with known answers, late data, GPS through navsat."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from roverd.bus import Bus
from roverd.config import Config, load
from roverd.core.navsat import NavSat, NavSatParams
from roverd.messages import FusedState, GpsFix, ImuSample, WheelOdom
from roverd.nodes.fusion import FusionEngine, FusionNode, SharedConversions, build_engines
from roverd.topics import FUSION_GLOBAL, FUSION_LOCAL, FUSION_STATUS, ODOM_WHEEL, PHONE_GPS, PHONE_IMU

V, W = 0.5, 0.2  # m/s, rad/s: a circle of radius 2.5 m


def odom(t: float, v: float = V, w: float = W) -> WheelOdom:
    return WheelOdom(t=t, x_m=0, y_m=0, yaw_rad=0, vx_mps=v, vyaw_rps=w, var_vx=1e-4, var_vyaw=1e-4)


def imu(t: float, yaw: float, w: float = W) -> ImuSample:
    q = Rotation.from_euler("z", yaw).as_quat()
    return ImuSample(t=t, orientation_xyzw=tuple(q), orientation_cov=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4),
                     angular_velocity_rps=(0.0, 0.0, w), angular_velocity_cov=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4))


def circle_truth(t: float) -> tuple[float, float, float]:
    r = V / W
    return r * math.sin(W * t), r * (1 - math.cos(W * t)), W * t


def test_wheel_only_circle_follows_the_kinematics() -> None:
    engine = build_engines(Config(), ["wheel"])["wheel"]
    est = None
    for k in range(1, 1501):  # 30 s at 50 Hz
        t = k * 0.02
        engine.add("odom/wheel", odom(t))
        if k % 2 == 0:
            est = engine.step(t)
    assert est is not None
    x, y, yaw = circle_truth(30.0)
    assert est.x_m == pytest.approx(x, abs=0.05) and est.y_m == pytest.approx(y, abs=0.05)
    assert math.remainder(est.yaw_rad - yaw, 2 * math.pi) == pytest.approx(0.0, abs=0.01)
    assert est.frame == "odom" and est.cov_xy[0][0] > 0


def test_imu_yaw_corrects_a_biased_wheel_turn_rate() -> None:
    engines = build_engines(Config(), ["wheel", "wheel+imu"])
    for k in range(1, 1501):
        t = k * 0.02
        for e in engines.values():
            e.add("odom/wheel", odom(t, w=W * 1.3))  # skid steering over-reports the turn
            if k % 2 == 0:
                e.add("phone/imu", imu(t, W * t))
    wheel, fused = (engines[n].step(30.0) for n in ("wheel", "wheel+imu"))
    assert wheel is not None and fused is not None
    yaw = W * 30.0
    assert abs(math.remainder(wheel.yaw_rad - yaw, 2 * math.pi)) > 1.0
    assert abs(math.remainder(fused.yaw_rad - yaw, 2 * math.pi)) < 0.02


def test_late_imu_equals_in_order_imu() -> None:
    def run(late: bool) -> tuple[float, float, float]:
        e = build_engines(Config(), ["wheel+imu"])["wheel+imu"]
        pending: list[ImuSample] = []
        for k in range(1, 501):
            t = k * 0.02
            e.add("odom/wheel", odom(t, w=W * 1.2))
            sample = imu(t, W * t)
            if late:
                pending.append(sample)
                if len(pending) == 5:  # the phone's samples arrive 0.1 s behind, in bursts
                    for s in pending:
                        e.add("phone/imu", s)
                    pending = []
            else:
                e.add("phone/imu", sample)
            e.step(t)
        est = e.step(10.0)
        assert est is not None
        return est.x_m, est.y_m, est.yaw_rad

    assert run(late=True) == pytest.approx(run(late=False), abs=1e-6)


def test_gps_anchors_the_global_chain_and_gives_lat_lon() -> None:
    # navsat_transform's own semantics (no datum window): the first fix alone anchors the map. With r_l's
    # process noise and independent fixes the filter follows the fixes quickly despite the biased odometry.
    cfg = load(None, env={}, overrides={"fusion.navsat.datum_window_s": 0.0,
                                        "fusion.navsat.gps_error_correlation_s": 0.0,
                                        "fusion.navsat.align_heading": False})
    gps_cfg = cfg.fusion.configs["wheel+imu+gps"]
    cfg.fusion.configs["wheel+imu+gps"] = gps_cfg.model_copy(update={"process_noise_covariance": None})
    engine = build_engines(cfg, ["wheel+imu+gps"])["wheel+imu+gps"]
    ref = NavSat(NavSatParams(use_local_cartesian=True))
    lat0, lon0 = 42.2936, -71.2630
    ref.set_datum(lat0, lon0, 0.0)
    rng = np.random.default_rng(3)
    est = None
    first_noise: tuple[float, float] | None = None
    for k in range(1, 3001):  # 60 s
        t = k * 0.02
        engine.add("odom/wheel", odom(t, v=V * 1.05, w=W * 1.1))  # 5 % scale and 10 % turn errors
        if k % 2 == 0:
            engine.add("phone/imu", imu(t, W * t))
        if k % 50 == 0:
            x, y, _ = circle_truth(t)
            noise = (rng.normal(0, 1.0), rng.normal(0, 1.0))
            first_noise = first_noise or noise
            lat, lon, _ = ref.map_to_geodetic((x + noise[0], y + noise[1], 0.0))
            engine.add("phone/gps", GpsFix(t=t, lat_deg=lat, lon_deg=lon, alt_m=50.0, accuracy_m=1.5,
                                           cov_enu_m2=(1.0, 0, 0, 0, 1.0, 0, 0, 0, 4.0)))
        if k % 2 == 0:
            est = engine.step(t)
    assert est is not None and est.frame == "map" and est.lat_deg is not None and first_noise
    x, y, _ = circle_truth(60.0)
    # navsat puts the robot's pose at the first fix into the map: the whole map is off by that fix's noise.
    assert math.hypot(est.x_m - (x - first_noise[0]), est.y_m - (y - first_noise[1])) < 1.0
    assert engine.accepted > 0


def test_gps_outlier_is_gated() -> None:
    # the heading taken as known (the prior as true), so fixes are fused from the first: this is about the gate
    cfg = load(None, env={}, overrides={"fusion.navsat.heading_prior_probability": 1.0})
    engine: FusionEngine = build_engines(cfg, ["wheel+imu+gps"])["wheel+imu+gps"]
    ref = NavSat(NavSatParams(use_local_cartesian=True))
    ref.set_datum(42.0, -71.0, 0.0)
    for k in range(1, 1001):
        t = k * 0.02
        engine.add("odom/wheel", odom(t, w=0.0))
        engine.add("phone/imu", imu(t, 0.0, w=0.0))
        if k % 50 == 0:
            offset = 80.0 if k == 900 else 0.0  # one fix 80 m off
            lat, lon, _ = ref.map_to_geodetic((V * t + offset, 0.0, 0.0))
            engine.add("phone/gps", GpsFix(t=t, lat_deg=lat, lon_deg=lon, alt_m=0.0, accuracy_m=1.0,
                                           cov_enu_m2=(1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)))
        est = engine.step(t)
    assert est is not None and engine.rejected >= 1
    assert est.x_m - est.x_m == 0 and abs(est.y_m) < 0.5


def test_node_publishes_local_and_global_from_the_bus() -> None:
    bus = Bus()
    node = FusionNode(bus, Config())
    local = bus.get(FUSION_LOCAL).subscribe("t")
    glob = bus.get(FUSION_GLOBAL).subscribe("t")
    for k in range(1, 51):
        t = k * 0.02
        bus.get(ODOM_WHEEL).publish(odom(t))
        bus.get(PHONE_IMU).publish(imu(t, W * t))
    bus.get(PHONE_GPS).publish(GpsFix(t=1.0, lat_deg=42.0, lon_deg=-71.0, alt_m=0.0, accuracy_m=2.0,
                                      cov_enu_m2=(2.0, 0, 0, 0, 2.0, 0, 0, 0, 8.0)))
    node.step(1.0)
    [lo] = local.drain()
    [gl] = glob.drain()
    assert lo.config == "wheel+imu" and lo.frame == "odom" and lo.x_m > 0.3
    assert gl.config == "wheel+imu+gps" and gl.lat_deg == pytest.approx(42.0, abs=1e-4)
    node.close()


def _drive(engines: dict[str, FusionEngine], seconds: float = 20.0) -> dict[str, list[FusedState]]:
    ref = NavSat(NavSatParams(use_local_cartesian=True))
    ref.set_datum(42.0, -71.0, 0.0)
    out: dict[str, list[FusedState]] = {n: [] for n in engines}
    for k in range(1, int(seconds / 0.02) + 1):
        t = k * 0.02
        msgs: list[tuple[str, object]] = [("odom/wheel", odom(t))]
        if k % 2 == 0:
            msgs.append(("phone/imu", imu(t - 0.03, W * (t - 0.03))))  # phone data arrives late: rewinds
        if k % 50 == 0:
            x, y, _ = circle_truth(t)
            lat, lon, _ = ref.map_to_geodetic((x, y, 0.0))
            msgs.append(("phone/gps", GpsFix(t=t, lat_deg=lat, lon_deg=lon, alt_m=0.0, accuracy_m=2.0,
                                             cov_enu_m2=(4.0, 0, 0, 0, 4.0, 0, 0, 0, 9.0))))
        for topic, msg in msgs:
            for e in engines.values():
                if topic in e.sources():
                    e.add(topic, msg)  # type: ignore[arg-type]
        if k % 3 == 0:
            for n, e in engines.items():
                est = e.step(t)
                if est is not None:
                    out[n].append(est)
    for n, e in engines.items():  # everything queued is fused
        est = e.step(seconds + 1.0)
        assert est is not None
        out[n].append(est)
    return out


def test_engines_built_together_share_conversions_and_give_what_engines_apart_give() -> None:
    cfg = Config()
    together = build_engines(cfg)
    apart = {n: build_engines(cfg, [n])[n] for n in cfg.fusion.configs}
    made = 0
    original = SharedConversions.put

    def counting_put(self: SharedConversions, msg: object, key: int, ms: list) -> None:  # type: ignore[type-arg]
        nonlocal made
        made += 1
        original(self, msg, key, ms)  # type: ignore[arg-type]

    SharedConversions.put = counting_put  # type: ignore[method-assign]
    try:
        a = _drive(together)
        shared_made = made
        made = 0
        b = _drive(apart)
    finally:
        SharedConversions.put = original  # type: ignore[method-assign]
    assert a == b  # every estimate of every configuration, bit for bit
    assert all(len(v) > 150 for v in a.values())
    # 1000 wheel twists and 500 IMU samples: built once for all three engines, not once per engine
    assert shared_made == 1500 and made == 1000 * 3 + 500 * 2


def test_shared_conversions_are_bounded_and_keyed_by_the_message_object() -> None:
    cache = SharedConversions(size=2)  # keeps the last 2 to 4 entries
    msgs = [odom(k * 0.02) for k in range(7)]
    k, other = cache.key_of(("twist", 1)), cache.key_of(("imu", 2))
    assert k != other and cache.key_of(("twist", 1)) == k
    for m in msgs:
        cache.put(m, k, [])
    assert all(cache.get(m, k) is None for m in msgs[:3])  # the oldest went first
    assert all(cache.get(m, k) == [] for m in msgs[4:]) and cache.get(msgs[6], other) is None
    assert cache.get(odom(4 * 0.02), k) is None  # an equal message is not the same message


def _straight_with_fixes(engine: FusionEngine, ref: NavSat, seconds: float, every: int = 20,
                         outlier_at: int | None = None) -> list[FusedState]:
    """A straight drive east at V with fixes (2.5 Hz by default) where ref puts the truth; the estimates."""
    out = []
    for k in range(1, int(seconds * 50) + 1):
        t = k * 0.02
        engine.add("odom/wheel", odom(t, w=0.0))
        engine.add("phone/imu", imu(t, 0.0, w=0.0))
        if k % every == 0:
            offset = 80.0 if k == outlier_at else 0.0
            lat, lon, _ = ref.map_to_geodetic((V * t + offset, 0.0, 0.0))
            engine.add("phone/gps", GpsFix(t=t, lat_deg=lat, lon_deg=lon, alt_m=0.0, accuracy_m=1.0,
                                           cov_enu_m2=(1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)))
        est = engine.step(t)
        if est is not None:
            out.append(est)
    return out


def test_each_sensor_counts_what_it_fused_and_what_was_rejected() -> None:
    # the compass taken as true: a 20 m drive is too short to fit the heading, whose fixes would wait for it
    cfg = load(None, env={}, overrides={"fusion.navsat.heading_prior_probability": 1.0})
    engine = build_engines(cfg, ["wheel+imu+gps"])["wheel+imu+gps"]
    ref = NavSat(NavSatParams(use_local_cartesian=True))
    ref.set_datum(42.0, -71.0, 0.0)
    _straight_with_fixes(engine, ref, 20.0, every=50, outlier_at=900)
    counts = {n: (f, r) for n, f, r, _ in engine.status_rows()}
    assert counts["odom"] == (1000, 0) and counts["imu"] == (1000, 0)
    fused, rejected = counts["gps"]
    assert rejected == 1 and fused + rejected == 20  # every fix: in the datum window, fused, or the outlier
    assert [row[3] for row in engine.status_rows()] == [0.0, 0.0, 0.0]  # no streak: fused since


def _wrong_datum(reseed_after_s: float) -> tuple[FusionEngine, NavSat]:
    """The map filter with a configured datum 40 m north and 30 m east of where the robot starts."""
    ref = NavSat(NavSatParams(use_local_cartesian=True))
    ref.set_datum(42.0, -71.0, 0.0)
    lat, lon, _ = ref.map_to_geodetic((30.0, 40.0, 0.0))
    cfg = load(None, env={}, overrides={"fusion.navsat.datum": [lat, lon, 0.0],
                                        "fusion.navsat.reseed_after_s": reseed_after_s})
    return build_engines(cfg, ["wheel+imu+gps"])["wheel+imu+gps"], ref


def test_a_wrong_map_position_is_refused_by_every_fix_and_warned_about_once(caplog: pytest.LogCaptureFixture) -> None:
    engine, ref = _wrong_datum(reseed_after_s=0.0)
    with caplog.at_level("INFO", logger="roverd.nodes.fusion"):
        states = _straight_with_fixes(engine, ref, 30.0)
    [fused, rejected] = [(f, r) for n, f, r, _ in engine.status_rows() if n == "gps"][0]
    assert fused == 0 and rejected == 75
    warnings = [r.getMessage() for r in caplog.records if "event=fusion_rejecting " in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].endswith("gps: 27 fixes rejected in a row")
    assert engine.rejections.warnings() == ("gps: 75 fixes rejected in a row",)
    assert math.hypot(states[-1].x_m - (V * 30.0 - 30.0), states[-1].y_m + 40.0) > 45.0  # dead reckoning, 50 m off
    assert states[-1].cov_xy[0][0] < 1.0  # and sure of itself


def test_gps_refused_for_long_re_seeds_the_map_position_from_the_fixes(caplog: pytest.LogCaptureFixture) -> None:
    engine, ref = _wrong_datum(reseed_after_s=10.0)
    with caplog.at_level("INFO", logger="roverd.nodes.fusion"):
        states = _straight_with_fixes(engine, ref, 30.0)
    assert engine.reseeds == 1
    assert any("event=gps_reseed" in r.getMessage() for r in caplog.records)
    # where the fixes put the robot in this (wrong) map: 30 m west and 40 m south of the truth
    final = states[-1]
    assert math.hypot(final.x_m - (V * 30.0 - 30.0), final.y_m + 40.0) < 1.0
    [(fused, rejected, streak_s)] = [(f, r, s) for n, f, r, s in engine.status_rows() if n == "gps"]
    assert rejected <= 26 and fused >= 75 - rejected - 1 and streak_s == 0.0
    assert engine.rejections.warnings() == ()


def test_scattered_outliers_never_re_seed() -> None:
    # one fix in four 80 m off for 30 s: long streaks never form, and the outliers disagree with each other
    engine = build_engines(Config(), ["wheel+imu+gps"])["wheel+imu+gps"]
    ref = NavSat(NavSatParams(use_local_cartesian=True))
    ref.set_datum(42.0, -71.0, 0.0)
    rng = np.random.default_rng(1)
    for k in range(1, 1501):
        t = k * 0.02
        engine.add("odom/wheel", odom(t, w=0.0))
        engine.add("phone/imu", imu(t, 0.0, w=0.0))
        if k % 20 == 0:
            off = rng.normal(0.0, 50.0, 2) if k % 80 == 0 else rng.normal(0.0, 1.0, 2)
            lat, lon, _ = ref.map_to_geodetic((V * t + off[0], off[1], 0.0))
            engine.add("phone/gps", GpsFix(t=t, lat_deg=lat, lon_deg=lon, alt_m=0.0, accuracy_m=1.0,
                                           cov_enu_m2=(1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)))
        engine.step(t)
    assert engine.reseeds == 0 and engine.rejections.warnings() == ()


def test_node_publishes_the_counts_on_fusion_status() -> None:
    bus = Bus()
    node = FusionNode(bus, Config())
    status = bus.get(FUSION_STATUS).subscribe("t", policy="all")
    for k in range(1, 151):
        t = k * 0.02
        bus.get(ODOM_WHEEL).publish(odom(t))
        bus.get(PHONE_IMU).publish(imu(t, W * t))
        node.step(t)
    msgs = status.drain()
    assert 2 <= len(msgs) <= 4  # about once a second, not at every step
    last = msgs[-1]
    rows = {(c, s): (f, r) for c, s, f, r in zip(last.configs, last.sensors, last.fused, last.rejected, strict=True)}
    assert set(rows) == {("wheel+imu", "odom"), ("wheel+imu", "imu"), ("wheel+imu+gps", "odom"),
                         ("wheel+imu+gps", "imu"), ("wheel+imu+gps", "gps")}
    assert rows[("wheel+imu", "odom")][0] > 90 and rows[("wheel+imu+gps", "gps")] == (0, 0)
    assert last.warnings == () and last.reseeds == 0
    node.close()


def test_a_datum_fix_without_altitude_never_makes_the_map_height_zero_metres_above_the_ellipsoid() -> None:
    # A phone without an altitude at first (it sends 0.0; decoded NaN), then 563.4 m: the datum takes its
    # altitude from that first measured one, so the map z stays at the robot's height.
    cfg = load(None, env={}, overrides={"fusion.navsat.datum_window_s": 0.0, "fusion.navsat.zero_altitude": False,
                                        "fusion.navsat.align_heading": False})
    base = cfg.fusion.configs["wheel+imu+gps"]
    gps = base.sensors["gps"].model_copy(update={"config": [True, True, True] + [False] * 12})
    cfg.fusion.configs["wheel+imu+gps"] = base.model_copy(
        update={"two_d_mode": False, "sensors": {**base.sensors, "gps": gps}})
    engine = build_engines(cfg, ["wheel+imu+gps"])["wheel+imu+gps"]
    ref = NavSat(NavSatParams(use_local_cartesian=True))
    lat0, lon0 = 42.2936, -71.2630
    ref.set_datum(lat0, lon0, 0.0)
    est = None
    zs = []
    for k in range(1, 1501):  # 30 s on a circle
        t = k * 0.02
        engine.add("odom/wheel", odom(t))
        if k % 2 == 0:
            engine.add("phone/imu", imu(t, W * t))
        if k % 50 == 0:
            x, y, _ = circle_truth(t)
            lat, lon, _ = ref.map_to_geodetic((x, y, 0.0))
            alt = math.nan if k <= 250 else 563.4  # the first 5 s without an altitude
            engine.add("phone/gps", GpsFix(t=t, lat_deg=lat, lon_deg=lon, alt_m=alt, accuracy_m=1.5,
                                           cov_enu_m2=(1.0, 0, 0, 0, 1.0, 0, 0, 0, 4.0)))
        if k % 2 == 0:
            est = engine.step(t)
            zs.append(est.z_m if est is not None else 0.0)
    assert est is not None and est.frame == "map"
    # every fix fused (with the datum at 0 m each measured altitude is 563 m off and all 25 are refused),
    # and the height stays the robot's
    assert engine.rejected == 0
    assert max(abs(z) for z in zs) < 0.5, max(abs(z) for z in zs)


def test_a_phone_without_a_gyroscope_gives_fusion_no_yaw_rate_only_its_heading() -> None:
    # The link's samples from a phone without a gyroscope carry a heading and no angular velocity: fusion
    # then takes its yaw rate from the wheels (and the heading), never a zero the phone did not measure.
    def heading_only(t: float, yaw: float) -> ImuSample:
        q = Rotation.from_euler("z", yaw).as_quat()
        return ImuSample(t=t, orientation_xyzw=tuple(q), orientation_cov=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4))

    def zero_rate(t: float, yaw: float) -> ImuSample:  # what "no gyroscope" taken as 0 rad/s would give
        return imu(t, yaw, w=0.0)

    out = {}
    for name, make in (("heading_only", heading_only), ("zero_rate", zero_rate)):
        engine = build_engines(Config(), ["wheel+imu"])["wheel+imu"]
        for k in range(1, 1501):
            t = k * 0.02
            engine.add("odom/wheel", odom(t))
            if k % 2 == 0:
                engine.add("phone/imu", make(t, W * t))
        out[name] = engine.step(30.0)
    good, bad = out["heading_only"], out["zero_rate"]
    assert good is not None and bad is not None
    assert good.vyaw_rps == pytest.approx(W, abs=0.01)  # the wheels' (true) turn rate
    assert abs(math.remainder(good.yaw_rad - W * 30.0, math.tau)) < 0.02
    assert abs(bad.vyaw_rps - W) > 0.05  # a fused zero rate drags it down
