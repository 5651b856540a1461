"""The humanoid's skeleton table: the single source of truth for links, joints and gains.

The character is DeepMimic's humanoid3d (as shipped in `pybullet_data/humanoid/humanoid.urdf`)
at the 0.25 scale pybullet's DeepMimic environment loads it with, turned from +Y up to +Z up:
    (x, y, z)_urdf  ->  0.25 * (x, -z, y)
so the character faces +x, its left is +y and up is +z. The MJCF (`humanoid.xml`) is generated
from this table by `core.character.mjcf`, and every other module reads sizes and indices here.

Link order is MuJoCo's depth-first body order, so our q / qd vectors are MuJoCo's (and
Brax's) qpos / qvel:  q = [root pos (3), root quat wxyz (4), 28 hinge angles] (35),
qd = [root linear vel (3), root angular vel (3), 28 hinge velocities] (34).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

URDF_SCALE = 0.25


def from_urdf(x: float, y: float, z: float) -> tuple[float, float, float]:
    """A URDF (y-up, 4x size) point or extent in our frame [m]."""
    s = URDF_SCALE
    return (s * x, -s * z, s * y)


@dataclass(frozen=True)
class Geom:
    """One collision shape, rigidly attached to a link; its mass is spread uniformly."""

    kind: str  # "sphere", "capsule" (axis along the link's z) or "box"
    pos: tuple[float, float, float]  # centre in the link frame [m]
    size: tuple[float, ...]  # sphere (radius,); capsule (radius, half length); box half extents [m]
    mass: float  # [kg]; inertia follows from the shape (MuJoCo computes it)


@dataclass(frozen=True)
class Link:
    """A rigid body and the joint that connects it to its parent."""

    name: str
    parent: str | None  # None for the root (free joint)
    offset: tuple[float, float, float]  # joint origin in the parent's frame [m]
    axes: str  # "free"; or hinge axes in order, e.g. "YZX" (a spherical joint), "-Y" (a knee)
    geoms: tuple[Geom, ...]
    kp: float = 0.0  # PD stiffness [N m / rad] (DeepMimic's value for this joint)
    kd: float = 0.0  # PD damping [N m s / rad], applied as joint damping (see mjcf.py)
    torque_limit: float = 0.0  # |torque| bound per hinge [N m] (DeepMimic's TorqueLim)
    joint_range: tuple[float, float] | None = None  # hinge limits [rad], knees and elbows only
    source_joint: str = ""  # joint name in DeepMimic's URDF and clips

    @property
    def hinge_axes(self) -> tuple[np.ndarray, ...]:
        """Unit axes (3,) of this link's hinges in the link frame, in joint order."""
        if self.axes == "free":
            return ()
        sign = -1.0 if self.axes.startswith("-") else 1.0
        letters = self.axes.lstrip("-")
        return tuple(sign * np.eye(3)["XYZ".index(c)] for c in letters)

    @property
    def dof(self) -> int:
        """Number of hinge angles (0 for the free root)."""
        return len(self.hinge_axes)


def _sphere(x: float, y: float, z: float, radius: float, mass: float) -> Geom:
    return Geom("sphere", from_urdf(x, y, z), (URDF_SCALE * radius,), mass)


def _capsule(y_centre: float, length: float, radius: float, mass: float) -> Geom:
    # URDF capsules here are rotated to lie along the bone (the URDF y axis, our z);
    # "length" is the distance between the two hemisphere centres.
    return Geom("capsule", from_urdf(0, y_centre, 0),
                (URDF_SCALE * radius, URDF_SCALE * length / 2), mass)


def _foot() -> Geom:
    # URDF box 0.708 x 0.220 x 0.360 (x forward, y up, z lateral) centred at (0.18, -0.09, 0).
    half = (URDF_SCALE * 0.708 / 2, URDF_SCALE * 0.360 / 2, URDF_SCALE * 0.220 / 2)
    return Geom("box", from_urdf(0.18, -0.09, 0), half, 1.0)


def _arm(side: str, lateral: float) -> tuple[Link, Link]:
    upper = Link(f"{side}_upper_arm", "chest", from_urdf(-0.0962, 0.974, lateral), "XZY",
                 (_capsule(-0.56, 0.72, 0.18, 1.5),), kp=400, kd=40, torque_limit=100,
                 source_joint=f"{side}_shoulder")
    # The wrist is a fixed joint in the URDF: the hand sphere is fused into the forearm.
    fore = Link(f"{side}_forearm", f"{side}_upper_arm", from_urdf(0, -1.099152, 0), "-Y",
                (_capsule(-0.48, 0.54, 0.16, 1.0), _sphere(0, -1.035788, 0, 0.16, 0.5)),
                kp=300, kd=30, torque_limit=60, joint_range=(-0.1, 3.1),
                source_joint=f"{side}_elbow")
    return upper, fore


def _leg(side: str, lateral: float) -> tuple[Link, Link, Link]:
    thigh = Link(f"{side}_thigh", "pelvis", from_urdf(0, 0, lateral), "YZX",
                 (_capsule(-0.84, 1.2, 0.22, 4.5),), kp=500, kd=50, torque_limit=200,
                 source_joint=f"{side}_hip")
    shin = Link(f"{side}_shin", f"{side}_thigh", from_urdf(0, -1.686184, 0), "-Y",
                (_capsule(-0.8, 1.24, 0.2, 3.0),), kp=500, kd=50, torque_limit=150,
                joint_range=(-3.1, 0.3), source_joint=f"{side}_knee")
    foot = Link(f"{side}_foot", f"{side}_shin", from_urdf(0, -1.63948, 0), "ZXY",
                (_foot(),), kp=400, kd=40, torque_limit=90, source_joint=f"{side}_ankle")
    return thigh, shin, foot


# Hinge orders of the spherical joints: for each joint, the order (same on both sides, so
# mirroring maps angles to angles) whose middle angle stays furthest from the +-90 deg gimbal
# lock over the whole motion library (see `core.data.retarget.middle_angle_extent`).
# Knee and elbow ranges: the URDF allows [-pi, 0] / [0, pi]; the clips hyperextend the knee
# by up to 0.22 rad, so the limits sit just past the data, stopping only impossible bends.
LINKS: tuple[Link, ...] = (
    Link("pelvis", None, (0.0, 0.0, 0.0), "free", (_sphere(0, 0.28, 0, 0.36, 6.0),),
         source_joint="root"),
    Link("chest", "pelvis", from_urdf(0, 0.944604, 0), "YZX",
         (_sphere(0, 0.48, 0, 0.44, 14.0),), kp=1000, kd=100, torque_limit=200,
         source_joint="chest"),
    Link("head", "chest", from_urdf(0, 0.895576, 0), "ZXY",
         (_sphere(0, 0.7, 0, 0.41, 2.0),), kp=100, kd=10, torque_limit=50,
         source_joint="neck"),
    *_arm("right", 0.73244),
    *_arm("left", -0.73244),
    *_leg("right", 0.339548),
    *_leg("left", -0.339548),
)


@dataclass(frozen=True)
class Skeleton:
    """Indices derived from `LINKS`: where each link's angles live in q, qd and the actions."""

    links: tuple[Link, ...] = LINKS

    @cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(link.name for link in self.links)

    @cached_property
    def parents(self) -> tuple[int, ...]:
        """Parent link index per link (-1 for the root)."""
        return tuple(-1 if k.parent is None else self.names.index(k.parent) for k in self.links)

    @cached_property
    def offsets(self) -> np.ndarray:
        """(13, 3) [m] joint origins in the parent frames."""
        return np.array([link.offset for link in self.links])

    @property
    def num_links(self) -> int:
        return len(self.links)

    @cached_property
    def q_slices(self) -> tuple[slice, ...]:
        """Per link, its hinge angles in q (the root's slice is empty)."""
        out, start = [], 7
        for link in self.links:
            out.append(slice(start, start + link.dof))
            start += link.dof
        return tuple(out)

    @property
    def q_size(self) -> int:
        return 7 + sum(link.dof for link in self.links)

    @property
    def qd_size(self) -> int:
        return self.q_size - 1

    @property
    def act_size(self) -> int:
        """One PD actuator per hinge."""
        return self.q_size - 7

    @cached_property
    def total_mass(self) -> float:
        return float(sum(g.mass for link in self.links for g in link.geoms))

    def index(self, name: str) -> int:
        return self.names.index(name)

    @cached_property
    def mirror_links(self) -> tuple[int, ...]:
        """Per link, the index of its left/right counterpart (itself on the midline)."""
        def swap(name: str) -> str:
            for a, b in (("left_", "right_"), ("right_", "left_")):
                if name.startswith(a):
                    return b + name[len(a):]
            return name
        return tuple(self.index(swap(n)) for n in self.names)

    @cached_property
    def left_right_pairs(self) -> tuple[tuple[int, int], ...]:
        """(left, right) link index pairs."""
        return tuple((i, j) for i, j in enumerate(self.mirror_links)
                     if self.names[i].startswith("left_"))

    @cached_property
    def hinge_gains(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per hinge (28,): kp [N m/rad], kd [N m s/rad], torque limit [N m]."""
        rows = [(k.kp, k.kd, k.torque_limit) for k in self.links for _ in range(k.dof)]
        kp, kd, lim = np.array(rows).T
        return kp, kd, lim

    @cached_property
    def q_mirror(self) -> tuple[np.ndarray, np.ndarray]:
        """(permutation, sign) with mirrored_q = sign * q[permutation], a reflection y -> -y.

        Reflecting the world in the sagittal plane swaps left and right links; an angle about
        a hinge along +-x or +-z changes sign, one about +-y keeps it. Root: y -> -y, and the
        quaternion (w, x, y, z) -> (w, -x, y, -z).
        """
        perm = list(range(7))
        sign = [1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0]
        for i, link in enumerate(self.links):
            partner = self.q_slices[self.mirror_links[i]]
            perm.extend(range(partner.start, partner.stop))
            sign.extend(1.0 if abs(axis[1]) == 1.0 else -1.0 for axis in link.hinge_axes)
        return np.array(perm), np.array(sign)


SKELETON = Skeleton()
