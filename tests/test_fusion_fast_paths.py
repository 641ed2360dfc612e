"""The fusion's written-out fast path (the wheel twist) equals the general code it stands for, bit for bit, and the
history in time order equals the bare filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roverd.core.ekf import STATE_SIZE, EkfParams, Gate, StateMember
from roverd.core.ekf2d import Ekf2d
from roverd.core.fusion_history import FusionHistory
from roverd.core.measurement import Measurement, twist_measurement, wheel_twist_measurement
from roverd.messages import WheelOdom
from roverd.nodes.fusion import SharedConversions

S = StateMember
WHEEL_CONFIG = (False,) * 6 + (True, True, False, False, False, True) + (False,) * 3


@pytest.mark.parametrize(("vx", "vyaw", "var_vx", "var_vyaw"), [
    (0.31, -0.12, 4e-4, 1e-3), (0.0, 0.0, 1e-9, 1e-9), (-1.7, 2.5, 0.2, 0.05), (math.nan, 0.1, 1e-4, math.inf)])
def test_wheel_twist_measurement_equals_twist_measurement(vx: float, vyaw: float, var_vx: float,
                                                          var_vyaw: float) -> None:
    cov = np.zeros((6, 6))
    cov.flat[::7] = (var_vx, var_vx, 1e-6, 1e-6, 1e-6, var_vyaw)
    want = twist_measurement(3.25, (vx, 0.0, 0.0), (0.0, 0.0, vyaw), cov, WHEEL_CONFIG, threshold=0.99,
                             gate=Gate.SIGMA, source="wheels")
    got = wheel_twist_measurement(3.25, vx, vyaw, var_vx, var_vyaw, WHEEL_CONFIG, threshold=0.99, gate=Gate.SIGMA,
                                  source="wheels")
    assert got.vector.tobytes() == want.vector.tobytes()  # NaN included: the same bits
    assert got.covariance.tobytes() == want.covariance.tobytes()
    assert (got.t, got.update_mask, got.mahalanobis_threshold, got.gate, got.source) == \
        (want.t, want.update_mask, want.mahalanobis_threshold, want.gate, want.source)


def _odom(t: float) -> WheelOdom:
    return WheelOdom(t=t, x_m=0.0, y_m=0.0, yaw_rad=0.0, vx_mps=0.3, vyaw_rps=0.0, var_vx=1e-4, var_vyaw=1e-4)


def test_a_setup_one_engine_has_is_not_cached_and_a_shared_one_is() -> None:
    cache = SharedConversions()
    alone = cache.key_of(("twist", "wheels", 1))
    shared = cache.key_of(("imu", "phone"))
    assert cache.key_of(("imu", "phone")) == shared  # a second engine with the same setup
    msg = _odom(0.02)
    cache.put(msg, alone, [])
    cache.put(msg, shared, [])
    assert cache.get(msg, alone) is None  # nobody else would read it
    assert cache.get(msg, shared) == []


def _measurement(t: float, values: dict[int, float], var: float) -> Measurement:
    z = np.zeros(STATE_SIZE)
    r = np.zeros((STATE_SIZE, STATE_SIZE))
    mask = [False] * STATE_SIZE
    for k, v in values.items():
        z[k], r[k, k], mask[k] = v, var, True
    return Measurement(t, z, r, tuple(mask))


def test_history_in_time_order_fuses_as_the_bare_filter_and_keeps_its_window() -> None:
    """In time order the history changes nothing of the estimate (bit for bit against the same filter without
    a history) and keeps one state per timestamp over its 0.5 s window; a late measurement then rewinds."""
    rng = np.random.default_rng(3)
    ms = []
    for k in range(400):
        t = 0.02 * k
        ms.append(_measurement(t, {S.VX: 1.0 + rng.normal(0, 0.02), S.VYAW: 0.1 + rng.normal(0, 0.01)}, 4e-4))
        ms.append(_measurement(t, {S.YAW: 0.002 * k + rng.normal(0, 0.01)}, 1e-3))  # same time: one state
        ms.append(_measurement(t + 0.007, {S.AX: rng.normal(0, 0.1)}, 1e-2))
    params = EkfParams(two_d_mode=True)
    fast, bare = FusionHistory(Ekf2d(params), 0.5), Ekf2d(params)
    for m in ms:
        assert fast.process(m) == bare.process(m)
    assert fast.filter.snapshot().state.tobytes() == bare.snapshot().state.tobytes()
    assert fast.filter.snapshot().covariance.tobytes() == bare.snapshot().covariance.tobytes()
    assert fast.rewinds == 0 and fast._measurements[0][0] > fast._states[0][0]  # older ones are inside a state
    assert 45 < len(fast._states) < 56  # the 0.5 s window: one state per timestamp, two timestamps per 20 ms
    # and a late one rewinds: the estimate is then the in-order one of every measurement (late one included)
    late = _measurement(ms[-1].t - 0.1, {S.YAW: 0.8}, 1e-3)
    in_order = Ekf2d(params)
    for m in sorted([*ms, late], key=lambda m: m.t):
        in_order.process(m)
    fast.process(late)
    assert fast.rewinds == 1
    np.testing.assert_allclose(fast.filter.snapshot().state, in_order.snapshot().state, rtol=1e-9, atol=1e-12)
