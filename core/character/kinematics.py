"""Forward kinematics of the humanoid: q (..., 35) -> link world frames, in NumPy or JAX.

Each link's frame sits at its joint (MuJoCo's body frame, no extra rotation), so
    R_link = R_parent * R_a1(t1) * R_a2(t2) * R_a3(t3)     (the link's hinges, in order)
    p_link = p_parent + R_parent * offset
The same code runs on NumPy float64 (building the motion library) and inside `jax.jit`.
"""

from __future__ import annotations

import numpy as np

from core.character.skeleton import SKELETON, Skeleton
from core.rotations import Array, axis_angle_to_quat, quat_mul, quat_rotate, xp_of


def joint_quats(q: Array, skeleton: Skeleton = SKELETON) -> list[Array]:
    """Per link, its rotation relative to its parent, (..., 4) each (the root's is world)."""
    xp = xp_of(q)
    out = []
    for link, sl in zip(skeleton.links, skeleton.q_slices, strict=False):
        if link.axes == "free":
            out.append(q[..., 3:7])
            continue
        rot = None
        for k, axis in enumerate(link.hinge_axes):
            qk = axis_angle_to_quat(xp.asarray(axis, dtype=q.dtype), q[..., sl.start + k])
            rot = qk if rot is None else quat_mul(rot, qk)
        out.append(rot)
    return out


def forward_kinematics(q: Array, skeleton: Skeleton = SKELETON) -> tuple[Array, Array]:
    """Link world positions (..., 13, 3) [m] and rotations (..., 13, 4) wxyz from q (..., 35)."""
    xp = xp_of(q)
    local = joint_quats(q, skeleton)
    pos: list[Array] = []
    rot: list[Array] = []
    for i, parent in enumerate(skeleton.parents):
        if parent < 0:
            pos.append(q[..., 0:3])
            rot.append(local[i])
            continue
        offset = xp.asarray(skeleton.offsets[i], dtype=q.dtype) * xp.ones_like(q[..., :3])
        pos.append(pos[parent] + quat_rotate(rot[parent], offset))
        rot.append(quat_mul(rot[parent], local[i]))
    return xp.stack(pos, axis=-2), xp.stack(rot, axis=-2)


def _geom_local_points(skeleton: Skeleton) -> list[np.ndarray]:
    """Per link, points (n, 3) in the link frame whose z-extent bounds the link's shapes,
    plus a matching radius (n,) to subtract/add: sphere centres, capsule ends, box corners."""
    out = []
    for link in skeleton.links:
        pts, radii = [], []
        for g in link.geoms:
            c = np.array(g.pos)
            if g.kind == "sphere":
                pts.append(c), radii.append(g.size[0])
            elif g.kind == "capsule":
                r, half = g.size
                pts += [c + np.array([0.0, 0.0, half]), c - np.array([0.0, 0.0, half])]
                radii += [r, r]
            else:
                signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
                pts += list(c + signs * np.array(g.size))
                radii += [0.0] * 8
        out.append(np.column_stack([np.array(pts), np.array(radii)]))
    return out


def _collider_points_by_link(pos: Array, rot: Array, skeleton: Skeleton):
    """Per link, the world points (..., n, 3) [m] of `_geom_local_points` and their radii
    (n,) [m], given link frames."""
    xp = xp_of(pos, rot)
    for i, local in enumerate(_geom_local_points(skeleton)):
        pts = xp.asarray(local[:, :3], dtype=pos.dtype)
        radius = xp.asarray(local[:, 3], dtype=pos.dtype)
        r = rot[..., i : i + 1, :] * xp.ones((*pts.shape[:1], 1), dtype=pos.dtype)
        yield pos[..., i : i + 1, :] + quat_rotate(r, pts * xp.ones_like(r[..., :3])), radius


def collider_z_extent(pos: Array, rot: Array, skeleton: Skeleton = SKELETON) -> tuple[Array, Array]:
    """Lowest and highest z (..., 13) [m] of each link's collision shapes, given link frames."""
    xp = xp_of(pos, rot)
    lows, highs = [], []
    for world, radius in _collider_points_by_link(pos, rot, skeleton):
        lows.append(xp.min(world[..., 2] - radius, axis=-1))
        highs.append(xp.max(world[..., 2] + radius, axis=-1))
    return xp.stack(lows, axis=-1), xp.stack(highs, axis=-1)


def collider_low_points(pos: Array, rot: Array, skeleton: Skeleton = SKELETON) -> Array:
    """(..., P, 3) [m] the points of the collision shapes that can touch the floor first:
    each sphere's and capsule end's bottom (its centre lowered by its radius), every box
    corner; P is fixed by the skeleton."""
    xp = xp_of(pos, rot)
    down = xp.asarray([0.0, 0.0, 1.0], dtype=pos.dtype)
    return xp.concatenate([world - radius[:, None] * down for world, radius
                           in _collider_points_by_link(pos, rot, skeleton)], axis=-2)
