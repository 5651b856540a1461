"""Several control steps in one compiled call, stopping at the first frame a session must
react to (offline generation: `Session.advance`).

A live session steps one frame per call because commands may arrive at any frame. Offline
(`POST /generate`) nothing arrives, so the frames up to the next replanning point can run as
one `lax.while_loop`, without a Python round trip per frame. What a session checks after
every step is checked inside the loop too: a non-finite state, `fall_frames` fallen frames
in a row (`core.sim.falls`), the current flag reached, and (when the session replans on
drift) a body error above its threshold. The loop ends after the frame where
one of these happens, so the returned state is the state after that frame, exactly as if
the frames had been stepped one by one, and no step is wasted. (A while loop has no reverse
mode; nothing here needs gradients.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from core.character.skeleton import SKELETON
from core.sim.falls import body_error, has_fallen
from core.skills.tracker import TrackTarget

StepFn = Callable[[Any, TrackTarget], tuple[Any, jax.Array, jax.Array, jax.Array]]


class Chunk(NamedTuple):
    """The frames of one compiled rollout; only the first `stepped` are real."""

    state: Any  # the physics state after the last stepped frame
    q: jax.Array  # (L, 35) [m, rad]
    link_pos: jax.Array  # (L, 13, 3) [m]
    link_rot: jax.Array  # (L, 13, 4) wxyz
    stepped: jax.Array  # () int32 frames stepped (<= count)


def make_rollout(step: StepFn, fall_frames: int, reach_m: float) -> Callable[..., Chunk]:
    """rollout(state, targets (L, ...), count, fallen, flag_xy, has_flag, drift_m, drift_from)
    -> Chunk.

    step: one control step (state, target) -> (state, q, link pos, link rot).
    count: () int, frames to step at most (<= L; targets past it are ignored).
    fallen: () int, fallen frames in a row before the first frame (the session's counter).
    flag_xy: (2,) [m] the flag being headed for, checked only when has_flag.
    drift_m: () [m] with drift_m > 0, the loop also stops after a frame from index drift_from
    (() int) on whose `core.sim.falls.body_error` exceeds it: the session replans there.
    """

    def rollout(state: Any, targets: TrackTarget, count: jax.Array, fallen: jax.Array,
                flag_xy: jax.Array, has_flag: jax.Array, drift_m: jax.Array,
                drift_from: jax.Array) -> Chunk:
        length = targets.joints.shape[0]

        def going(carry):
            index, _, _, stopped, _ = carry
            return jnp.logical_and(index < jnp.minimum(count, length), jnp.logical_not(stopped))

        def body(carry):
            index, state, fallen, _, frames = carry
            target = jax.tree.map(lambda x: x[index], targets)
            state, q, pos, rot = step(state, target)
            finite = jnp.logical_and(jnp.all(jnp.isfinite(q)), jnp.all(jnp.isfinite(pos)))
            fallen = jnp.where(has_fallen(pos, target.links.pos), fallen + 1, 0)
            reached = jnp.logical_and(
                has_flag, jnp.sum((q[:2] - flag_xy) ** 2) <= reach_m ** 2)
            drifted = jnp.logical_and(
                jnp.logical_and(drift_m > 0, index >= drift_from),
                body_error(pos, target.links.pos) > drift_m)
            stopped = jnp.logical_or(jnp.logical_or(jnp.logical_not(finite), drifted),
                                     jnp.logical_or(fallen >= fall_frames, reached))
            frames = tuple(buffer.at[index].set(value)
                           for buffer, value in zip(frames, (q, pos, rot), strict=True))
            return index + 1, state, fallen, stopped, frames

        links = SKELETON.num_links
        frames = (jnp.zeros((length, SKELETON.q_size)), jnp.zeros((length, links, 3)),
                  jnp.zeros((length, links, 4)))
        init = (jnp.int32(0), state, jnp.asarray(fallen, jnp.int32), jnp.asarray(False), frames)
        stepped, state, _, _, (q, pos, rot) = jax.lax.while_loop(going, body, init)
        return Chunk(state, q, pos, rot, stepped)

    return rollout
