"""The compiled planar filter equals the numpy reference path; the merged IMU measurement equals the parts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core import planar_jit
from roverd.core.ekf import STATE_SIZE, Ekf, EkfParams, Gate, StateMember
from roverd.core.ekf2d import Ekf2d
from roverd.core.measurement import ImuParams, ImuSensor, Measurement, Mounting, merge_measurements

S = StateMember
PLANAR_MEMBERS = (S.X, S.Y, S.YAW, S.VX, S.VY, S.VYAW, S.AX, S.AY)

pytestmark = pytest.mark.skipif(not planar_jit.AVAILABLE, reason="numba is not installed")


def _measurements(rng: np.random.Generator, n: int) -> list[Measurement]:
    """Random planar-ish measurements: any mask, NaNs, huge and tiny variances, gates, times that repeat."""
    out = []
    t = 0.0
    for _ in range(n):
        t += float(rng.choice([0.0, 0.001, 0.02, 0.3]))
        mask = rng.random(STATE_SIZE) < 0.3
        z = rng.normal(0.0, 2.0, STATE_SIZE)
        z[S.YAW] = rng.uniform(-4.0, 4.0)  # beyond +-pi: the innovation must wrap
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


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_compiled_planar_filter_equals_the_numpy_path(seed: int, dynamic: bool) -> None:
    rng = np.random.default_rng(seed)
    params = EkfParams(two_d_mode=True, dynamic_process_noise_covariance=dynamic,
                       initial_estimate_covariance=tuple(10 ** rng.uniform(-3, 0, STATE_SIZE)))
    fast, ref = Ekf2d(params, kernels=planar_jit), Ekf2d(params)
    assert fast.compiled and not ref.compiled
    accepted = 0
    for m in _measurements(rng, 300):
        ok = fast.process(m)
        assert ok == ref.process(m)
        accepted += ok
        np.testing.assert_allclose(fast.planar_state, ref.planar_state, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-8, atol=1e-12)
    assert fast.last_time == ref.last_time
    x1, p1 = fast.predicted(fast.last_time + 0.7)
    x2, p2 = ref.predicted(ref.last_time + 0.7)
    np.testing.assert_allclose(x1, x2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(p1, p2, rtol=1e-8, atol=1e-12)
    assert fast.last_time == ref.last_time  # predicted() leaves the filter alone
    for t in (fast.last_time + 0.7, None):
        (xa, ca), (xb, cb) = fast.estimate(t), ref.estimate(t)  # what a FusedState carries
        np.testing.assert_allclose(xa, xb, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ca, cb, rtol=1e-8, atol=1e-12)
    assert fast.estimate(None)[0] == fast.state.tolist()
    assert 0 < accepted  # the gates let most through: the test exercised corrections


def test_compiled_filter_equals_the_15_state_model_on_a_drive() -> None:
    # the path replay runs (compiled Ekf2d) against the full model in two_d_mode
    rng = np.random.default_rng(7)
    params = EkfParams(two_d_mode=True)
    full, fast = Ekf(params), Ekf2d(params, kernels=planar_jit)
    for m in _measurements(rng, 400):
        assert full.process(m) == fast.process(m)
    planar = np.ix_(list(PLANAR_MEMBERS), list(PLANAR_MEMBERS))
    np.testing.assert_allclose(fast.state, full.state, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(fast.covariance[planar], full.covariance[planar], rtol=1e-7, atol=1e-12)


def test_a_covariance_that_lost_definiteness_takes_the_numpy_fallbacks() -> None:
    # P with a negative eigenvalue: S is not positive definite (the compiled Cholesky gives up, numpy's LU
    # decides), and an accepted update that leaves P indefinite is repaired the same way on both paths.
    params = EkfParams(two_d_mode=True)
    cov = np.eye(STATE_SIZE) * 0.5
    cov[S.X, S.X] = -2.0
    fast, ref = Ekf2d(params, kernels=planar_jit), Ekf2d(params)
    for f in (fast, ref):
        f.set_state(np.zeros(STATE_SIZE), cov, 0.0)
    z = np.zeros(STATE_SIZE)
    z[S.X], z[S.Y] = 0.3, -0.2
    r = np.eye(STATE_SIZE) * 0.1
    mask = tuple(i in (S.X, S.Y) for i in range(STATE_SIZE))
    m = Measurement(0.0, z, r, mask)
    assert fast.correct(m) == ref.correct(m)
    np.testing.assert_allclose(fast.planar_state, ref.planar_state, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-9, atol=1e-12)
    assert np.linalg.eigvalsh(fast.covariance).min() >= -1e-9


def test_gated_measurement_changes_nothing_on_either_path() -> None:
    params = EkfParams(two_d_mode=True)
    fast = Ekf2d(params, kernels=planar_jit)
    fast.set_state(np.zeros(STATE_SIZE), np.eye(STATE_SIZE) * 0.01, 0.0)
    before = (fast.planar_state, fast.covariance)
    z = np.zeros(STATE_SIZE)
    z[S.X] = 20 * math.sqrt(0.01 + 0.01)  # 20 sigma of the innovation
    r = np.eye(STATE_SIZE) * 0.01
    assert not fast.correct(Measurement(0.0, z, r, tuple(i == S.X for i in range(STATE_SIZE)), 0.999))
    np.testing.assert_array_equal(fast.planar_state, before[0])
    np.testing.assert_array_equal(fast.covariance, before[1])


# ---------------------------------------------------------------- merged IMU measurements

quaternions = st.tuples(*(st.floats(-1.0, 1.0) for _ in range(4)))
variances = st.floats(1e-6, 1.0)


def _cov9(v: float) -> tuple[float, ...]:
    return (v, 0.1 * v, 0.0, 0.1 * v, 2 * v, 0.0, 0.0, 0.0, 3 * v)


@settings(max_examples=200, deadline=None)
@given(quaternions, variances, st.tuples(*(st.floats(-3.0, 3.0) for _ in range(3))), variances,
       st.tuples(*(st.floats(-20.0, 20.0) for _ in range(3))), variances,
       st.lists(st.booleans(), min_size=STATE_SIZE, max_size=STATE_SIZE), st.booleans(), st.booleans(),
       st.sampled_from([None, "nan", "absent"]))
def test_merged_imu_measurement_equals_merging_its_parts(
        q: tuple[float, float, float, float], ov: float, w: tuple[float, float, float], wv: float,
        a: tuple[float, float, float], av: float, config: list[bool], gravity: bool, mounted: bool,
        damage: str | None) -> None:
    if damage == "nan":
        q = (math.nan, q[1], q[2], q[3])
    mounting = Mounting(0.1, -0.05, 0.2, 0.0, 0.0, 0.3) if mounted else Mounting()
    imu = ImuSensor(ImuParams(tuple(config), mounting=mounting, remove_gravitational_acceleration=gravity))
    twin = ImuSensor(ImuParams(tuple(config), mounting=mounting, remove_gravitational_acceleration=gravity))
    state = np.linspace(-0.3, 0.4, STATE_SIZE)
    ocov = (-1.0,) + _cov9(ov)[1:] if damage == "absent" else _cov9(ov)
    kwargs = {"orientation_xyzw": q, "orientation_covariance": ocov, "angular_velocity_rps": w,
              "angular_velocity_covariance": _cov9(wv), "linear_acceleration_mps2": a,
              "linear_acceleration_covariance": _cov9(av)}
    got = imu.merged(1.5, state, **kwargs)
    want = merge_measurements(twin.measurements(1.5, state, **kwargs))
    assert len(got) == len(want)
    for g, m in zip(got, want, strict=True):
        assert g.update_mask == m.update_mask and g.t == m.t
        idx = np.flatnonzero(m.update_mask)
        np.testing.assert_allclose(g.vector[idx], m.vector[idx], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g.covariance[np.ix_(idx, idx)], m.covariance[np.ix_(idx, idx)],
                                   rtol=1e-12, atol=1e-15)


def test_merged_measurement_fuses_like_its_parts_in_turn() -> None:
    # one joint update of disjoint, ungated parts equals the sequential updates (the reason to merge)
    imu = ImuSensor(ImuParams(tuple(i in (S.YAW, S.VYAW, S.AX) for i in range(STATE_SIZE)),
                              remove_gravitational_acceleration=True))
    kwargs = {"orientation_xyzw": (0.0, 0.0, math.sin(0.4), math.cos(0.4)),
              "orientation_covariance": _cov9(0.003), "angular_velocity_rps": (0.0, 0.0, 0.2),
              "angular_velocity_covariance": _cov9(1e-4), "linear_acceleration_mps2": (0.3, 0.0, 9.80665),
              "linear_acceleration_covariance": _cov9(0.04)}
    parts = imu.measurements(0.1, np.zeros(STATE_SIZE), **kwargs)
    assert len(parts) == 3
    [joint] = imu.merged(0.1, np.zeros(STATE_SIZE), **kwargs)
    seq, one = Ekf2d(EkfParams(two_d_mode=True)), Ekf2d(EkfParams(two_d_mode=True))
    for f in (seq, one):
        f.set_state(np.zeros(STATE_SIZE), np.eye(STATE_SIZE), 0.0)
    for m in parts:
        assert seq.correct(m)
    assert one.correct(joint)
    np.testing.assert_allclose(one.planar_state, seq.planar_state, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(one.covariance, seq.covariance, rtol=1e-9, atol=1e-12)
    assert one.state[S.YAW] == pytest.approx(0.8, abs=0.01)


def test_every_filter_path_caps_variances_alike() -> None:
    # An unobserved velocity with a huge variance, predicted for 30 s: var(x) ~ 1e11 * 30^2 uncapped. Every
    # path (15-state numpy and compiled, planar numpy and compiled) stops at MAX_VARIANCE with the same P.
    from roverd.core import ekf_jit
    from roverd.core.ekf import MAX_VARIANCE

    p0 = [1e-9] * STATE_SIZE
    p0[S.VX] = p0[S.VY] = 1e11
    x0 = [0.0] * STATE_SIZE
    x0[S.YAW] = 0.4
    params = EkfParams(two_d_mode=True, initial_estimate_covariance=tuple(p0), initial_state=tuple(x0))
    filters = {"ekf two_d": Ekf(params), "ekf2d numpy": Ekf2d(params),
               "ekf2d compiled": Ekf2d(params, kernels=planar_jit)}
    params3 = EkfParams(initial_estimate_covariance=tuple(p0), initial_state=tuple(x0))
    filters["ekf"] = Ekf(params3)
    if ekf_jit.AVAILABLE:
        filters["ekf compiled"] = Ekf(params3, kernels=ekf_jit)
    published = {}
    for name, f in filters.items():
        f.predict(0.0)
        published[name] = f.estimate(30.0)[1]  # what a FusedState would carry, predicted without stepping
        f.predict(30.0)
    ref = filters["ekf"].covariance[np.ix_(PLANAR_MEMBERS, PLANAR_MEMBERS)]
    for name, f in filters.items():
        p = f.covariance
        assert np.all(np.isfinite(p)), name
        assert p.diagonal().max() == pytest.approx(MAX_VARIANCE, rel=1e-12), name
        np.testing.assert_allclose(p[np.ix_(PLANAR_MEMBERS, PLANAR_MEMBERS)], ref, rtol=1e-9,
                                   atol=1e-9 * MAX_VARIANCE, err_msg=name)
        np.testing.assert_allclose(published[name], published["ekf"], rtol=1e-9, atol=1e-9 * MAX_VARIANCE,
                                   err_msg=name)
    assert min(f.covariance[S.X, S.X] for f in filters.values()) == pytest.approx(MAX_VARIANCE, rel=1e-9)
