"""A kinematic motion at a fixed frame rate, and what follows from it by forward kinematics.

Velocities come from finite differences of world positions and rotations (central inside,
one-sided at the ends), never from joint offsets, so every link's velocity is consistent with
its trajectory (a pitfall of the public InsActor code, see REFERENCE.md).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from core.character.kinematics import collider_z_extent, forward_kinematics
from core.character.skeleton import SKELETON
from core.rotations import quat_conj, quat_mul, quat_rotate, quat_to_rotvec


def angular_velocity(rot: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocities (T, ..., 3) [rad/s] of rotations (T, ..., 4) at step dt."""
    if len(rot) < 2:
        return np.zeros((*rot.shape[:-1], 3))
    ahead = np.concatenate([rot[1:2], rot[2:], rot[-1:]])
    behind = np.concatenate([rot[:1], rot[:-2], rot[-2:-1]])
    span = np.full(len(rot), 2.0 * dt)
    span[0] = span[-1] = dt
    delta = quat_to_rotvec(quat_mul(ahead, quat_conj(behind)))
    return delta / span.reshape((-1,) + (1,) * (delta.ndim - 1))


def linear_velocity(x: np.ndarray, dt: float) -> np.ndarray:
    """Time derivative (T, ...) of x (T, ...) by finite differences."""
    if len(x) < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=0)


@dataclass(frozen=True)
class Motion:
    """Joint-angle trajectory q (T, 35) at `fps`; link states are derived on first use."""

    name: str
    q: np.ndarray  # (T, 35) [m, rad]: root pos, root quat wxyz, 28 hinge angles
    loop: bool = False  # one cycle of a periodic motion
    fps: float = 30.0

    @property
    def num_frames(self) -> int:
        return len(self.q)

    @property
    def duration(self) -> float:
        """[s] from the first frame to the last."""
        return (self.num_frames - 1) / self.fps

    @cached_property
    def _fk(self) -> tuple[np.ndarray, np.ndarray]:
        return forward_kinematics(self.q)

    @property
    def link_pos(self) -> np.ndarray:
        """(T, 13, 3) [m] link origins in the world."""
        return self._fk[0]

    @property
    def link_rot(self) -> np.ndarray:
        """(T, 13, 4) wxyz link rotations in the world."""
        return self._fk[1]

    @cached_property
    def link_vel(self) -> np.ndarray:
        """(T, 13, 3) [m/s] link origin velocities in the world."""
        return linear_velocity(self.link_pos, 1.0 / self.fps)

    @cached_property
    def link_ang_vel(self) -> np.ndarray:
        """(T, 13, 3) [rad/s] link angular velocities in the world frame."""
        return angular_velocity(self.link_rot, 1.0 / self.fps)

    @cached_property
    def qd(self) -> np.ndarray:
        """(T, 34) generalized velocities as MuJoCo / Brax define them: root linear velocity
        (world), root angular velocity (root frame), hinge rates."""
        root_ang_local = quat_rotate(quat_conj(self.q[:, 3:7]), self.link_ang_vel[:, 0])
        hinge_rates = linear_velocity(self.q[:, 7:], 1.0 / self.fps)
        return np.concatenate([self.link_vel[:, 0], root_ang_local, hinge_rates], axis=1)

    @cached_property
    def lowest_point(self) -> np.ndarray:
        """(T,) [m] the lowest point of any collision shape, per frame."""
        low, _ = collider_z_extent(self.link_pos, self.link_rot)
        return low.min(axis=-1)

    def mirrored(self, name: str | None = None) -> Motion:
        """The left/right mirror image (reflection through the x-z plane)."""
        perm, sign = SKELETON.q_mirror
        return replace(self, name=name or f"{self.name}_mirror", q=self.q[:, perm] * sign)

    def raised(self, dz: float) -> Motion:
        """The same motion moved up by dz [m]."""
        q = self.q.copy()
        q[:, 2] += dz
        return replace(self, q=q)

    def grounded(self) -> Motion:
        """Moved vertically so the lowest collider point over the whole motion is at z = 0."""
        return self.raised(-float(self.lowest_point.min()))
