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
from tqdm import tqdm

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


def planted_sliding(qs: list[np.ndarray]) -> dict[str, float]:
    """Per foot, the median horizontal ankle speed [m/s] over the stance frames
    (`stance_phases`) of motions q (T_i, 35) at 30 fps, pooled; NaN without any:
    `{"right_foot_planted_m_s": ..., "left_foot_planted_m_s": ...}`."""
    motions = [Motion("q", np.asarray(q, np.float64)) for q in qs]
    out = {}
    for name in FEET:
        foot, _ = leg_of(name)
        speeds = []
        for motion in motions:
            speed = horizontal_speed(motion.link_pos[:, foot], motion.fps)
            speeds += [speed[s:e] for s, e in stance_phases(motion.link_pos[:, foot, 2], speed)]
        out[f"{name}_planted_m_s"] = float(np.median(np.concatenate(speeds))) if speeds else np.nan
    return out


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


def pin_feet_many(motions: list[Motion], config: PinConfig = PinConfig(),
                  chunk_frames: int = 4096, progress: bool = True) -> list[np.ndarray]:
    """`pin_feet` for many motions at once, e.g. every pair of the text-motion corpus: q
    (T_i, 35) float32 per motion. Each motion's stances and ankle goals are found on its own
    frames; the legs are then re-solved only on the frames a pin weighs on (elsewhere the
    goal is the captured ankle and the solve would return the captured hinges), over all
    motions together in chunks of `chunk_frames` (the solve is per frame), so it compiles
    once per foot rather than once per length. Equal to `pin_feet` up to float32 rounding."""
    lengths = [m.num_frames for m in motions]
    q = np.concatenate([np.asarray(m.q, np.float32) for m in motions])
    for name in FEET:
        foot, leg = leg_of(name)
        paths = [pinned_ankle_path(m.link_pos[:, foot], m.fps, config) for m in motions]
        pinned = np.flatnonzero(np.concatenate([weight for _, weight in paths]) > 0)
        if len(pinned) == 0:
            continue
        goal = np.concatenate([goal for goal, _ in paths])[pinned].astype(np.float32)
        rot = np.concatenate([quat_to_matrix(m.link_rot[:, foot]) for m in motions]
                             )[pinned].astype(np.float32)
        # The last chunk is padded by repeating its last frame; those solutions are dropped.
        padded = -(-len(pinned) // chunk_frames) * chunk_frames
        q_in, goal, rot = (np.concatenate([a, np.repeat(a[-1:], padded - len(a), axis=0)])
                           for a in (q[pinned], goal, rot))
        hinges = [np.asarray(_solve_leg(jnp.asarray(q_in[s:s + chunk_frames]), foot,
                                        leg.start, leg.stop,
                                        jnp.asarray(goal[s:s + chunk_frames]),
                                        jnp.asarray(rot[s:s + chunk_frames]), config))
                  for s in tqdm(range(0, padded, chunk_frames), desc=f"pinning {name}",
                                disable=not progress)]
        q[pinned, leg] = np.concatenate(hinges)[:len(pinned)]
    return np.split(q, np.cumsum(lengths)[:-1])
