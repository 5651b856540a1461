"""The push schedule of training windows: when a window is pushed, by what, and how much
its tracking terms count after a push (docs/tracker.md, Training list item 10).

A pushed window is hit by an impulse like one of the evaluation's box hits
(core.sim.perturbation.push), first at a drawn step (`push_step`, optionally moved to just
after a reference foot strike, `strike_timed_push_step`), then every `push_every` steps
(`is_push`). Every function reads its settings from a `core.skills.train_config.TrainConfig`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import jax
import jax.numpy as jnp

from core.rotations import heading_angle
from core.sim.perturbation import BOX_HIT_LINKS, PushConfig, push, random_impulse, random_link
from core.sim.simulator import SimConfig, humanoid_q
from core.skills.train_config import TrainConfig


def make_push(config: TrainConfig, sim_config: SimConfig, sys: Any):
    """maybe_push(state, key, now) -> state: the state hit by an impulse like a box's
    (`config.push_at` says where, `config.push_scale` how hard) when `now`, else as it is."""
    at_box_hits = config.push_at == "box_hits"
    base = PushConfig(links=BOX_HIT_LINKS) if at_box_hits else PushConfig()
    pushes = replace(base, min_impulse=base.min_impulse * config.push_scale,
                     max_impulse=base.max_impulse * config.push_scale,
                     from_front_share=config.push_from_front)

    def pushed(state: Any, key: jax.Array) -> Any:
        link = 0
        if at_box_hits:  # pelvis runs draw what they drew before
            key, link_key = jax.random.split(key)
            link = random_link(pushes, link_key)
        heading = heading_angle(humanoid_q(state)[3:7])  # the pelvis's (wxyz)
        return push(sim_config, sys, state, random_impulse(pushes, key, heading), link)

    def maybe_push(state: Any, key: jax.Array, now: jax.Array) -> Any:
        # A branch, not a select: the windows run one after another (lax.map), so the
        # push's mass-matrix solve (and the link's draw) is paid once per push, not every
        # step.
        return jax.lax.cond(now, pushed, lambda s, _: s, state, key)

    return maybe_push


def push_step(config: TrainConfig, key: jax.Array) -> jax.Array:
    """The control step at which a window is first pushed, counted from the window's start
    (from its lead-in's with `config.push_lead_in`): uniform in [0, `config.push_before`)
    with probability `config.push_share`, else -1 (never)."""
    pick_key, step_key = jax.random.split(key)
    pushed = jax.random.uniform(pick_key) < config.push_share
    step = jax.random.randint(step_key, (), 0, config.push_before)
    return jnp.where(pushed, step, -1)


def strike_timed_push_step(config: TrainConfig, key: jax.Array, pushed_at: jax.Array,
                           after_strike: jax.Array) -> jax.Array:
    """A pushed window's first push moved, with probability `config.push_strike_share`, to
    a step drawn uniformly among its first `config.push_before` whose frames follow a foot
    strike (`after_strike` (push_before,) bool); unpushed windows (-1) and windows with no
    such frame keep `pushed_at`."""
    pick_key, step_key = jax.random.split(key)
    timed = jax.random.uniform(pick_key) < config.push_strike_share
    step = jax.random.categorical(step_key, jnp.where(after_strike, 0.0, -jnp.inf))
    return jnp.where(timed & after_strike.any() & (pushed_at >= 0), step, pushed_at)


def steps_since_push(config: TrainConfig, pushed_at: jax.Array, t: jax.Array
                     ) -> tuple[jax.Array, jax.Array]:
    """(since, pushed): at control step `t` of a window first pushed at `pushed_at` (-1:
    never), the steps since its latest push (pushes every `config.push_every` steps after
    the first; 0: the first only), and whether any push has come yet."""
    since = t - pushed_at
    if config.push_every > 0:
        since = since % config.push_every
    return since, (pushed_at >= 0) & (t >= pushed_at)


def is_push(config: TrainConfig, pushed_at: jax.Array, t: jax.Array) -> jax.Array:
    """Whether control step `t` of a window first pushed at `pushed_at` (-1: never) pushes:
    the first push, then one every `config.push_every` steps (0: the first only)."""
    since, pushed = steps_since_push(config, pushed_at, t)
    return pushed & (since == 0)


def tracking_share(config: TrainConfig, pushed_at: jax.Array, t: jax.Array) -> jax.Array:
    """() the weight of the tracking terms at step `t` of the push schedule (`is_push`'s
    steps): (since + 1) / (push_grace + 1) for the `push_grace` steps after a push at
    `since` steps back, 1 elsewhere and with no grace."""
    if config.push_grace <= 0:
        return jnp.float32(1.0)
    since, pushed = steps_since_push(config, pushed_at, t)
    return jnp.where(pushed & (since < config.push_grace),
                     (since + 1) / (config.push_grace + 1), 1.0)
