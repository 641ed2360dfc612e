"""Unit quaternions (x, y, z, w) and rotation matrices on plain floats: the few rotations the live path needs.

The conversions follow scipy.spatial.transform.Rotation's arithmetic operation for operation (from_euler,
from_matrix, as_matrix), so they give its numbers without its import (tests/test_rotations.py compares).
A quaternion q rotates vectors as v' = q v q*; `quat_multiply(a, b)` is the rotation b first, then a.
"""

from __future__ import annotations

import math

import numpy as np

from roverd.core.filter_common import FloatArray

Quat = tuple[float, float, float, float]


def _compose(p: Quat, q: Quat) -> Quat:
    # scipy's compose_quat: p q with the vector part's cross product written first
    c0 = p[1] * q[2] - p[2] * q[1]
    c1 = p[2] * q[0] - p[0] * q[2]
    c2 = p[0] * q[1] - p[1] * q[0]
    return (
        p[3] * q[0] + q[3] * p[0] + c0,
        p[3] * q[1] + q[3] * p[1] + c1,
        p[3] * q[2] + q[3] * p[2] + c2,
        p[3] * q[3] - p[0] * q[0] - p[1] * q[1] - p[2] * q[2],
    )


def quat_about_z(angle_rad: float) -> Quat:
    """Rotation by angle_rad about z (counter-clockwise seen from +z)."""
    return (0.0, 0.0, math.sin(angle_rad / 2.0), math.cos(angle_rad / 2.0))


def quat_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    """R = Rz(yaw) Ry(pitch) Rx(roll), fixed axes (scipy's from_euler("xyz"), tf2's setRPY)."""
    qx = (math.sin(roll_rad / 2.0), 0.0, 0.0, math.cos(roll_rad / 2.0))
    qy = (0.0, math.sin(pitch_rad / 2.0), 0.0, math.cos(pitch_rad / 2.0))
    qz = (0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0))
    return _compose(qz, _compose(qy, qx))


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b: rotation b first, then a."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def quat_conjugate(q: Quat) -> Quat:
    """The inverse rotation of a unit quaternion."""
    return (-q[0], -q[1], -q[2], q[3])


def matrix_from_quat(q: Quat) -> FloatArray:
    """3x3 rotation matrix of a unit quaternion (scipy's as_matrix; no normalization)."""
    x, y, z, w = q
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([
        [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
        [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
        [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
    ])


def quat_from_matrix(m: FloatArray) -> Quat:
    """Unit quaternion of an orthonormal rotation matrix (Shepperd's method on the largest pivot, as scipy)."""
    r = [[float(m[i][j]) for j in range(3)] for i in range(3)]
    trace = r[0][0] + r[1][1] + r[2][2]
    decision = (r[0][0], r[1][1], r[2][2], trace)
    choice = decision.index(max(decision))
    q = [0.0, 0.0, 0.0, 0.0]
    if choice != 3:
        i = choice
        j = (i + 1) % 3
        k = (j + 1) % 3
        q[i] = 1 - trace + 2 * r[i][i]
        q[j] = r[j][i] + r[i][j]
        q[k] = r[k][i] + r[i][k]
        q[3] = r[k][j] - r[j][k]
    else:
        q[0] = r[2][1] - r[1][2]
        q[1] = r[0][2] - r[2][0]
        q[2] = r[1][0] - r[0][1]
        q[3] = 1 + trace
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def yaw_from_quat(q: Quat) -> float:
    """Yaw (rad, about z, ENU: 0 = x axis, CCW positive) of a unit quaternion (x, y, z, w), ZYX convention."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_normalized(q: Quat) -> Quat:
    """q scaled to unit length (scipy's from_quat does this to every quaternion it is given)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_slerp(q0: Quat, q1: Quat, f: float) -> Quat:
    """The rotation a fraction f of the way from q0 to q1 along the shorter arc (f = 0: q0, f = 1: q1)."""
    a, b = quat_normalized(q0), quat_normalized(q1)
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if dot < 0.0:  # q and -q are one rotation: go the short way
        b, dot = (-b[0], -b[1], -b[2], -b[3]), -dot
    theta = math.acos(min(dot, 1.0))
    if theta < 1e-9:
        return a
    s = math.sin(theta)
    wa, wb = math.sin((1.0 - f) * theta) / s, math.sin(f * theta) / s
    return quat_normalized(tuple(wa * x + wb * y for x, y in zip(a, b, strict=True)))  # type: ignore[arg-type]


def rotate(q: Quat, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """Vector v turned by the rotation q (normalized first, as scipy's Rotation.from_quat(q).apply(v))."""
    m = matrix_from_quat(quat_normalized(q))
    r = m @ np.asarray(v, dtype=np.float64)
    return float(r[0]), float(r[1]), float(r[2])
