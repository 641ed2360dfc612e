"""core/rotations.py gives scipy's Rotation numbers, bit for bit where the live path uses them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from roverd.core.rotations import (
    matrix_from_quat,
    quat_about_z,
    quat_conjugate,
    quat_from_matrix,
    quat_from_rpy,
    quat_multiply,
    quat_slerp,
    rotate,
    yaw_from_quat,
)

ANGLE = st.floats(-2.0 * math.pi, 2.0 * math.pi)
RPY = st.tuples(ANGLE, ANGLE, ANGLE)


@settings(max_examples=500, deadline=None)
@given(RPY)
def test_rpy_matrix_and_inverse_equal_scipy_bit_for_bit(rpy: tuple[float, float, float]) -> None:
    ref = Rotation.from_euler("xyz", rpy)
    q = quat_from_rpy(*rpy)
    assert np.array_equal(np.array(q), ref.as_quat())
    assert np.array_equal(matrix_from_quat(q), ref.as_matrix())
    assert np.array_equal(np.array(quat_conjugate(q)), ref.inv().as_quat())


@settings(max_examples=500, deadline=None)
@given(RPY)
def test_quaternion_of_a_matrix_equals_scipy_bit_for_bit(rpy: tuple[float, float, float]) -> None:
    m = Rotation.from_euler("xyz", rpy).as_matrix()
    assert np.array_equal(np.array(quat_from_matrix(m)), Rotation.from_matrix(m).as_quat())


@settings(max_examples=200, deadline=None)
@given(ANGLE)
def test_rotation_about_z_equals_scipy(angle: float) -> None:
    assert np.array_equal(np.array(quat_about_z(angle)), Rotation.from_euler("z", angle).as_quat())


@settings(max_examples=300, deadline=None)
@given(RPY, RPY)
def test_product_is_the_composition(a: tuple[float, float, float], b: tuple[float, float, float]) -> None:
    # a * b rotates by b first, then a (scipy: Rotation a * Rotation b), up to the quaternion's sign
    ours = np.array(quat_multiply(quat_from_rpy(*a), quat_from_rpy(*b)))
    ref = (Rotation.from_euler("xyz", a) * Rotation.from_euler("xyz", b)).as_quat()
    assert min(np.abs(ours - ref).max(), np.abs(ours + ref).max()) <= 1e-14


@settings(max_examples=300, deadline=None)
@given(RPY)
def test_yaw_is_scipys_zyx_yaw(rpy: tuple[float, float, float]) -> None:
    q = Rotation.from_euler("xyz", rpy).as_quat()
    yaw_ref = Rotation.from_quat(q).as_euler("ZYX")[0]
    cos_pitch = math.cos(Rotation.from_quat(q).as_euler("ZYX")[1])
    if abs(cos_pitch) > 1e-3:  # away from gimbal lock, where yaw is ill-defined
        assert math.remainder(yaw_from_quat(tuple(q)) - yaw_ref, math.tau) == pytest.approx(0.0, abs=1e-9)


def test_known_rotations() -> None:
    # a quarter turn about z takes x to y; the default phone mount (yaw -90 deg) takes phone y to base x
    assert matrix_from_quat(quat_about_z(math.pi / 2)) @ np.array([1.0, 0.0, 0.0]) == pytest.approx([0, 1, 0])
    assert matrix_from_quat(quat_from_rpy(0.0, 0.0, -math.pi / 2)) @ np.array([0, 1.0, 0]) == pytest.approx(
        [1, 0, 0])
    assert yaw_from_quat(quat_about_z(2.5)) == pytest.approx(2.5, abs=1e-15)


_quat = st.tuples(*[st.floats(-1.0, 1.0) for _ in range(4)]).filter(lambda q: sum(c * c for c in q) > 0.01)


@settings(max_examples=200, deadline=None)
@given(_quat, _quat, st.floats(0.0, 1.0))
def test_slerp_equals_scipys_slerp(q0: tuple[float, float, float, float], q1: tuple[float, float, float, float],
                                   f: float) -> None:
    from scipy.spatial.transform import Slerp

    ours = Rotation.from_quat(quat_slerp(q0, q1, f))
    theirs = Slerp([0.0, 1.0], Rotation.from_quat([q0, q1]))([f])[0]
    assert (ours.inv() * theirs).magnitude() < 1e-7


@settings(max_examples=200, deadline=None)
@given(_quat, st.tuples(*[st.floats(-100.0, 100.0) for _ in range(3)]))
def test_rotate_equals_scipys_apply(q: tuple[float, float, float, float], v: tuple[float, float, float]) -> None:
    assert np.allclose(rotate(q, v), Rotation.from_quat(q).apply(v), rtol=0, atol=1e-9)
