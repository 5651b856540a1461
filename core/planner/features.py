"""Planner features: motion q (T, 35) <-> a heading-canonical, continuous vector per frame.

The diffusion planner does not model q itself: raw quaternions are sign-ambiguous and the
corpus's hinge angles are unwrapped in time (the shoulders of dance_a wind up to 26 rad near
their Euler gimbal lock), so the same pose has many values. Instead, per frame (F = 99):

    [0:2]    root x, y [m] in the canonical frame (the sequence starts at the origin facing
             +x), first so that a waypoint is inpainting features 0:2 (Diffuser-style)
    [2]      root height z [m]
    [3:5]    (cos, sin) of the root heading yaw in the canonical frame (`heading_angle`)
    [5:11]   root orientation with the heading removed ("tilt"), 6D (Zhou et al. 2019)
    [11:59]  the 8 spherical joints' rotations relative to their parents, 6D each
    [59:63]  the 4 revolute angles (knees, elbows) [rad], bounded by their joint ranges
    [63:99]  the 12 non-root link origins relative to the root, in the heading frame [m]
             (redundant with the above, as in HumanML3D's representation: it gives the loss
             a direct handle on where the limbs are; the root's own entry, always zero, is
             left out)

Heading as the absolute yaw (cos, sin) rather than its per-frame change (HumanML3D / MDM
use the rate): history and waypoint inpainting pin it directly, and errors in a predicted
rate would integrate into a heading drift over the 196 frames (the root position's steps
do integrate; the planner's path loss keeps that drift small, core/planner/train.py).
(cos, sin) has no wrap-around and atan2 inverts it. On frames where the body's +x axis is
near vertical (flips, rolls) any heading is ill-defined; `heading_angle` is used
anyway, as everywhere else in the project (corpus, tracker), and heading and tilt stay
consistent with each other, so the map is still exactly invertible.

The network itself may carry the root x, y as per-frame steps (`encode_root`, "steps"; the
committed planner does); these absolute features stay the common currency: inpainting targets are
written in them, the evaluator reads them, and `decode_root` brings a sample back to them.

`q_from_features` reads the root and joint part only; link positions are ignored (tracker
targets come from FK of the result, so bone lengths are always valid). Spherical joint
angles come back in Euler form (`matrix_to_euler`, the joints' own hinge orders) and are
unwrapped along time, so they are continuous but may differ from the input by whole turns:
the pose (hence FK) is the same. Everything runs on NumPy (float64 for data preparation)
and inside `jax.jit`, like `core.rotations`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import numpy as np

from core.character.kinematics import forward_kinematics, joint_quats
from core.character.skeleton import SKELETON
from core.rotations import (
    Array,
    heading_angle,
    matrix_to_euler,
    matrix_to_quat,
    quat_mul,
    quat_normalize,
    quat_rotate,
    rotation_6d,
    xp_of,
    yaw_quat,
)

# Non-root links with three hinges (their 6D rotation) and with one (its raw angle).
SPHERICAL_LINKS = tuple(i for i, link in enumerate(SKELETON.links) if link.dof == 3)
REVOLUTE_LINKS = tuple(i for i, link in enumerate(SKELETON.links) if link.dof == 1)
NUM_LINKS = SKELETON.num_links

ROOT_XY = slice(0, 2)
ROOT_Z = slice(2, 3)
HEADING = slice(3, 5)
TILT = slice(5, 11)
SPHERICAL = slice(11, 11 + 6 * len(SPHERICAL_LINKS))
REVOLUTE = slice(SPHERICAL.stop, SPHERICAL.stop + len(REVOLUTE_LINKS))
LINK_POS = slice(REVOLUTE.stop, REVOLUTE.stop + 3 * (NUM_LINKS - 1))
FEATURE_SIZE = LINK_POS.stop  # 99
# Named blocks, in order, for config.json and plots.
LAYOUT = {"root_xy": ROOT_XY, "root_z": ROOT_Z, "heading_cos_sin": HEADING, "tilt_6d": TILT,
          "spherical_6d": SPHERICAL, "revolute": REVOLUTE, "link_pos": LINK_POS}
FEATURES_VERSION = 1


def _rotate_z(xy: Array, angle: Array) -> Array:
    """Planar vectors (..., 2) turned by `angle` (...) [rad] about +z."""
    xp = xp_of(xy, angle)
    c, s = xp.cos(angle), xp.sin(angle)
    return xp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CanonicalFrame:
    """Where a canonical sequence sits in the world: origin (..., 2) [m] and yaw (...) [rad].

    world = R_z(yaw) canonical + origin for horizontal positions; headings add `yaw`. A pytree,
    so it can cross `jax.jit`; leading batch dims are allowed.
    """

    origin: Array
    yaw: Array

    @classmethod
    def identity(cls) -> CanonicalFrame:
        return cls(np.zeros(2, np.float32), np.zeros((), np.float32))

    @classmethod
    def from_root(cls, root_pos: Array, root_quat: Array) -> CanonicalFrame:
        """The frame whose origin is the root's ground point, facing the root's heading.

        root_pos (..., 3) [m] (z ignored), root_quat (..., 4) wxyz; e.g. `q[0, :3], q[0, 3:7]`.
        """
        return cls(root_pos[..., :2], heading_angle(root_quat))

    def to_world(self, q: Array) -> Array:
        """q (..., T, 35) from this canonical frame into the world (root quaternions come
        back normalised with w >= 0, the same rotation)."""
        return _transform(q, self.origin[..., None, :], self.yaw[..., None], forward=True)

    def to_canonical(self, q: Array) -> Array:
        """q (..., T, 35) from the world into this canonical frame."""
        return _transform(q, self.origin[..., None, :], self.yaw[..., None], forward=False)

    def xy_to_canonical(self, xy: Array) -> Array:
        """World ground points (..., 2) [m] in this canonical frame (e.g. a waypoint)."""
        return _rotate_z(xy - self.origin, -self.yaw)

    def xy_to_world(self, xy: Array) -> Array:
        """Canonical ground points (..., 2) [m] in the world."""
        return _rotate_z(xy, self.yaw) + self.origin


def _transform(q: Array, origin: Array, yaw: Array, forward: bool) -> Array:
    """q (..., T, 35) moved by (origin (..., 1, 2), yaw (..., 1)) or by its inverse."""
    xp = xp_of(q, origin, yaw)
    dtype = q.dtype
    if forward:
        xy = _rotate_z(q[..., :2], yaw) + origin
        quat = quat_mul(yaw_quat(yaw), q[..., 3:7])
    else:
        xy = _rotate_z(q[..., :2] - origin, -yaw)
        quat = quat_mul(yaw_quat(-yaw), q[..., 3:7])
    quat = quat_normalize(quat)
    return xp.concatenate([xy, q[..., 2:3], quat, q[..., 7:]], axis=-1).astype(dtype)


def canonicalize(q: Array) -> tuple[Array, CanonicalFrame]:
    """q (..., T, 35) moved to start at the origin facing +x, and the frame it came from.

    `frame.to_world(canonical)` gives q back (to rounding). The heading is `heading_angle` of
    the first frame's root, as the corpus uses for upright starts.
    """
    frame = CanonicalFrame.from_root(q[..., 0, 0:3], q[..., 0, 3:7])
    return frame.to_canonical(q), frame


def rotation_from_6d(d6: Array) -> Array:
    """Rotation matrices (..., 3, 3) from 6D codes (..., 6) (`rotation_6d`'s two columns),
    by Gram-Schmidt (Zhou et al. 2019); any non-degenerate pair of vectors is accepted."""
    xp = xp_of(d6)
    a, b = d6[..., 0:3], d6[..., 3:6]
    eps = 1e-8  # a network output may be (near) zero: keep the division finite
    c0 = a / xp.maximum(xp.linalg.norm(a, axis=-1, keepdims=True), eps)
    b = b - xp.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / xp.maximum(xp.linalg.norm(b, axis=-1, keepdims=True), eps)
    c2 = xp.cross(c0, c1)
    return xp.stack([c0, c1, c2], axis=-1)


def features_from_q(q: Array) -> Array:
    """Per-frame features (..., F) of q (..., 35) taken as is: canonicalize the sequence first.

    Works on any leading shape (frames are independent); the dtype follows q.
    """
    xp = xp_of(q)
    heading = heading_angle(q[..., 3:7])
    inv_heading = yaw_quat(-heading)
    tilt = quat_mul(inv_heading, q[..., 3:7])
    local = joint_quats(q)
    spherical = [rotation_6d(local[i]) for i in SPHERICAL_LINKS]
    revolute = [q[..., SKELETON.q_slices[i].start][..., None] for i in REVOLUTE_LINKS]
    pos, _ = forward_kinematics(q)
    rel = pos[..., 1:, :] - pos[..., :1, :]
    rel = quat_rotate(inv_heading[..., None, :] * xp.ones_like(rel[..., :1]), rel)
    parts = [
        q[..., 0:3],
        xp.cos(heading)[..., None],
        xp.sin(heading)[..., None],
        rotation_6d(tilt),
        *spherical,
        *revolute,
        rel.reshape(*rel.shape[:-2], 3 * (NUM_LINKS - 1)),
    ]
    return xp.concatenate(parts, axis=-1).astype(q.dtype)


def unwrap_angles(angles: Array) -> Array:
    """Angles (..., T, K) [rad] made continuous along T by whole turns (np.unwrap, in JAX too)."""
    xp = xp_of(angles)
    steps = xp.diff(angles, axis=-2)
    wrapped = (steps + math.pi) % (2 * math.pi) - math.pi
    first = angles[..., :1, :]
    return xp.concatenate([first, first + xp.cumsum(wrapped, axis=-2)], axis=-2)


def q_from_features(features: Array, unwrap: bool = True) -> Array:
    """q (..., T, 35) from features (..., T, F): root and joint part only (link positions are
    ignored). With `unwrap`, spherical hinge angles are unwrapped along T (axis -2).

    The root quaternion is normalised with w >= 0; the dtype follows `features`.
    """
    xp = xp_of(features)
    f = features
    heading = xp.arctan2(f[..., HEADING.start + 1], f[..., HEADING.start])
    tilt = matrix_to_quat(rotation_from_6d(f[..., TILT]))
    root_quat = quat_normalize(quat_mul(yaw_quat(heading), tilt))
    hinges: list[Array] = [None] * len(SKELETON.links)  # type: ignore[list-item]
    for k, i in enumerate(SPHERICAL_LINKS):
        d6 = f[..., SPHERICAL.start + 6 * k:SPHERICAL.start + 6 * (k + 1)]
        angles = matrix_to_euler(rotation_from_6d(d6), SKELETON.links[i].axes)
        hinges[i] = unwrap_angles(angles) if unwrap else angles
    for k, i in enumerate(REVOLUTE_LINKS):
        hinges[i] = f[..., REVOLUTE.start + k:REVOLUTE.start + k + 1]
    q = xp.concatenate([f[..., 0:3], root_quat, *hinges[1:]], axis=-1)
    return q.astype(features.dtype)


def align_hinges(q: Array, reference: Array) -> Array:
    """q (..., T, 35) with each hinge angle shifted by whole turns so that frame 0 is nearest
    to `reference` (..., 35) (e.g. the last frame of a history). Same poses, no 2 pi jump."""
    xp = xp_of(q, reference)
    turns = xp.round((reference[..., None, 7:] - q[..., :1, 7:]) / (2 * math.pi))
    return xp.concatenate([q[..., :7], q[..., 7:] + 2 * math.pi * turns], axis=-1)


# How the planner itself carries the root x, y (features 0:2; `encode_root`):
# "positions" as above, or "steps": per-frame displacements in the canonical frame.
ROOT_ENCODINGS = ("positions", "steps")


def _check_encoding(encoding: str) -> None:
    if encoding not in ROOT_ENCODINGS:
        raise ValueError(f"root encoding must be one of {ROOT_ENCODINGS}, got {encoding!r}")


def encode_root(features: Array, encoding: str) -> Array:
    """Features (..., T, F) with the root x, y re-encoded for the planner.

    "steps": frame t carries xy_t - xy_{t-1} [m], frame 0 its position (the origin for a
    canonical sequence), so `decode_root` (a cumulative sum) inverts it exactly. Why: with
    absolute positions (std 1.8 m over the corpus) "not moving" is a different value at
    every frame for the network to hit, and the committed positions planner stood still
    only to 0.7-0.85 m (docs/planner.md); as steps it is one value, zero, at every frame,
    as in HumanML3D's root velocities. The steps stay in the canonical frame rather than
    the heading frame so that a pinned root path is still a linear, inpaintable function
    of the features. "positions": unchanged.
    """
    _check_encoding(encoding)
    if encoding == "positions":
        return features
    xp = xp_of(features)
    xy = features[..., ROOT_XY]
    steps = xp.concatenate([xy[..., :1, :], xp.diff(xy, axis=-2)], axis=-2)
    return xp.concatenate([steps, features[..., ROOT_XY.stop:]], axis=-1)


def decode_root(features: Array, encoding: str) -> Array:
    """The inverse of `encode_root`: features (..., T, F) with absolute root x, y."""
    _check_encoding(encoding)
    if encoding == "positions":
        return features
    xp = xp_of(features)
    xy = xp.cumsum(features[..., ROOT_XY], axis=-2)
    return xp.concatenate([xy, features[..., ROOT_XY.stop:]], axis=-1)


def encode_root_known(known: Array, encoding: str) -> Array:
    """Which entries of `encode_root(features)` a mask (..., T, F) over features fixes: a
    step is known where both of its frames' positions are (frame 0: its own position)."""
    _check_encoding(encoding)
    if encoding == "positions":
        return known
    xp = xp_of(known)
    xy = known[..., ROOT_XY]
    steps = xp.concatenate([xy[..., :1, :], xy[..., 1:, :] & xy[..., :-1, :]], axis=-2)
    return xp.concatenate([steps, known[..., ROOT_XY.stop:]], axis=-1)


@dataclass(frozen=True)
class FeatureStats:
    """Per-feature normalisation, x_norm = (x - mean) / std; mean, std (F,) float32."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def from_sequences(cls, features: list[np.ndarray], std_floor: float = 1e-2) -> FeatureStats:
        """Statistics over all frames of `features` (each (T_i, F)), every frame weighted
        equally. `std_floor` (in the features' units: m, rad or unitless) keeps near-constant
        features from being blown up into noise."""
        stacked = np.concatenate(features).astype(np.float64)
        mean = stacked.mean(axis=0)
        std = np.maximum(stacked.std(axis=0), std_floor)
        return cls(mean.astype(np.float32), std.astype(np.float32))

    def normalize(self, x: Array) -> Array:
        return (x - self.mean) / self.std

    def denormalize(self, x: Array) -> Array:
        return x * self.std + self.mean

    def tensors(self) -> dict[str, np.ndarray]:
        """{"mean", "std"} for a safetensors file."""
        return {"mean": np.asarray(self.mean, np.float32), "std": np.asarray(self.std, np.float32)}

    @classmethod
    def from_tensors(cls, tensors: dict[str, np.ndarray]) -> FeatureStats:
        return cls(np.asarray(tensors["mean"], np.float32), np.asarray(tensors["std"], np.float32))
