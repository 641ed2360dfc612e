"""The live fusion's arrival lag: late phone IMU samples are fused in time order, not by rewinding."""

from __future__ import annotations

import math
from typing import Any

import pytest
from scipy.spatial.transform import Rotation

from roverd.bus import Bus
from roverd.config import Config
from roverd.messages import FusedState, ImuSample, WheelOdom
from roverd.nodes.fusion import ArrivalLag, FusionNode, build_engines
from roverd.topics import FUSION_LOCAL, ODOM_WHEEL, PHONE_IMU

V, W = 0.5, 0.2  # m/s, rad/s
WHEEL_LATE_S, IMU_LATE_S = 0.004, 0.060  # the phone's IMU arrives tens of ms after the wheels
SECONDS = 20.0


class StepClock:
    """A clock the test sets: the arrival time of each message, the time of each step."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep(self, dt_s: float) -> None:
        self.t += dt_s


def _odom(t: float) -> WheelOdom:
    return WheelOdom(t=t, x_m=0, y_m=0, yaw_rad=0, vx_mps=V, vyaw_rps=W * 1.1, var_vx=1e-4, var_vyaw=1e-4)


def _imu(t: float) -> ImuSample:
    q = Rotation.from_euler("z", W * t).as_quat()
    return ImuSample(t=t, orientation_xyzw=tuple(q), orientation_cov=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4),
                     angular_velocity_rps=(0.0, 0.0, W), angular_velocity_cov=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4))


def _arrivals(extra_late: dict[int, float] | None = None) -> list[tuple[float, Any, WheelOdom | ImuSample]]:
    """50 Hz wheels and 50 Hz IMU (offset 10 ms), with their arrival times; extra_late: IMU index -> more delay."""
    extra_late = extra_late or {}
    events: list[tuple[float, Any, WheelOdom | ImuSample]] = []
    for k in range(1, int(SECONDS * 50) + 1):
        t = k * 0.02
        events.append((t + WHEEL_LATE_S, ODOM_WHEEL, _odom(t)))
        ti = t + 0.01
        jitter = 0.01 * math.sin(1.7 * k)  # 50-70 ms
        events.append((ti + IMU_LATE_S + jitter + extra_late.get(k, 0.0), PHONE_IMU, _imu(ti)))
    events.sort(key=lambda e: e[0])
    return events


def _run(lagged: bool, extra_late: dict[int, float] | None = None,
         ) -> tuple[FusionNode, list[tuple[float, float, FusedState]], int]:
    """Feed the arrivals to a live node stepped at 30 Hz for SECONDS.

    (node, (step time, lag at that step, published), rewinds after the first 3 s).
    """
    bus = Bus()
    clock = StepClock()
    # the lag is off by default (it delays the speed the estimate shows); here it is what is tested
    node = FusionNode(bus, Config.model_validate({"fusion": {"live_lag_max_s": 0.25}}), clock=clock, lagged=lagged)
    published: list[tuple[float, float, FusedState]] = []
    now = [0.0]
    bus.get(FUSION_LOCAL).listen("test", lambda m: published.append((now[0], node.lag_s, m)))
    events = _arrivals(extra_late)
    i = 0
    rewinds_at_3s = 0
    for j in range(1, int(SECONDS * 30) + 1):
        now[0] = j / 30.0
        while i < len(events) and events[i][0] <= now[0]:
            clock.t = events[i][0]
            bus.get(events[i][1]).publish(events[i][2])
            i += 1
        clock.t = now[0]
        node.step(now[0])
        if j == 90:
            rewinds_at_3s = node.counts()[2]
    return node, published, node.counts()[2] - rewinds_at_3s


def _in_order(now: float, horizon: float) -> FusedState:
    """The local configuration fed every message up to horizon in time order (as a replay), stepped at now."""
    engine = build_engines(Config(), [Config().fusion.local])[Config().fusion.local]
    for _, topic, msg in sorted(_arrivals(), key=lambda e: e[2].t):
        if msg.t <= horizon:
            engine.add(topic.name, msg)
    est = engine.step(now)
    assert est is not None
    return est


def test_the_lag_follows_the_late_sensor_and_makes_rewinds_rare() -> None:
    lagged, published, rewinds = _run(lagged=True)
    unlagged, _, rewinds_unlagged = _run(lagged=False)
    imu_samples = int((SECONDS - 3.0) * 50)
    # the lag is the IMU's p95 latency (50-70 ms), not the wheels' 4 ms, and within the bound
    assert 0.060 <= lagged.lag_s <= 0.071
    assert lagged.lag.quantiles[PHONE_IMU.name] == pytest.approx(lagged.lag_s)
    assert lagged.lag.quantiles[ODOM_WHEEL.name] == pytest.approx(WHEEL_LATE_S, abs=1e-9)
    # without the lag nearly every IMU sample rewinds both configurations; with it, few do (the p95's tail)
    assert rewinds_unlagged > 1.5 * imu_samples
    assert rewinds < 0.15 * rewinds_unlagged
    m, corrections, _, _ = lagged.counts()
    assert corrections < 1.3 * m
    # the estimate stays current: every publication is stamped with its step's time
    assert len(published) > 0.95 * SECONDS * 30
    assert all(est.t == pytest.approx(t, abs=1e-12) for t, _, est in published)


def test_the_lagged_estimate_equals_the_in_order_one() -> None:
    node, published, _ = _run(lagged=True)
    _, published_unlagged, _ = _run(lagged=False)
    end, lag_s, est = published[-1]
    assert lag_s > 0.05
    ref = _in_order(end, end - lag_s)
    assert est.t == ref.t == end
    assert est.x_m == pytest.approx(ref.x_m, abs=1e-6) and est.y_m == pytest.approx(ref.y_m, abs=1e-6)
    assert est.yaw_rad == pytest.approx(ref.yaw_rad, abs=1e-7)
    assert est.vx_mps == pytest.approx(ref.vx_mps, abs=1e-6)
    # while driving, what the lag predicts over its 60 ms is within 5 mm and 1.5 mrad of an estimate that
    # has fused every message that arrived (the unlagged node's)
    unlagged = {t: e for t, _, e in published_unlagged}
    for t, _, lag_est in published:
        if 3.0 <= t <= SECONDS:
            other = unlagged[t]
            assert math.hypot(lag_est.x_m - other.x_m, lag_est.y_m - other.y_m) < 0.005
            assert abs(math.remainder(lag_est.yaw_rad - other.yaw_rad, math.tau)) < 1.5e-3


def test_a_sample_later_than_the_lag_still_fuses_in_time_order() -> None:
    late = {k: 0.4 for k in range(400, 1000, 100)}  # six IMU samples 0.4 s later still: beyond the lag
    node, published, rewinds = _run(lagged=True, extra_late=late)
    assert node.lag_s < 0.1
    assert rewinds >= 2 * len(late)  # each rewinds both configurations
    end, lag_s, est = published[-1]
    ref = _in_order(end, end - lag_s)
    assert est.x_m == pytest.approx(ref.x_m, abs=1e-6) and est.y_m == pytest.approx(ref.y_m, abs=1e-6)
    assert est.yaw_rad == pytest.approx(ref.yaw_rad, abs=1e-7)


def test_arrival_lag_leaves_out_a_topic_later_than_its_bound() -> None:
    lag = ArrivalLag(0.25)
    for k in range(100):
        lag.arrived("phone/imu", 0.05 + 0.0001 * k)
        lag.arrived("phone/gps", 0.8)  # a 1 Hz fix far later than the bound: it rewinds instead
    assert lag.update() == pytest.approx(0.05 + 0.0001 * 95)
    assert lag.quantiles["phone/gps"] == pytest.approx(0.8)
    assert ArrivalLag(0.25).update() == 0.0  # no samples: no lag
