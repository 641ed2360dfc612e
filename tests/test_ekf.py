"""The 15-state EKF, its 2D fast path and the measurement helpers, from first principles."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from roverd.core.ekf import (
    STATE_SIZE,
    Ekf,
    EkfParams,
    Gate,
    StateMember,
    chi2_threshold,
    inv_spd,
    motion_model,
    wrap_angle,
)
from roverd.core.ekf2d import CONVERSIONS, PLANAR, Ekf2d, planar_measurement
from roverd.core.fusion_history import FusionHistory
from roverd.core.measurement import (
    DifferentialCovariance,
    ImuParams,
    ImuSensor,
    Measurement,
    Mounting,
    PoseParams,
    PoseSensor,
    matrix_to_rpy,
    rpy_to_matrix,
    twist_measurement,
)
from tests.helpers.filter_compare import assert_close, step_state_tolerance

S = StateMember
BAG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "rosbag" / "jackal-odom-imu-61s.bag"


def _mask(*members: StateMember) -> tuple[bool, ...]:
    m = [False] * STATE_SIZE
    for i in members:
        m[i] = True
    return tuple(m)


def _meas(t: float, values: dict[StateMember, float], var: float | dict[StateMember, float],
          threshold: float = math.inf, gate: Gate = Gate.CHI2) -> Measurement:
    z = np.zeros(STATE_SIZE)
    r = np.zeros((STATE_SIZE, STATE_SIZE))
    for k, v in values.items():
        z[k] = v
        r[k, k] = var[k] if isinstance(var, dict) else var
    return Measurement(t, z, r, _mask(*values), threshold, gate)


def _filter_at(state: dict[StateMember, float], var: float = 1e-9, t: float = 0.0,
               params: EkfParams | None = None) -> Ekf:
    ekf = Ekf(params or EkfParams())
    x = np.zeros(STATE_SIZE)
    for k, v in state.items():
        x[k] = v
    ekf.set_state(x, np.eye(STATE_SIZE) * var, t)
    return ekf


# ---------------------------------------------------------------- motion model


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=STATE_SIZE, max_size=STATE_SIZE), st.floats(0.001, 0.5))
def test_jacobian_is_the_derivative_of_the_transfer_function(values: list[float], dt: float) -> None:
    x = np.array(values)
    x[S.PITCH] = np.clip(x[S.PITCH], -1.2, 1.2)  # away from the Euler singularity at +-pi/2
    _, j, _ = motion_model(x, dt)
    eps = 1e-6
    numeric = np.empty((STATE_SIZE, STATE_SIZE))
    for i in range(STATE_SIZE):
        dx = np.zeros(STATE_SIZE)
        dx[i] = eps
        numeric[:, i] = (motion_model(x + dx, dt)[2] - motion_model(x - dx, dt)[2]) / (2 * eps)
    np.testing.assert_allclose(j, numeric, atol=1e-6)


def test_constant_velocity_line_is_exact_in_one_step_and_in_many() -> None:
    yaw, vx, vy, ax = 0.3, 1.5, 0.2, 0.4
    one = _filter_at({S.YAW: yaw, S.VX: vx, S.VY: vy, S.AX: ax})
    one.predict(10.0)
    many = _filter_at({S.YAW: yaw, S.VX: vx, S.VY: vy, S.AX: ax})
    for k in range(1, 1001):
        many.predict(k * 0.01)
    # body-frame constant acceleration along x plus constant vy, yaw fixed
    bx = vx * 10.0 + 0.5 * ax * 100.0
    by = vy * 10.0
    expected = (math.cos(yaw) * bx - math.sin(yaw) * by, math.sin(yaw) * bx + math.cos(yaw) * by)
    for ekf in (one, many):
        assert ekf.state[S.X] == pytest.approx(expected[0], abs=1e-9)
        assert ekf.state[S.Y] == pytest.approx(expected[1], abs=1e-9)
        assert ekf.state[S.VX] == pytest.approx(vx + ax * 10.0, abs=1e-9)
        assert ekf.state[S.YAW] == pytest.approx(yaw, abs=1e-12)


def test_constant_velocity_circle_is_the_exact_discrete_circle() -> None:
    # The model steps x += R(yaw) v dt with yaw growing by w dt: the points are the vertices of a regular
    # polygon, so they lie exactly on a circle of radius v dt / (2 sin(w dt / 2)) and close after one turn.
    v, w, dt = 2.0, 0.5, 0.01
    n = round(2 * math.pi / (w * dt))
    dt = 2 * math.pi / (w * n)
    ekf = _filter_at({S.VX: v, S.VYAW: w})
    pts = [ekf.state[[S.X, S.Y]]]
    for k in range(1, n + 1):
        ekf.predict(k * dt)
        pts.append(ekf.state[[S.X, S.Y]])
    p = np.array(pts)
    radius = v * dt / (2 * math.sin(w * dt / 2))
    # centre: the polygon's first edge is along x from the origin, so it sits at (v dt / 2, h)
    centre = np.array([v * dt / 2, radius * math.cos(w * dt / 2)])
    np.testing.assert_allclose(np.linalg.norm(p - centre, axis=1), radius, atol=1e-9)
    np.testing.assert_allclose(p[-1], p[0], atol=1e-9)
    assert radius == pytest.approx(v / w, rel=1e-5)
    assert wrap_angle(ekf.state[S.YAW]) == pytest.approx(0.0, abs=1e-9)


def test_process_noise_is_scaled_by_dt_and_by_speed_when_dynamic() -> None:
    q = tuple(float(i + 1) * 0.01 for i in range(STATE_SIZE))
    for dynamic in (False, True):
        ekf = _filter_at({S.VX: 2.0, S.VYAW: 1.0}, var=0.0, params=EkfParams(
            process_noise_covariance=q, dynamic_process_noise_covariance=dynamic))
        ekf.predict(0.5)
        scale = 5.0 if dynamic else 1.0  # |twist|^2 = 4 + 1 on the pose block
        assert ekf.covariance[S.Y, S.Y] == pytest.approx(0.5 * q[S.Y] * scale, rel=1e-12)
        assert ekf.covariance[S.VY, S.VY] == pytest.approx(0.5 * q[S.VY], rel=1e-12)


# ---------------------------------------------------------------- covariance health


def _random_measurements(rng: np.random.Generator, n: int) -> list[Measurement]:
    """n random measurements at random 1-200 ms steps: random masks, values, SPD covariances, NaNs, gates."""
    t = np.cumsum(rng.uniform(0.001, 0.2, n))
    mask = rng.random((n, STATE_SIZE)) < 0.3
    mask[np.arange(n), rng.integers(STATE_SIZE, size=n)] = True
    mask[:, S.PITCH] |= rng.random(n) < 0.5  # keep pitch observed: the Euler model is singular at +-pi/2
    z = np.concatenate([
        rng.normal(0, 5, (n, 3)), rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(-math.pi, math.pi, (n, 1)),
        rng.normal(0, 1, (n, 3)), rng.normal(0, 0.1, (n, 3)), rng.normal(0, 0.5, (n, 3)),
    ], axis=1)
    nan_rows = np.flatnonzero(rng.random(n) < 0.05)
    z[nan_rows, rng.integers(STATE_SIZE, size=nan_rows.size)] = np.nan
    a = rng.normal(0, 1, (n, STATE_SIZE, STATE_SIZE)) * 10 ** rng.uniform(-4, 0, (n, 1, 1))
    r = np.einsum("nik,njk->nij", a, a)
    r[:, np.arange(STATE_SIZE), np.arange(STATE_SIZE)] += 10 ** rng.uniform(-10, 1, (n, STATE_SIZE))
    for k in np.flatnonzero(rng.random(n) < 0.05):
        i = rng.integers(STATE_SIZE)
        r[k, i, :] = r[k, :, i] = 0.0  # a zero variance: the variance floor must hold the line
    sigma_gate = rng.random(n) < 0.5
    return [
        Measurement(float(t[k]), z[k], r[k], tuple(bool(b) for b in mask[k]),
                    3.0 if sigma_gate[k] else 0.99, Gate.SIGMA if sigma_gate[k] else Gate.CHI2)
        for k in range(n)
    ]


@pytest.mark.parametrize("two_d", [False, True])
@pytest.mark.parametrize("dynamic", [False, True])
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_covariance_stays_symmetric_psd_over_random_runs_in_every_mode(seed: int, two_d: bool, dynamic: bool) -> None:
    # Each of the 4 modes gets 10 runs of 1000 predict+correct steps (4 x 10^4 steps): 1000 steps are what
    # drives the unobserved variances to 1e6 and P's condition number past 1e15.
    rng = np.random.default_rng(seed)
    ekf = Ekf(EkfParams(two_d_mode=two_d, dynamic_process_noise_covariance=dynamic,
                        initial_estimate_covariance=(1.0,) * STATE_SIZE))
    for m in _random_measurements(rng, 1000):
        ekf.process(m)
        p = ekf.covariance
        assert np.array_equal(p, p.T)
        eig = np.linalg.eigvalsh(p)
        # Positive semi-definite to float64's reach: this test drives P's condition number past 1e15
        # (variances from the 1e-9 floor to 1e6 on unobserved states), where the Joseph form is exact only to
        # about 1e-7 of the largest eigenvalue; one seed hit -4.4e-7 (eig -1.65 with max 3.8e6).
        assert eig[0] >= -1e-9 * max(1.0, eig[-1])
        assert np.all(np.isfinite(ekf.state))


# ---------------------------------------------------------------- correction semantics


def test_yaw_measurement_across_pi_moves_through_the_wrap_not_through_zero() -> None:
    ekf = _filter_at({S.YAW: math.radians(-179.0)}, var=0.01)
    assert ekf.correct(_meas(0.0, {S.YAW: math.radians(179.0)}, 0.01))
    yaw = ekf.state[S.YAW]
    assert abs(wrap_angle(yaw - math.pi)) < 1e-9  # halfway between -179 and +179 degrees is 180
    assert abs(yaw) > math.radians(179.0)
    # and a smaller step: 0.02 variance vs 0.01 gives 1/3 of the -2 degree innovation, still past -179
    ekf = _filter_at({S.YAW: math.radians(179.0)}, var=0.01)
    ekf.correct(_meas(0.0, {S.YAW: math.radians(-179.0)}, 0.02))
    assert math.degrees(ekf.state[S.YAW]) == pytest.approx(179.0 + 2.0 / 3.0, abs=1e-9)


@pytest.mark.parametrize("dims", [1, 6])
@pytest.mark.parametrize(("gate", "threshold"), [(Gate.CHI2, 0.99), (Gate.SIGMA, 5.0)])
def test_20_sigma_outlier_rejected_and_1_sigma_accepted(dims: int, gate: Gate, threshold: float) -> None:
    members = [S.X, S.Y, S.YAW, S.VX, S.VYAW, S.AX][:dims]
    p_var, r_var = 0.04, 0.05
    sigma = math.sqrt(p_var + r_var)  # innovation standard deviation per component
    for distance, accepted in ((20.0, False), (1.0, True)):
        ekf = _filter_at({}, var=p_var)
        # spread the Mahalanobis distance evenly over the components
        per = distance / math.sqrt(dims) * sigma
        m = _meas(1.0, {k: per for k in members}, r_var, threshold, gate)
        before = ekf.state
        assert ekf.correct(m) is accepted
        if not accepted:
            assert np.array_equal(ekf.state, before)
        else:
            assert ekf.state[members[0]] == pytest.approx(per * p_var / (p_var + r_var), rel=1e-9)
    # 20 sigma in just one of six components is still an outlier
    ekf = _filter_at({}, var=p_var)
    vals = {k: 0.0 for k in members}
    vals[members[-1]] = 20.0 * sigma
    assert not ekf.correct(_meas(1.0, vals, r_var, threshold, gate))


def test_chi2_gate_depends_on_dimension_and_sigma_gate_does_not() -> None:
    # robot_localization issue #630: d^2 = 13.5 over 6 dimensions is ordinary (chi2 99% = 16.8) but a
    # 3-sigma robot_localization gate (d^2 < 9) rejects it.
    assert chi2_threshold(0.99, 6) == pytest.approx(16.8119, abs=1e-3)
    members = [S.X, S.Y, S.Z, S.VX, S.VY, S.VZ]
    per = 1.5 * math.sqrt(0.09)
    chi2_ekf, sigma_ekf = _filter_at({}, var=0.04), _filter_at({}, var=0.04)
    assert chi2_ekf.correct(_meas(0.0, {k: per for k in members}, 0.05, 0.99, Gate.CHI2))
    assert not sigma_ekf.correct(_meas(0.0, {k: per for k in members}, 0.05, 3.0, Gate.SIGMA))


def test_nan_values_are_skipped_and_tiny_or_negative_variances_floored() -> None:
    ekf = _filter_at({}, var=1.0)
    m = _meas(0.0, {S.X: float("nan"), S.Y: 2.0, S.VX: 1.0}, {S.X: 1.0, S.Y: 0.0, S.VX: -1.0})
    assert ekf.correct(m)
    x = ekf.state
    assert x[S.X] == 0.0
    assert x[S.Y] == pytest.approx(2.0 * 1.0 / (1.0 + 1e-9), rel=1e-12)  # variance 0 -> floor 1e-9
    assert x[S.VX] == pytest.approx(0.5, rel=1e-12)  # variance -1 -> |-1|
    assert not ekf.correct(_meas(0.0, {S.X: float("inf")}, 1.0))  # nothing finite to fuse


def test_first_processed_measurement_initializes_measured_variables() -> None:
    ekf = Ekf(EkfParams())
    assert ekf.process(_meas(5.0, {S.X: 3.0, S.YAW: 1.0}, 0.2))
    assert ekf.state[S.X] == 3.0 and ekf.state[S.YAW] == 1.0
    assert ekf.covariance[S.X, S.X] == 0.2 and ekf.covariance[S.Y, S.Y] == 1e-9
    assert ekf.last_time == 5.0


def test_two_d_mode_pins_the_out_of_plane_variables() -> None:
    ekf = Ekf(EkfParams(two_d_mode=True))
    ekf.process(_meas(0.0, {S.VX: 1.0, S.VYAW: 0.2}, 0.01))
    for k in range(1, 101):
        ekf.process(_meas(k * 0.02, {S.VX: 1.0, S.VZ: 3.0, S.VYAW: 0.2, S.PITCH: 0.4}, 0.01))
    x = ekf.state
    for i in (S.Z, S.ROLL, S.PITCH, S.VZ, S.VROLL, S.VPITCH, S.AZ):
        assert x[i] == 0.0
    assert x[S.VX] == pytest.approx(1.0, abs=1e-6)


# ---------------------------------------------------------------- 2D fast path


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
@example(4009, True)  # cond(S) 3e8 at step 158: compared over the whole run, the two parted by 3e-8 relative
def test_2d_path_equals_full_model_in_two_d_mode(seed: int, dynamic: bool) -> None:
    rng = np.random.default_rng(seed)
    params = EkfParams(two_d_mode=True, dynamic_process_noise_covariance=dynamic,
                       initial_estimate_covariance=tuple(10 ** rng.uniform(-3, 0, STATE_SIZE)))
    full, fast = Ekf(params), Ekf2d(params)
    planar = np.ix_(PLANAR, PLANAR)
    # step by step from the same state (tests/helpers/filter_compare.py says why)
    for k, m in enumerate(_random_measurements(rng, 200)):
        if k:
            fast.set_state(full.state, full.covariance, full.last_time or 0.0)
        p_pred = full.predicted(m.t)[1]
        tol = step_state_tolerance(p_pred, m)
        assert full.process(m) == fast.process(m)
        assert_close(fast.state, full.state, rtol=tol, atol=tol)
        scale = max(1.0, float(np.abs(p_pred).max()), float(np.abs(full.covariance).max()))
        assert_close(fast.covariance[planar], full.covariance[planar], rtol=1e-8, atol=1e-12 * scale)


def _fresh(m: Measurement) -> Measurement:
    """The same measurement as a new object with its own arrays (nothing cached for it)."""
    return Measurement(m.t, m.vector.copy(), m.covariance.copy(), m.update_mask, m.mahalanobis_threshold, m.gate,
                       m.source)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_planar_conversion_of_finite_measurements_equals_the_entry_by_entry_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ms = _random_measurements(rng, 60)
    # non-finite entries the reference treats one by one: an off-diagonal inf (zeroed), an inf variance and a
    # NaN value (left out), a sum of finite entries that overflows
    for k, (i, j, v) in enumerate([(S.VX, S.VYAW, math.inf), (S.YAW, S.YAW, math.inf), (S.X, S.Y, 1.7e308)]):
        cov = ms[k].covariance.copy()
        cov[i, j] = cov[j, i] = v
        mask = list(ms[k].update_mask)
        mask[i] = mask[j] = mask[S.Y] = True
        ms[k] = Measurement(ms[k].t, ms[k].vector, cov, tuple(mask), ms[k].mahalanobis_threshold, ms[k].gate)
    vec = ms[3].vector.copy()
    vec[S.YAW] = np.nan
    mask = list(ms[3].update_mask)
    mask[S.YAW] = True
    ms[3] = Measurement(ms[3].t, vec, ms[3].covariance, tuple(mask))
    finite = 0
    for m in ms:
        with np.errstate(over="ignore"):  # the overflowing sum, on purpose
            fast, ref = planar_measurement(m, 1e-9), planar_measurement(m, 1e-9, reference=True)
        assert fast.idx.tolist() == ref.idx.tolist()
        assert fast.z.tobytes() == ref.z.tobytes() and fast.r.tobytes() == ref.r.tobytes()  # bit for bit
        assert (fast.yaw_at, fast.gate_sq, fast.h.tolist()) == (ref.yaw_at, ref.gate_sq, ref.h.tolist())
        assert np.all(np.isfinite(fast.z)) and np.all(np.isfinite(fast.r))
        finite += bool(np.all(np.isfinite(m.vector)) and np.all(np.isfinite(m.covariance)))
    assert finite > 30  # most took the fast path


def test_filters_that_share_conversions_equal_one_that_converts_every_measurement() -> None:
    # The live node's local and global filter fuse the same Measurement objects and a rewind replays them:
    # the planar part is converted once and shared. Bit for bit what fresh conversions give.
    rng = np.random.default_rng(11)
    params = EkfParams(two_d_mode=True)
    ms = _random_measurements(rng, 300)
    alone, first, second = Ekf2d(params), Ekf2d(params), Ekf2d(params)
    replayed = FusionHistory(Ekf2d(params), 0.5)
    for m in ms:
        assert alone.process(_fresh(m)) == first.process(m) == second.process(m)
    # late by up to 0.3 s: every rewind runs the later measurements through the filter again
    late = sorted(ms, key=lambda m: m.t + (0.3 if rng.random() < 0.3 else 0.0))
    unshared = FusionHistory(Ekf2d(params), 0.5)
    for m in late:
        replayed.process(m)
        unshared.process(_fresh(m))
    assert replayed.rewinds > 20
    for f in (first, second):
        assert f.planar_state.tobytes() == alone.planar_state.tobytes()
        assert f.covariance.tobytes() == alone.covariance.tobytes()
    a, b = replayed.filter, unshared.filter
    assert isinstance(a, Ekf2d) and isinstance(b, Ekf2d)
    assert a.planar_state.tobytes() == b.planar_state.tobytes() and a.covariance.tobytes() == b.covariance.tobytes()
    with pytest.raises(ValueError, match="read-only"):  # shared: no filter may write them
        CONVERSIONS.get(ms[-1], params.variance_floor).z[0] = 0.0


def test_2d_path_refuses_cross_terms_it_cannot_represent() -> None:
    q = np.diag(np.full(STATE_SIZE, 0.01))
    q[S.X, S.Z] = q[S.Z, S.X] = 0.001
    with pytest.raises(ValueError, match="cross terms"):
        Ekf2d(EkfParams(two_d_mode=True, process_noise_covariance=tuple(q.ravel())))
    with pytest.raises(ValueError, match="two_d_mode"):
        Ekf2d(EkfParams())


# ---------------------------------------------------------------- measurement helpers


def test_twist_lever_arm_and_mounting_rotation() -> None:
    # a sensor 0.5 m ahead of base_link on a body spinning at 1 rad/s sees 0.5 m/s sideways: not real motion
    m = twist_measurement(0.0, (0.0, 0.5, 0.0), (0, 0, 1.0), np.eye(6) * 0.01, _mask(S.VX, S.VY, S.VYAW),
                          mounting=Mounting(x_m=0.5), state_angular_rps=(0, 0, 1.0))
    assert m.vector[S.VX] == pytest.approx(0.0, abs=1e-12)
    assert m.vector[S.VY] == pytest.approx(0.0, abs=1e-12)
    # a sensor turned 90 degrees left: its x is base_link's y, and so are its mask and variance
    cov = np.diag([0.01, 0.04, 0.09, 0.1, 0.2, 0.3])
    m = twist_measurement(0.0, (1.0, 0, 0), (0, 0, 0), cov, _mask(S.VX), mounting=Mounting(yaw_rad=math.pi / 2))
    assert m.vector[S.VY] == pytest.approx(1.0) and m.vector[S.VX] == pytest.approx(0.0, abs=1e-12)
    assert m.update_mask[S.VY] and not m.update_mask[S.VX]
    assert m.covariance[S.VY, S.VY] == pytest.approx(0.01) and m.covariance[S.VX, S.VX] == pytest.approx(0.04)


def _quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_euler("xyz", [roll, pitch, yaw]).as_quat())


@pytest.mark.parametrize("mount_roll", [0.0, math.pi])
def test_imu_gravity_removed_using_orientation(mount_roll: float) -> None:
    cfg = _mask(S.ROLL, S.PITCH, S.YAW, S.VROLL, S.VPITCH, S.VYAW, S.AX, S.AY, S.AZ)
    imu = ImuSensor(ImuParams(cfg, mounting=Mounting(roll_rad=mount_roll), remove_gravitational_acceleration=True))
    body = rpy_to_matrix(0.05, 0.1, 0.7)
    r_wi = body @ Mounting(roll_rad=mount_roll).rotation()
    reading = r_wi.T @ np.array([0, 0, 9.80665]) + r_wi.T @ body @ np.array([0.3, 0.0, 0.0])  # 0.3 m/s^2 ahead
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(r_wi).as_quat()
    ms = imu.measurements(0.0, np.zeros(STATE_SIZE), orientation_xyzw=q, orientation_covariance=np.eye(3) * 1e-4,
                          angular_velocity_rps=(0, 0, 0.2), angular_velocity_covariance=np.eye(3) * 1e-4,
                          linear_acceleration_mps2=reading, linear_acceleration_covariance=np.eye(3) * 1e-3)
    assert len(ms) == 3
    orientation, gyro, accel = ms
    np.testing.assert_allclose(orientation.vector[3:6], [0.05, 0.1, 0.7], atol=1e-9)
    assert gyro.vector[S.VYAW] == pytest.approx(0.2 if mount_roll == 0 else -0.2)
    np.testing.assert_allclose(accel.vector[12:15], [0.3, 0.0, 0.0], atol=1e-9)


def test_imu_fields_flagged_minus_one_are_ignored_and_mounting_yaw_relabels_heading() -> None:
    imu = ImuSensor(ImuParams(_mask(S.YAW, S.VYAW), mounting=Mounting(yaw_rad=math.pi / 2)))
    ms = imu.measurements(0.0, np.zeros(STATE_SIZE), orientation_xyzw=_quat(0, 0, 1.0),
                          orientation_covariance=[-1, 0, 0, 0, 0, 0, 0, 0, 0],
                          angular_velocity_rps=(0, 0, 0.1), angular_velocity_covariance=np.eye(3) * 1e-4)
    assert len(ms) == 1 and ms[0].update_mask[S.VYAW]
    ms = imu.measurements(0.0, np.zeros(STATE_SIZE), orientation_xyzw=_quat(0, 0, 1.0),
                          orientation_covariance=np.eye(3) * 1e-4)
    assert ms[0].vector[S.YAW] == pytest.approx(1.0 - math.pi / 2)


def test_differential_pose_gives_body_velocities_and_tracks_relative_motion() -> None:
    v, w, dt, yaw0 = 1.0, 0.1, 0.02, 1.0
    start = np.array([100.0, 50.0])

    def pose(t: float) -> tuple[np.ndarray, float]:
        yaw = yaw0 + w * t
        p = start + (v / w) * np.array([math.sin(yaw) - math.sin(yaw0), -math.cos(yaw) + math.cos(yaw0)])
        return p, yaw

    cfg = _mask(S.X, S.Y, S.YAW)
    sensor = PoseSensor(PoseParams(cfg, differential=True, differential_covariance=DifferentialCovariance.RL))
    ekf = Ekf(EkfParams(two_d_mode=True))
    cov = np.eye(6) * 1e-4
    ms = []
    for k in range(501):
        p, yaw = pose(k * dt)
        m = sensor.measurement(k * dt, (p[0], p[1], 0.0), _quat(0, 0, yaw), cov)
        if k == 0:
            assert m is None  # the first pose only primes the difference
            continue
        assert m is not None
        ms.append(m)
        ekf.process(m)
    m = ms[0]
    # prev^-1 * cur of an arc: chord in the previous body frame
    assert m.vector[S.VX] == pytest.approx((v / w) * math.sin(w * dt) / dt, rel=1e-9)
    assert m.vector[S.VY] == pytest.approx((v / w) * (1 - math.cos(w * dt)) / dt, rel=1e-6)
    assert m.vector[S.VYAW] == pytest.approx(w, rel=1e-9)
    assert m.update_mask[S.VX] and m.update_mask[S.VYAW] and not m.update_mask[S.X]
    assert m.covariance[S.VX, S.VX] == pytest.approx(2e-4 * dt)  # robot_localization's (P1 + P2) * dt
    # the filter starts at the origin facing 0 and follows the arc in its own frame, not the sensor's
    p_end, yaw_end = pose(10.0)
    rel = rpy_to_matrix(0, 0, -yaw0)[:2, :2] @ (p_end - start)
    x = ekf.state
    assert x[S.X] == pytest.approx(rel[0], abs=0.05) and x[S.Y] == pytest.approx(rel[1], abs=0.05)
    assert x[S.YAW] == pytest.approx(yaw_end - yaw0, abs=0.01)


def test_differential_covariance_propagated_option() -> None:
    sensor = PoseSensor(PoseParams(_mask(S.X, S.YAW), differential=True,
                                   differential_covariance=DifferentialCovariance.PROPAGATED))
    assert sensor.measurement(0.0, (0.0, 0.0, 0.0), _quat(0, 0, 0), np.eye(6) * 1e-2) is None
    m = sensor.measurement(0.5, (1.0, 0.0, 0.0), _quat(0, 0, 0.1), np.eye(6) * 1e-2)
    assert m is not None
    assert m.vector[S.VX] == pytest.approx(2.0) and m.vector[S.VYAW] == pytest.approx(0.2)
    assert m.covariance[S.VX, S.VX] == pytest.approx(2e-2 / 0.25)  # var(dx / dt) = (P1 + P2) / dt^2
    assert not m.update_mask[S.VY]


def test_relative_pose_subtracts_the_first_pose() -> None:
    sensor = PoseSensor(PoseParams(_mask(S.X, S.Y, S.YAW), relative=True))
    m0 = sensor.measurement(0.0, (10.0, 5.0, 0.0), _quat(0, 0, math.pi / 2), np.eye(6))
    m1 = sensor.measurement(1.0, (10.0, 6.0, 0.0), _quat(0, 0, math.pi / 2 + 0.1), np.eye(6))
    assert m0 is not None and m1 is not None
    np.testing.assert_allclose(m0.vector[[S.X, S.Y, S.YAW]], [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(m1.vector[[S.X, S.Y, S.YAW]], [1.0, 0, 0.1], atol=1e-12)


def test_pose_in_another_world_frame_is_transformed_with_its_mask_and_covariance() -> None:
    # a pose source whose world frame sits at (2, 3) in ours, turned 90 degrees left
    sensor = PoseSensor(PoseParams(_mask(S.X, S.YAW), frame=Mounting(x_m=2.0, y_m=3.0, yaw_rad=math.pi / 2)))
    m = sensor.measurement(0.0, (1.0, 0.0, 0.0), _quat(0, 0, 0.2), np.diag([0.01, 0.04, 1, 1, 1, 0.5]))
    assert m is not None
    np.testing.assert_allclose(m.vector[[S.X, S.Y, S.YAW]], [2.0, 4.0, 0.2 + math.pi / 2], atol=1e-12)
    assert m.update_mask[S.Y] and not m.update_mask[S.X] and m.update_mask[S.YAW]
    assert m.covariance[S.Y, S.Y] == pytest.approx(0.01) and m.covariance[S.X, S.X] == pytest.approx(0.04)


def test_imu_lever_arm_centripetal_acceleration_is_removed() -> None:
    # an IMU 0.5 m ahead of base_link on a body turning at 2 rad/s feels -w^2 r = -2 m/s^2 along x
    cfg = _mask(S.AX, S.AY, S.AZ)
    state = np.zeros(STATE_SIZE)
    state[S.VYAW] = 2.0
    reading = (-2.0, 0.0, 9.80665)
    for lever, expected in ((True, 0.0), (False, -2.0)):
        imu = ImuSensor(ImuParams(cfg, mounting=Mounting(x_m=0.5), remove_gravitational_acceleration=True,
                                  lever_arm_acceleration=lever))
        (m,) = imu.measurements(0.0, state, orientation_xyzw=(0, 0, 0, 1), orientation_covariance=np.eye(3),
                                linear_acceleration_mps2=reading, linear_acceleration_covariance=np.eye(3))
        np.testing.assert_allclose(m.vector[12:15], [expected, 0.0, 0.0], atol=1e-12)


def test_predict_backwards_is_a_no_op_and_bad_params_are_refused() -> None:
    ekf = _filter_at({S.VX: 1.0}, t=5.0)
    ekf.predict(4.0)
    assert ekf.state[S.X] == 0.0 and ekf.last_time == 5.0
    with pytest.raises(ValueError, match="15"):
        EkfParams(process_noise_covariance=(1.0,) * 14)
    asym = np.eye(STATE_SIZE)
    asym[0, 1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        EkfParams(initial_estimate_covariance=tuple(asym.ravel()))
    with pytest.raises(ValueError, match="probability"):
        chi2_threshold(0.0, 3)
    with pytest.raises(ValueError, match="probability"):
        _meas(0.0, {S.X: 1.0}, 1.0, threshold=3.0, gate=Gate.CHI2)  # a sigma where a probability belongs


def test_rpy_round_trip() -> None:
    r, p, y = matrix_to_rpy(rpy_to_matrix(0.3, -0.4, 2.9))
    assert (r, p, y) == pytest.approx((0.3, -0.4, 2.9))


# ---------------------------------------------------------------- a real robot's bag


def _stamp(msg: object) -> float:
    st_ = msg.header.stamp  # type: ignore[attr-defined]
    return float(st_.sec) + float(st_.nanosec) * 1e-9


@pytest.mark.skipif(not BAG.exists(), reason="shared rosbag not present")
def test_jackal_bag_odom_and_imu_fuse_sanely() -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    events: list[tuple[float, str, object]] = []
    with AnyReader([BAG], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            events.append((_stamp(msg), conn.msgtype, msg))
    events.sort(key=lambda e: e[0])

    # robot_localization-style setup for this robot: odom0 vx vy vz vyaw, imu0 orientation, angular
    # velocity and linear acceleration with gravity removed, two_d_mode.
    odom_cfg = _mask(S.VX, S.VY, S.VZ, S.VYAW)
    imu = ImuSensor(ImuParams(
        _mask(S.ROLL, S.PITCH, S.YAW, S.VROLL, S.VPITCH, S.VYAW, S.AX, S.AY, S.AZ),
        remove_gravitational_acceleration=True,
    ))
    ekf = Ekf(EkfParams(two_d_mode=True))
    path_ekf = 0.0
    path_odom = 0.0
    last_xy: np.ndarray | None = None
    last_odom: np.ndarray | None = None
    last_imu_yaw = 0.0
    for t, kind, msg in events:
        if kind == "nav_msgs/msg/Odometry":
            tw = msg.twist  # type: ignore[attr-defined]
            lin, ang = tw.twist.linear, tw.twist.angular
            m = twist_measurement(t, (lin.x, lin.y, lin.z), (ang.x, ang.y, ang.z),
                                  np.asarray(tw.covariance).reshape(6, 6), odom_cfg)
            ekf.process(m)
            pos = msg.pose.pose.position  # type: ignore[attr-defined]
            odom_xy = np.array([pos.x, pos.y])
            if last_odom is not None:
                path_odom += float(np.linalg.norm(odom_xy - last_odom))
            last_odom = odom_xy
            xy = ekf.state[[S.X, S.Y]]
            if last_xy is not None:
                path_ekf += float(np.linalg.norm(xy - last_xy))
            last_xy = xy
        else:
            o, g, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration  # type: ignore[attr-defined]
            q = (o.x, o.y, o.z, o.w)
            last_imu_yaw = matrix_to_rpy(_rot(q))[2]
            for m in imu.measurements(
                t, ekf.state, orientation_xyzw=q, orientation_covariance=msg.orientation_covariance,  # type: ignore[attr-defined]
                angular_velocity_rps=(g.x, g.y, g.z),
                angular_velocity_covariance=msg.angular_velocity_covariance,  # type: ignore[attr-defined]
                linear_acceleration_mps2=(a.x, a.y, a.z),
                linear_acceleration_covariance=msg.linear_acceleration_covariance,  # type: ignore[attr-defined]
            ):
                ekf.process(m)
    x = ekf.state
    print(f"jackal bag: final x={x[S.X]:.3f} y={x[S.Y]:.3f} yaw={x[S.YAW]:.4f} imu_yaw={last_imu_yaw:.4f} "
          f"path_ekf={path_ekf:.3f} path_odom={path_odom:.3f}")
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(ekf.covariance))
    assert path_odom > 5.0  # the robot really drove
    assert path_ekf == pytest.approx(path_odom, rel=0.01)  # same distance, whatever the heading
    assert abs(wrap_angle(x[S.YAW] - last_imu_yaw)) < 0.02


def _rot(q: tuple[float, float, float, float]) -> np.ndarray:
    from roverd.core.measurement import quat_to_matrix

    r = quat_to_matrix(q)
    assert r is not None
    return r


def test_variance_cap_keeps_p_symmetric_psd_and_its_correlations() -> None:
    from roverd.core.ekf import cap_variances

    rng = np.random.default_rng(7)
    for _ in range(100):
        a = rng.normal(0, 1, (STATE_SIZE, STATE_SIZE)) * 10 ** rng.uniform(0, 8, (STATE_SIZE, 1))
        p = a @ a.T
        c = cap_variances(p, 1e6)
        assert np.array_equal(c, c.T)
        assert np.diagonal(c).max() <= 1e6 * (1 + 1e-12)
        eig = np.linalg.eigvalsh(c)
        assert eig[0] >= -1e-9 * max(1.0, eig[-1])
        corr = lambda m: m / np.sqrt(np.outer(np.diagonal(m), np.diagonal(m)))  # noqa: E731
        np.testing.assert_allclose(corr(c), corr(p), atol=1e-9)
    small = np.eye(STATE_SIZE)
    assert cap_variances(small, 1e6) is small  # nothing to cap: untouched, no copy


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_inv_spd_inverts_well_and_badly_scaled_innovations(n: int, seed: int) -> None:
    # innovation covariances as the filter builds them: H P H' + R, variances from 1e-9 to 1e6
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-4.5, 3.0, size=n)[:, None]
    s = a @ a.T + np.diag(10.0 ** rng.uniform(-9.0, 0.0, size=n))
    inv = inv_spd(s)
    # as exact as the matrix allows: the residual of S S^-1 = I within machine epsilon times S's condition
    cond = float(np.linalg.cond(s))
    assert float(np.abs(s @ inv - np.eye(n)).max()) <= 1e-13 * n * cond
    assert np.array_equal(inv, inv.T) or n > 3
