"""The compiled 15-state filter (core/ekf_jit.py) equals the numpy reference path in core/ekf.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core import ekf_jit
from roverd.core.ekf import MAX_VARIANCE, STATE_SIZE, Ekf, EkfParams, Gate, StateMember, motion_model
from roverd.core.measurement import Measurement
from tests.helpers.filter_compare import assert_close, step_state_tolerance

S = StateMember

pytestmark = pytest.mark.skipif(not ekf_jit.AVAILABLE, reason="numba is not installed")


def _measurements(rng: np.random.Generator, n: int) -> list[Measurement]:
    """Random 3D measurements: any mask, NaNs, huge and tiny variances, gates, yaw past pi, repeated times.

    Roll and pitch stay within a ground vehicle's +-0.8 rad: near pitch +-pi/2 the Euler rates carry
    sec(pitch) up to 100 and any two summation orders part from the last bit to the first within a few steps.
    """
    out = []
    t = 0.0
    for _ in range(n):
        t += float(rng.choice([0.0, 0.001, 0.02, 0.3]))
        mask = rng.random(STATE_SIZE) < 0.3
        z = rng.normal(0.0, 1.0, STATE_SIZE)
        z[S.ROLL:S.PITCH + 1] = rng.uniform(-0.8, 0.8, 2)
        z[S.YAW] = rng.uniform(-4.0, 4.0)  # beyond +-pi: the innovation must wrap
        z[S.VROLL:S.VYAW + 1] *= 0.3
        if rng.random() < 0.1:
            z[rng.integers(STATE_SIZE)] = np.nan
        a = rng.normal(0.0, 1.0, (STATE_SIZE, STATE_SIZE)) * 10 ** rng.uniform(-3, 0)
        r = a @ a.T
        r[np.arange(STATE_SIZE), np.arange(STATE_SIZE)] += 10 ** rng.uniform(-10, 1, STATE_SIZE)
        if rng.random() < 0.05:
            r[rng.integers(STATE_SIZE), :] = np.inf
        kind = rng.integers(3)
        gate, thr = [(Gate.CHI2, math.inf), (Gate.CHI2, 0.99), (Gate.SIGMA, 2.0)][kind]
        out.append(Measurement(t, z, r, tuple(bool(b) for b in mask), thr, gate))
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=STATE_SIZE, max_size=STATE_SIZE), st.floats(0.0, 0.5))
def test_compiled_transfer_function_and_jacobian_equal_the_reference(values: list[float], dt: float) -> None:
    x = np.array(values)
    f_ref, j_ref, _ = motion_model(x, dt)
    f, j = np.eye(STATE_SIZE), np.empty((STATE_SIZE, STATE_SIZE))
    ekf_jit.transfer(x, dt, f, j)
    # the same entries from the same formulas: equal to the last bit
    np.testing.assert_array_equal(f, f_ref)
    np.testing.assert_array_equal(j, j_ref)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_compiled_filter_equals_the_numpy_path(seed: int, dynamic: bool) -> None:
    # Step by step from the same state: over hundreds of random measurements with variances down to 1e-10, two
    # summation orders part for good after a bad-conditioned step, whichever of them is "right".
    rng = np.random.default_rng(seed)
    params = EkfParams(dynamic_process_noise_covariance=dynamic,
                       initial_estimate_covariance=tuple(10 ** rng.uniform(-3, 0, STATE_SIZE)))
    fast, ref = Ekf(params, kernels=ekf_jit), Ekf(params)
    assert fast.compiled and not ref.compiled
    accepted = 0
    for k, m in enumerate(_measurements(rng, 300)):
        if k:
            fast.set_state(ref.state, ref.covariance, ref.last_time or 0.0)
        p_pred = ref.predicted(m.t)[1]
        scale = max(1.0, float(np.abs(p_pred).max()))
        state_tol = step_state_tolerance(p_pred, m)
        ok = fast.process(m)
        assert ok == ref.process(m)
        accepted += ok
        assert fast.last_time == ref.last_time
        assert_close(fast.state, ref.state, rtol=state_tol, atol=state_tol)
        scale = max(scale, float(np.abs(ref.covariance).max()))
        assert_close(fast.covariance, ref.covariance, rtol=1e-8, atol=1e-12 * scale)
    for t in (fast.last_time + 0.7, None):
        (xa, ca), (xb, cb) = fast.estimate(t), ref.estimate(t)  # what a FusedState carries
        np.testing.assert_allclose(xa, xb, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ca, cb, rtol=1e-8, atol=1e-12)
    assert fast.last_time == ref.last_time  # estimate(t) leaves the filter alone
    assert 0 < accepted  # the gates let most through: the test exercised corrections
    m = _measurements(rng, 1)[0]  # correct() alone, without a predict, takes the same path
    fast.set_state(ref.state, ref.covariance, ref.last_time or 0.0)
    assert fast.correct(m) == ref.correct(m)
    np.testing.assert_allclose(fast.state, ref.state, rtol=1e-9, atol=1e-9)


def test_compiled_filter_equals_the_numpy_path_on_a_3d_drive() -> None:
    # A whole run without resynchronising: a robot on a hill, odometry twist and IMU angles, rates and
    # accelerations at 50 Hz for a minute (the shape of a robot_localization 3D configuration).
    rng = np.random.default_rng(11)
    fast, ref = Ekf(EkfParams(), kernels=ekf_jit), Ekf(EkfParams())
    twist = tuple(i in (S.VX, S.VY, S.VZ, S.VYAW) for i in range(STATE_SIZE))
    imu = tuple(i in (S.ROLL, S.PITCH, S.YAW, S.VROLL, S.VPITCH, S.VYAW, S.AX, S.AY, S.AZ)
                for i in range(STATE_SIZE))
    r = np.diag(np.full(STATE_SIZE, 1e-3))
    for k in range(3000):
        t = 0.02 * k
        z = np.zeros(STATE_SIZE)
        z[S.VX], z[S.VYAW] = 1.0 + rng.normal(0, 0.02), 0.3 * math.sin(0.1 * t)
        z[S.ROLL], z[S.PITCH] = 0.05 * math.sin(0.3 * t), 0.1 * math.sin(0.2 * t)
        z[S.YAW] = math.remainder(-3.0 * math.cos(0.1 * t), 2 * math.pi) + rng.normal(0, 0.01)
        z[S.AX:S.AZ + 1] = rng.normal(0, 0.05, 3)
        m = Measurement(t, z, r, twist if k % 2 else imu)
        assert fast.process(m) == ref.process(m)
    np.testing.assert_allclose(fast.state, ref.state, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-7, atol=1e-12)
    assert math.hypot(ref.state[S.X], ref.state[S.Y]) > 5.0  # it drove


def test_compiled_filter_caps_variances_as_the_reference() -> None:
    # An unobserved velocity with a huge variance, predicted for long: x's variance would pass 1e12.
    p0 = [1e-9] * STATE_SIZE
    p0[S.VX] = p0[S.VY] = 1e11
    params = EkfParams(initial_estimate_covariance=tuple(p0), initial_state=(0.0,) * 5 + (0.4,) + (0.0,) * 9)
    fast, ref = Ekf(params, kernels=ekf_jit), Ekf(params)
    for f in (fast, ref):
        f.predict(0.0)
        f.predict(30.0)  # var(x) ~ 1e11 * 30^2 uncapped
    for f in (fast, ref):
        assert np.all(np.isfinite(f.covariance))
        assert f.covariance.diagonal().max() == pytest.approx(MAX_VARIANCE, rel=1e-12)
        assert np.min(np.linalg.eigvalsh(f.covariance / MAX_VARIANCE)) > -1e-9
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-9, atol=1e-9 * MAX_VARIANCE)


def test_two_d_mode_takes_the_numpy_path() -> None:
    assert not Ekf(EkfParams(two_d_mode=True), compiled=True).compiled
    with pytest.raises(ValueError, match="two_d_mode"):  # the kernels do not force its seven variables
        Ekf(EkfParams(two_d_mode=True), kernels=ekf_jit)
