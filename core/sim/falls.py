"""How far the simulated body is from its reference, and when it counts as fallen
(documented in docs/physics.md).

Body error: the mean distance between simulated and reference link origins, the tracker's
error measure (a training loss term, the evaluation, the actor's drift replanning).

Fallen:
- Free play (no reference): the head is below 0.5 m (it stands at 1.5 m; crouching or
  sitting stays above, lying down does not).
- Tracking a reference: the head is more than 0.5 m below the reference's head. This lets
  crawling, rolling and getting up (whose heads are low on purpose) count as not fallen,
  while a character lying down under a standing reference does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from core.character.skeleton import SKELETON
from core.rotations import Array, xp_of

HEAD = SKELETON.index("head")
FREE_PLAY_HEAD_HEIGHT = 0.5  # [m]
TRACKING_HEAD_DROP = 0.5  # [m]


def body_error(link_pos: Array, reference_link_pos: Array) -> Array:
    """(...) [m] mean distance between simulated and reference link origins, (..., 13, 3)
    each; numpy in, numpy out (no device round trip on a live session's per-frame path)."""
    xp = xp_of(link_pos, reference_link_pos)
    return xp.mean(xp.linalg.norm(link_pos - reference_link_pos, axis=-1), axis=-1)


def head_height(link_pos: jax.Array) -> jax.Array:
    """(...) [m] height of the head link's origin (the neck joint) for link_pos (..., 13, 3)."""
    return link_pos[..., HEAD, 2]


def has_fallen(link_pos: jax.Array, reference_link_pos: jax.Array | None = None) -> jax.Array:
    """(...) bool, from the simulated (and, when tracking, the reference) link positions."""
    head = head_height(link_pos)
    if reference_link_pos is None:
        return head < FREE_PLAY_HEAD_HEIGHT
    return head < head_height(reference_link_pos) - TRACKING_HEAD_DROP


def fell_during(link_pos: jax.Array, reference_link_pos: jax.Array | None = None) -> jax.Array:
    """() bool: fallen at any frame of a rollout (T, 13, 3)."""
    return jnp.any(has_fallen(link_pos, reference_link_pos))
