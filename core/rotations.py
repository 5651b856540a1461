"""Rotation maths shared by the data pipeline (NumPy, float64) and the simulator (JAX).

Every function dispatches on its inputs: NumPy arrays in, NumPy out; JAX arrays in, JAX out,
so the same code builds the motion library offline and runs inside `jit`.
Conventions: quaternions are (..., 4) in w, x, y, z order; rotation matrices (..., 3, 3)
act on column vectors; angles in radians.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = np.ndarray | jax.Array

# Axis letter -> index, for Euler orders written like "YZX".
AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def xp_of(*arrays: Array):
    """The array module (numpy or jax.numpy) matching the inputs."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product a * b, (..., 4)."""
    xp = xp_of(a, b)
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return xp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: Array) -> Array:
    """Conjugate (the inverse of a unit quaternion), (..., 4)."""
    xp = xp_of(q)
    return q * xp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: Array) -> Array:
    """Unit quaternion with a non-negative w (one of the two signs, fixed), (..., 4)."""
    xp = xp_of(q)
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    return xp.where(q[..., :1] < 0, -q, q)


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    xp = xp_of(q, v)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def axis_angle_to_quat(axis: Array, angle: Array) -> Array:
    """Quaternion rotating by `angle` (...) about unit `axis` (..., 3)."""
    xp = xp_of(axis, angle)
    half = 0.5 * xp.asarray(angle)[..., None]
    return xp.concatenate([xp.cos(half), xp.sin(half) * axis], axis=-1)


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4)."""
    xp = xp_of(q)
    w, x, y, z = (q[..., i] for i in range(4))
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(m: Array) -> Array:
    """Unit quaternions (..., 4), w >= 0, from rotation matrices (..., 3, 3).

    Uses the largest of the four candidate denominators so it is accurate for every
    rotation, including half turns.
    """
    xp = xp_of(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    candidates = xp.stack(
        [
            xp.stack([1 + m00 + m11 + m22, m[..., 2, 1] - m[..., 1, 2],
                      m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            xp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                      m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            xp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                      1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], -1),
            xp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                      m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4); candidate k has component k equal to 4 * q_k^2
    diag = xp.stack([candidates[..., k, k] for k in range(4)], axis=-1)
    best = xp.argmax(diag, axis=-1)
    chosen = xp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(chosen)


def quat_slerp(a: Array, b: Array, t: Array) -> Array:
    """Spherical interpolation from a to b at fraction t (...), along the shorter arc."""
    xp = xp_of(a, b, t)
    t = xp.asarray(t)[..., None]
    dot = xp.sum(a * b, axis=-1, keepdims=True)
    b = xp.where(dot < 0, -b, b)
    dot = xp.abs(dot)
    theta = xp.arccos(xp.clip(dot, -1.0, 1.0))
    sin_theta = xp.sin(theta)
    # Nearly equal quaternions: fall back to linear interpolation (the limit of slerp).
    near = sin_theta < 1e-6
    safe = xp.where(near, 1.0, sin_theta)
    wa = xp.where(near, 1.0 - t, xp.sin((1.0 - t) * theta) / safe)
    wb = xp.where(near, t, xp.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


def quat_to_rotvec(q: Array) -> Array:
    """Rotation vectors (axis * angle, angle in [0, pi]) from unit quaternions, (..., 3)."""
    xp = xp_of(q)
    q = quat_normalize(q)
    sin_half = xp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * xp.arctan2(sin_half, q[..., :1])
    # angle / sin(angle / 2) -> 2 as the angle -> 0.
    scale = xp.where(sin_half > 1e-9, angle / xp.where(sin_half > 1e-9, sin_half, 1.0), 2.0)
    return q[..., 1:] * scale


def rotation_6d(q: Array) -> Array:
    """Continuous 6D rotation code (first two columns of the matrix), (..., 6)."""
    m = quat_to_matrix(q)
    xp = xp_of(q)
    return xp.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def heading_angle(q: Array) -> Array:
    """Yaw (...) [rad] of the body's +x axis projected on the ground plane."""
    xp = xp_of(q)
    w, x, y, z = (q[..., i] for i in range(4))
    # First column of the rotation matrix: where the body's +x axis points in the world.
    return xp.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def yaw_quat(yaw: Array) -> Array:
    """Quaternion for a rotation of `yaw` (...) about +z, (..., 4)."""
    xp = xp_of(yaw)
    yaw = xp.asarray(yaw)
    zeros = xp.zeros_like(yaw)
    return xp.stack([xp.cos(0.5 * yaw), zeros, zeros, xp.sin(0.5 * yaw)], axis=-1)


def euler_to_quat(angles: Array, order: str) -> Array:
    """Quaternion of intrinsic rotations R_a(t0) R_b(t1) R_c(t2) for order "abc", (..., 4).

    This is what three hinge joints stacked in one MuJoCo body produce when their axes are
    the body's a, b and c axes, listed in that order.
    """
    xp = xp_of(angles)
    eye = np.eye(3)
    out = None
    for k, letter in enumerate(order):
        qk = axis_angle_to_quat(xp.asarray(eye[AXIS_INDEX[letter]], dtype=angles.dtype),
                                angles[..., k])
        out = qk if out is None else quat_mul(out, qk)
    return out


def matrix_to_euler(m: Array, order: str) -> Array:
    """Inverse of `euler_to_quat` on matrices: angles (..., 3) for intrinsic order "abc".

    The middle angle lies in [-pi/2, pi/2]; the outer two in (-pi, pi]. Exact except at the
    gimbal lock (middle angle = +-pi/2), which the chosen orders keep away from.
    """
    xp = xp_of(m)
    i, j, k = (AXIS_INDEX[c] for c in order)
    # +1 for cyclic orders (XYZ, YZX, ZXY), -1 for the others.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    middle = xp.arcsin(xp.clip(sign * m[..., i, k], -1.0, 1.0))
    first = xp.arctan2(-sign * m[..., j, k], m[..., k, k])
    last = xp.arctan2(-sign * m[..., i, j], m[..., i, i])
    return xp.stack([first, middle, last], axis=-1)
