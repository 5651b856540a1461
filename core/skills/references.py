"""Reference motions for the tracker, as flat arrays the training loop can index in JAX.

Every library clip (mirrored ones included) is laid end to end: looping clips extended to
`loop_seconds`, one-shot clips as they are; optionally followed by plans the planner made
(`load_plans`, written by core/actor/collect_plans.py). A window of `length` frames starting
at a valid index never crosses into the next clip.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from core.data.library import MotionLibrary
from core.data.motion import Motion
from core.easing import eased_clock
from core.rotations import quat_slerp
from core.skills.balance import FOOT, STANCE_FOOT_HEIGHT
from core.skills.observation import LinkState
from core.skills.tracker import Normalizer, reference_target, sim_features


class ReferenceBank(NamedTuple):
    """Concatenated reference frames (N = all frames of all clips)."""

    q: jax.Array  # (N, 35)
    qd: jax.Array  # (N, 34)
    links: LinkState  # (N, 13, ...) world-frame link states
    clip_id: jax.Array  # (N,) int32, index into `names`
    names: tuple[str, ...]  # library clips first, then any plans
    num_library_clips: int  # names[:num_library_clips] are library clips

    def window(self, start: jax.Array, length: int) -> tuple[jax.Array, jax.Array, LinkState]:
        """q (length, 35), qd (length, 34) and link states of frames start .. start+length-1."""
        idx = start + jnp.arange(length)
        return self.q[idx], self.qd[idx], jax.tree.map(lambda x: x[idx], self.links)

    def slowed_window(self, start: jax.Array, length: int, start_rate: jax.Array,
                      ramp_frames: int) -> tuple[jax.Array, jax.Array, LinkState]:
        """`window` re-timed: its clock runs at `start_rate` (0..1) at frame `start` and
        speeds up to 1 by a smoothstep over `ramp_frames` steps (`core.easing.eased_clock`,
        as `core.actor.targets.retime_from` re-times a plan). Positions and rotations are
        interpolated between the window's frames (rotations by slerp), velocities
        interpolated and scaled by the clock's rate. The clock covers at most the window,
        so its last frames are reached only at rate 1; start_rate 1 is `window` itself."""
        q, qd, links = self.window(start, length)
        rate_table, clock_table = eased_clock(ramp_frames, length - 1)
        at = start_rate * jnp.arange(length) + (1.0 - start_rate) * clock_table
        rate = start_rate + (1.0 - start_rate) * rate_table
        low = jnp.minimum(jnp.floor(at).astype(jnp.int32), length - 2)
        frac = at - low

        def per_frame(x: jax.Array, ndim: int) -> jax.Array:
            return x.reshape((length,) + (1,) * (ndim - 1))

        def lerp(x: jax.Array) -> jax.Array:
            f = per_frame(frac, x.ndim)
            return (1.0 - f) * x[low] + f * x[low + 1]

        def slerp(quat: jax.Array) -> jax.Array:
            return quat_slerp(quat[low], quat[low + 1], per_frame(frac, quat.ndim - 1))

        def scaled(x: jax.Array) -> jax.Array:
            return lerp(x) * per_frame(rate, x.ndim)

        q_at = lerp(q).at[:, 3:7].set(slerp(q[:, 3:7]))
        return q_at, scaled(qd), LinkState(lerp(links.pos), slerp(links.rot), scaled(links.vel),
                                           scaled(links.ang))


def build_bank(library: MotionLibrary, loop_seconds: float = 10.0,
               names: tuple[str, ...] | None = None,
               transform: Callable[[Motion], Motion] | None = None,
               plans: Sequence[Motion] = ()) -> ReferenceBank:
    """All clips (or `names`) end to end, then `plans`, float32; `transform` (e.g.
    `core.data.foot_contact.pin_feet`) edits each library clip first, after looping."""
    names = names or library.names
    clips = [library.motion(name, loop_seconds if library.is_loop(name) else None)
             for name in names]
    if transform is not None:
        clips = [transform(m) for m in clips]
    parts = [(m.q, m.qd, m.link_pos, m.link_rot, m.link_vel, m.link_ang_vel,
              np.full(m.num_frames, i)) for i, m in enumerate([*clips, *plans])]
    q, qd, pos, rot, vel, ang, clip = (np.concatenate(x) for x in zip(*parts, strict=True))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return ReferenceBank(f32(q), f32(qd), LinkState(f32(pos), f32(rot), f32(vel), f32(ang)),
                         jnp.asarray(clip, jnp.int32),
                         (*names, *(m.name for m in plans)), len(names))


def load_plans(path: Path) -> tuple[list[Motion], dict]:
    """The plans of a core/actor/collect_plans.py file as motions named plan_0000, ... (link
    states by forward kinematics, velocities by finite differences, as `plan_targets` makes
    a plan's targets in the product), and the file's record of how it was made."""
    with np.load(path) as data:
        q, lengths, about = data["q"], data["lengths"], json.loads(str(data["about"]))
    pieces = np.split(q.astype(np.float64), np.cumsum(lengths)[:-1])
    return [Motion(f"plan_{i:04d}", p) for i, p in enumerate(pieces)], about


def after_foot_strikes(bank: ReferenceBank, steps: int) -> np.ndarray:
    """(N,) bool: the frames 1..`steps` after a foot of the reference strikes the floor,
    within the same clip. A foot strikes at the first frame its ankle is below
    balance.py's `STANCE_FOOT_HEIGHT` after a frame above it. In the walk the right foot
    strikes at frame 37 of its 38-frame cycle; the tracker is toppled by hits 2-3 frames
    later in its first strides, while the weight moves onto that foot (docs/tracker.md,
    sessions 46-47)."""
    heights = np.asarray(bank.links.pos)[:, [FOOT["left"], FOOT["right"]], 2]
    down = heights < STANCE_FOOT_HEIGHT
    clip = np.asarray(bank.clip_id)
    strike = np.zeros(len(clip), bool)
    strike[1:] = np.any(down[1:] & ~down[:-1], axis=1) & (clip[1:] == clip[:-1])
    after = np.zeros_like(strike)
    for delay in range(1, steps + 1):
        after[delay:] |= strike[:-delay] & (clip[delay:] == clip[:-delay])
    return after


def window_starts(bank: ReferenceBank, length: int) -> np.ndarray:
    """Every frame index from which `length` frames stay inside one clip."""
    clip = np.asarray(bank.clip_id)
    n = len(clip)
    starts = np.arange(max(n - length + 1, 0))
    return starts[clip[starts] == clip[starts + length - 1]]


def make_start_sampler(bank: ReferenceBank, length: int, plan_share: float,
                       clip_weights: Sequence[float] = ()
                       ) -> Callable[[jax.Array, int], jax.Array]:
    """sample(key, n) -> (n,) window starts of `length` frames: over the library clips'
    frames, uniform or with each clip's frames drawn in proportion to its entry of
    `clip_weights` (one per library clip, in the bank's order; empty = all equal), and with
    probability `plan_share` per window over the plans' instead (when the bank has any that
    are long enough)."""
    starts = window_starts(bank, length)
    start_clip = np.asarray(bank.clip_id)[starts]
    from_plan = start_clip >= bank.num_library_clips
    clip_starts, plan_starts = jnp.asarray(starts[~from_plan]), jnp.asarray(starts[from_plan])
    if len(clip_weights) not in (0, bank.num_library_clips):
        raise ValueError(f"{len(clip_weights)} clip weights for "
                         f"{bank.num_library_clips} clips")
    # Without weights the draw is the one runs made before weights existed (no `p`).
    start_p = None
    if clip_weights:
        weight = np.asarray(clip_weights, np.float64)[start_clip[~from_plan]]
        start_p = jnp.asarray(weight / weight.sum(), jnp.float32)

    def draw_clip_starts(key: jax.Array, n: int) -> jax.Array:
        return jax.random.choice(key, clip_starts, (n,), p=start_p)

    if len(plan_starts) == 0 or plan_share <= 0.0:
        return draw_clip_starts

    def sample(key: jax.Array, n: int) -> jax.Array:
        share_key, plan_key, clip_key = jax.random.split(key, 3)
        pick_plan = jax.random.uniform(share_key, (n,)) < plan_share
        return jnp.where(pick_plan, jax.random.choice(plan_key, plan_starts, (n,)),
                         draw_clip_starts(clip_key, n))

    return sample


def normalizer_from_bank(bank: ReferenceBank) -> Normalizer:
    """Input statistics of reference states observed in their own heading frame (the state
    a well-tracking character is in), with a floor on the std for constant features."""
    sim = jax.tree.map(lambda x: x[:-1], bank.links)
    target = jax.tree.map(lambda x: x[1:], reference_target(bank.links, bank.q, bank.qd))
    sim_in, target_in = jax.vmap(sim_features)(sim, target, bank.q[:-1], bank.qd[:-1])

    def stats(x: jax.Array) -> tuple[jax.Array, jax.Array]:
        return x.mean(axis=0), jnp.maximum(x.std(axis=0), 0.05)

    sim_mean, sim_std = stats(sim_in)
    target_mean, target_std = stats(target_in)
    return Normalizer(sim_mean, sim_std, target_mean, target_std)
