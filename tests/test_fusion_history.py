"""Late measurements replayed from saved states give the in-order estimate (smooth_lagged_data)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core.ekf import STATE_SIZE, Ekf, EkfParams, StateMember
from roverd.core.ekf2d import Ekf2d
from roverd.core.fusion_history import FusionHistory
from roverd.core.measurement import Measurement

S = StateMember


def _m(t: float, values: dict[StateMember, float], var: float, threshold: float = math.inf) -> Measurement:
    z = np.zeros(STATE_SIZE)
    r = np.zeros((STATE_SIZE, STATE_SIZE))
    mask = [False] * STATE_SIZE
    for k, v in values.items():
        z[k] = v
        r[k, k] = var
        mask[k] = True
    return Measurement(t, z, r, tuple(mask), threshold)


def _drive(rng: np.random.Generator, seconds: float) -> list[Measurement]:
    """Wheel twist at 50 Hz and a phone IMU (yaw, yaw rate, ax) at 50 Hz, offset by 7 ms, in time order."""
    out: list[Measurement] = []
    for k in range(int(seconds * 50)):
        t = 0.02 * k
        vx, w = 1.0 + 0.3 * math.sin(t), 0.2 * math.cos(0.5 * t)
        out.append(_m(t, {S.VX: vx + rng.normal(0, 0.02), S.VYAW: w + rng.normal(0, 0.01)}, 4e-4))
        yaw = 0.4 * math.sin(0.5 * t)
        out.append(_m(t + 0.007, {S.YAW: yaw + rng.normal(0, 0.01), S.VYAW: w, S.AX: 0.3 * math.cos(t)}, 1e-3,
                      threshold=0.999))
    return out


def _arrival(ms: list[Measurement], lag_s: float) -> list[Measurement]:
    # the IMU's measurements arrive lag_s after their stamp, the wheels' at once
    def arrives(m: Measurement) -> float:
        return m.t + (lag_s if m.update_mask[S.YAW] else 0.0)

    return sorted(ms, key=arrives)


@pytest.mark.parametrize("kind", [Ekf, Ekf2d])
@pytest.mark.parametrize("lag_s", [0.05, 0.3])
def test_out_of_order_equals_in_order_when_history_covers_it(kind: type[Ekf] | type[Ekf2d], lag_s: float) -> None:
    params = EkfParams(two_d_mode=True)
    ms = _drive(np.random.default_rng(7), 20.0)
    reference = kind(params)
    expected = {id(m): reference.process(m) for m in ms}
    late = kind(params)
    hist = FusionHistory(late, history_length_s=1.0)
    accepted = {id(m): hist.process(m) for m in _arrival(ms, lag_s)}
    assert hist.rewinds > 100 and hist.uncovered == 0
    # the verdict returned for a late measurement is the one it gets in order (some early IMU ones are gated)
    assert accepted == expected
    np.testing.assert_allclose(late.state, reference.state, atol=1e-6)
    np.testing.assert_allclose(late.covariance, reference.covariance, atol=1e-6)
    assert late.last_time == reference.last_time


def test_without_enough_history_late_data_is_fused_without_rewinding() -> None:
    params = EkfParams(two_d_mode=True)
    ms = _drive(np.random.default_rng(3), 10.0)
    reference = Ekf(params)
    for m in ms:
        reference.process(m)
    late = Ekf(params)
    hist = FusionHistory(late, history_length_s=0.1)  # shorter than the 0.3 s lag
    for m in _arrival(ms, 0.3):
        hist.process(m)
    assert hist.uncovered > 100
    assert np.all(np.isfinite(late.state))
    # the estimate is still sane but no longer the in-order one
    assert not np.allclose(late.state, reference.state, atol=1e-6)
    assert late.state[S.YAW] == pytest.approx(reference.state[S.YAW], abs=0.05)


# Either filter: both rewind through FusionHistory (tests/test_ekf.py holds Ekf2d equal to Ekf in two_d_mode),
# and drawing it gives each random orders of its own, Ekf2d's at under half Ekf's cost.
@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.5), st.sampled_from([Ekf, Ekf2d]))
def test_any_arrival_order_within_history_gives_the_in_order_estimate(seed: int, max_lag_s: float,
                                                                      kind: type[Ekf] | type[Ekf2d]) -> None:
    rng = np.random.default_rng(seed)
    ms = _drive(rng, 3.0)
    lags = rng.uniform(0.0, max_lag_s, len(ms))
    arrival = [m for _, m in sorted(zip((m.t + lag for m, lag in zip(ms, lags, strict=True)), ms,
                                        strict=True), key=lambda p: p[0])]
    params = EkfParams(two_d_mode=True)
    reference = kind(params)
    for m in ms:
        reference.process(m)
    late = kind(params)
    hist = FusionHistory(late, history_length_s=max_lag_s + 0.1)
    for m in arrival:
        hist.process(m)
    np.testing.assert_allclose(late.state, reference.state, atol=1e-6)
    np.testing.assert_allclose(late.covariance, reference.covariance, atol=1e-6)


def test_zero_history_is_plain_processing() -> None:
    ekf = Ekf(EkfParams())
    hist = FusionHistory(ekf, history_length_s=0.0)
    assert hist.process(_m(1.0, {S.X: 1.0}, 0.1))
    assert hist.process(_m(0.5, {S.X: 1.0}, 0.1))  # late: corrected without predicting back
    assert ekf.last_time == 1.0 and hist.rewinds == 0
    with pytest.raises(ValueError, match="history_length_s"):
        FusionHistory(ekf, history_length_s=-1.0)


@pytest.mark.parametrize("kind", [Ekf, Ekf2d])
def test_a_state_changed_outside_a_measurement_survives_a_rewind(kind: type[Ekf] | type[Ekf2d]) -> None:
    """The GPS pseudo-fix first clears the position's covariance with the other states (set_state); a late
    measurement that rewinds to that time must replay from the changed state, or the pseudo-fix lands
    elsewhere (a step of the published map track)."""
    params = EkfParams(two_d_mode=True)
    ms = _drive(np.random.default_rng(3), 4.0)
    fix = _m(3.0, {S.X: 5.0, S.Y: -2.0}, 0.5)
    late = next(m for m in ms if 2.98 < m.t < 3.0 and m.update_mask[S.YAW])  # an IMU sample just before the fix

    def change(f: Ekf | Ekf2d) -> None:
        x, p = f.state, f.covariance
        p[[S.X, S.Y], :] = 0.0
        p[:, [S.X, S.Y]] = 0.0
        p[S.X, S.X] = p[S.Y, S.Y] = 4.0
        f.set_state(x, p, f.last_time if f.last_time is not None else 0.0)

    reference = kind(params)
    for m in ms:
        if m.t < 2.98:
            reference.process(m)
    change(reference)
    reference.process(late)
    reference.process(fix)
    filt = kind(params)
    hist = FusionHistory(filt, history_length_s=1.0)
    for m in ms:
        if m.t < 2.98:
            hist.process(m)
    change(filt)
    hist.amend()
    hist.process(fix)
    hist.process(late)  # late: rewinds to the changed state and replays the fix after it
    assert hist.rewinds == 1
    np.testing.assert_allclose(filt.state, reference.state, atol=1e-9)
    np.testing.assert_allclose(filt.covariance, reference.covariance, atol=1e-9)
