"""What the skill CVAE sees: link states in the current simulated root's heading frame.

Following the paper (and its public code), both the current simulated state and the next
target state are expressed in the frame of the *simulated* root with its horizontal
position and heading (yaw) removed: heights stay absolute, everything else is relative.
Per link: position (3), 6D rotation (6), linear velocity (3), angular velocity (3) = 15;
13 links -> 195 numbers per state.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from core.character.skeleton import SKELETON
from core.rotations import heading_angle, quat_conj, quat_mul, quat_rotate, rotation_6d, yaw_quat

STATE_SIZE = SKELETON.num_links * 15  # 195


class LinkState(NamedTuple):
    """World-frame link states of one character (leading batch / time dims allowed)."""

    pos: jax.Array  # (..., 13, 3) [m] link origins
    rot: jax.Array  # (..., 13, 4) wxyz
    vel: jax.Array  # (..., 13, 3) [m/s] link origin velocities
    ang: jax.Array  # (..., 13, 3) [rad/s]


def heading_frame(root_pos: jax.Array, root_rot: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Origin (..., 3) (root x, y; z = 0) and inverse-heading quaternion (..., 4)."""
    origin = root_pos * jnp.array([1.0, 1.0, 0.0])
    return origin, quat_conj(yaw_quat(heading_angle(root_rot)))


def to_frame(state: LinkState, origin: jax.Array, inv_heading: jax.Array) -> jax.Array:
    """Flattened (..., 195) features of `state` in the frame (origin, heading)."""
    q = jnp.broadcast_to(inv_heading[..., None, :], state.rot.shape)
    pos = quat_rotate(q, state.pos - origin[..., None, :])
    rot = rotation_6d(quat_mul(q, state.rot))
    vel = quat_rotate(q, state.vel)
    ang = quat_rotate(q, state.ang)
    features = jnp.concatenate([pos, rot, vel, ang], axis=-1)
    return features.reshape(*features.shape[:-2], STATE_SIZE)


def observe(sim: LinkState, target: LinkState) -> tuple[jax.Array, jax.Array]:
    """(sim features (..., 195), target features (..., 195)), both in the simulated root's
    heading frame."""
    origin, inv_heading = heading_frame(sim.pos[..., 0, :], sim.rot[..., 0, :])
    return to_frame(sim, origin, inv_heading), to_frame(target, origin, inv_heading)
