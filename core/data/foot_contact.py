"""Planted feet that stay planted: stance detection and foot pinning by leg IK.

The captured clips let a stance foot slide: the walk's right ankle moves 5-8 cm inwards
during each early stance (docs/tracker.md, session 12), which keeps the captured body
balanced over a support a simulated foot, held by friction, cannot follow. `pin_feet`
finds each foot's stance phases (ankle low and slow), holds the ankle's horizontal position
where the foot settles in that stance (the median over its second half; blended in and out
over a few frames), and re-solves each leg's seven hinges (hip 3, knee 1, ankle 3) by
Gauss-Newton so that the ankle reaches it while the foot keeps its captured world
orientation. The pelvis, the upper body and the ankle heights are left as captured.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from core.character.kinematics import forward_kinematics
from core.character.skeleton import SKELETON
from core.data.motion import Motion, linear_velocity
from core.rotations import quat_to_matrix


@dataclass(frozen=True)
class PinConfig:
    """How stance is detected and how the legs are re-solved."""

    stance_height_m: float = 0.015  # ankle within this of its lowest height in the clip [m]
    stance_speed: float = 0.6  # and moving horizontally slower than this [m/s]
    min_stance_frames: int = 3  # shorter low-and-slow runs are not a stance
    blend_frames: int = 4  # frames over which the pin fades in before and out after a stance
    rotation_weight: float = 0.3  # residual weight of the foot's rotation matrix entries
    angle_weight: float = 0.03  # residual weight on the hinges' change [1/rad]
    iterations: int = 25  # Gauss-Newton steps per frame


def leg_of(foot: str) -> tuple[int, slice]:
    """The foot's link index and its leg's seven q entries (thigh, shin, foot hinges)."""
    side = foot.removesuffix("_foot")
    names = [link.name for link in SKELETON.links]
    first = SKELETON.q_slices[names.index(f"{side}_thigh")].start
    last = SKELETON.q_slices[names.index(foot)].stop
    return names.index(foot), slice(first, last)


FEET = ("right_foot", "left_foot")


def stance_phases(height: np.ndarray, speed: np.ndarray, config: PinConfig = PinConfig()
                  ) -> list[tuple[int, int]]:
    """[start, end) frame ranges where an ankle of heights (T,) [m] and horizontal speeds
    (T,) [m/s] is planted."""
    low = (height < height.min() + config.stance_height_m) & (speed < config.stance_speed)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], low.astype(int), [0]])))
    return [(int(s), int(e)) for s, e in zip(edges[::2], edges[1::2], strict=True)
            if e - s >= config.min_stance_frames]


def horizontal_speed(path: np.ndarray, fps: float) -> np.ndarray:
    """(T,) [m/s] horizontal speed of a point's path (T, 3) [m] sampled at `fps`."""
    return np.linalg.norm(linear_velocity(path[:, :2], 1.0 / fps), axis=-1)


def pinned_ankle_path(ankle: np.ndarray, fps: float, config: PinConfig = PinConfig()
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Ankle positions (T, 3) [m] with each stance's horizontal position held where the foot
    settles, and the pin's weight (T,) in 0..1 (1 inside a stance, smoothstep ramps)."""
    speed = horizontal_speed(ankle, fps)
    weight = np.zeros(len(ankle))
    pinned_xy = ankle[:, :2].copy()
    blend, ramp = config.blend_frames, config.blend_frames + 1
    for start, end in stance_phases(ankle[:, 2], speed, config):
        settled = np.median(ankle[start + (end - start) // 2:end, :2], axis=0)
        for t in range(max(0, start - blend), min(len(ankle), end + blend)):
            w = 1.0 if start <= t < end else (1 - (start - t) / ramp if t < start
                                               else 1 - (t - end + 1) / ramp)
            w = w * w * (3 - 2 * w)
            if w > weight[t]:
                weight[t], pinned_xy[t] = w, settled
    goal = ankle.copy()
    goal[:, :2] = (1 - weight[:, None]) * ankle[:, :2] + weight[:, None] * pinned_xy
    return goal, weight


@partial(jax.jit, static_argnums=(1, 2, 3, 6))
@partial(jax.vmap, in_axes=(0, None, None, None, 0, 0, None))
def _solve_leg(q: jax.Array, foot: int, first: int, last: int, ankle_goal: jax.Array,
               foot_rot: jax.Array, config: PinConfig) -> jax.Array:
    """The leg's hinges (T, 7) [rad] for frames q (T, 35): ankle at ankle_goal (T, 3) [m], foot
    rotation as foot_rot (T, 3, 3), hinges near the captured ones. The leg is q[first:last]
    (ints: a slice cannot be a static argument); compiled once per foot and clip length."""
    leg = slice(first, last)

    def residual(hinges: jax.Array) -> jax.Array:
        pos, rot = forward_kinematics(q.at[leg].set(hinges))
        turn = quat_to_matrix(rot[foot]) - foot_rot
        return jnp.concatenate([pos[foot] - ankle_goal, config.rotation_weight * turn.ravel(),
                                config.angle_weight * (hinges - q[leg])])

    def gauss_newton(hinges: jax.Array, _) -> tuple[jax.Array, None]:
        r, jac = residual(hinges), jax.jacfwd(residual)(hinges)
        step = jnp.linalg.solve(jac.T @ jac + 1e-6 * jnp.eye(hinges.shape[0]), jac.T @ r)
        return hinges - step, None

    hinges, _ = jax.lax.scan(gauss_newton, q[leg], None, length=config.iterations)
    return hinges


def pin_feet(motion: Motion, config: PinConfig = PinConfig()) -> Motion:
    """The motion with every stance foot's ankle held in place horizontally (see module
    docstring). Link states and velocities follow from the new q by forward kinematics; q
    passes through float32 (JAX's default), the precision the simulation uses."""
    q = jnp.asarray(motion.q, jnp.float32)
    pos, rot = motion.link_pos, motion.link_rot
    for name in FEET:
        foot, leg = leg_of(name)
        goal, _ = pinned_ankle_path(pos[:, foot], motion.fps, config)
        hinges = _solve_leg(q, foot, leg.start, leg.stop, jnp.asarray(goal, jnp.float32),
                            jnp.asarray(quat_to_matrix(rot[:, foot]), jnp.float32), config)
        q = q.at[:, leg].set(hinges)
    return replace(motion, q=np.asarray(q, np.float64))
