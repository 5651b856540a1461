"""Rotation maths against SciPy and closed forms, in NumPy and under JAX."""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.rotations import (
    euler_to_quat,
    heading_angle,
    matrix_to_euler,
    matrix_to_quat,
    quat_mul,
    quat_rotate,
    quat_slerp,
    quat_to_matrix,
    quat_to_rotvec,
    yaw_quat,
)

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]


def random_quats(n: int, seed: int = 0) -> np.ndarray:
    xyzw = Rotation.random(n, random_state=seed).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)


def test_matrix_matches_scipy():
    q = random_quats(200)
    expected = Rotation.from_quat(np.roll(q, -1, axis=1)).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(q), expected, atol=1e-12)


def test_matrix_to_quat_round_trip_including_half_turns():
    q = random_quats(200)
    half_turns = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0]], float)
    q = np.concatenate([q, half_turns])
    back = matrix_to_quat(quat_to_matrix(q))
    # Same rotation: q and -q are equivalent.
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_decomposition_inverts_composition(order: str):
    rng = np.random.default_rng(1)
    angles = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(500, 3))
    q = euler_to_quat(angles, order)
    np.testing.assert_allclose(matrix_to_euler(quat_to_matrix(q), order), angles, atol=1e-9)
    # Intrinsic order "abc" is SciPy's upper-case convention.
    scipy_q = Rotation.from_euler(order, angles).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(np.roll(scipy_q, 1, axis=1) * q, axis=1)), 1.0,
                               atol=1e-12)


def test_rotate_matches_matrix_and_runs_in_jax():
    q, v = random_quats(50), np.random.default_rng(2).normal(size=(50, 3))
    expected = np.einsum("nij,nj->ni", quat_to_matrix(q), v)
    np.testing.assert_allclose(quat_rotate(q, v), expected, atol=1e-12)
    out = quat_rotate(jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32))
    np.testing.assert_allclose(np.asarray(out), expected, atol=1e-5)


def test_slerp_is_constant_speed_on_the_shorter_arc():
    a = yaw_quat(np.array(0.0))
    b = -yaw_quat(np.array(1.0))  # the same rotation as +yaw_quat(1.0), other sign
    for t in (0.0, 0.25, 0.5, 1.0):
        assert heading_angle(quat_slerp(a, b, np.array(t))) == pytest.approx(t, abs=1e-12)


def test_rotvec_of_product_adds_angles_about_one_axis():
    axis_angle = quat_to_rotvec(quat_mul(yaw_quat(np.array(0.3)), yaw_quat(np.array(0.4))))
    np.testing.assert_allclose(axis_angle, [0, 0, 0.7], atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(np.array([1.0, 0, 0, 0])), 0.0)
