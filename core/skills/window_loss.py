"""The loss of one training window: reference motion tracked through the simulation.

`make_rollout_loss` builds loss(params, key, start) for one window of the motion library
(optionally after a no-gradient lead-in of the policy's own tracking, with pushes like the
evaluation's boxes, slowed starts, demo replay and truncated back-propagation); the per-step
terms (world-frame tracking, balance, pelvis-relative pose) are its parts, each logged by
name (`Metrics`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from core.rotations import quat_rotate, rotation_6d
from core.sim.falls import HEAD, body_error
from core.sim.simulator import SimConfig, humanoid_q, humanoid_qd, init
from core.skills.model import SkillConfig, SkillCVAE
from core.skills.observation import LinkState, heading_frame
from core.skills.push_schedule import (
    is_push,
    make_push,
    push_step,
    strike_timed_push_step,
    tracking_share,
)
from core.skills.references import ReferenceBank, after_foot_strikes
from core.skills.tracker import Normalizer, reference_target, sim_link_state, track
from core.skills.train_config import TrainConfig


class Metrics(NamedTuple):
    loss: jax.Array
    pos: jax.Array
    rot: jax.Array
    vel: jax.Array
    ang: jax.Array
    kl: jax.Array
    balance: jax.Array
    pose: jax.Array
    body_error_m: jax.Array
    replay_rate: jax.Array


def _rms(a: jax.Array, b: jax.Array) -> jax.Array:
    # The epsilon keeps the gradient of sqrt finite at zero error (REFERENCE.md pitfall).
    return jnp.sqrt(jnp.mean((a - b) ** 2) + 1e-6)


def tracking_terms(sim: LinkState, ref: LinkState) -> tuple[jax.Array, ...]:
    """Per-step errors: positions, 6D rotations, velocities, angular velocities (world)."""
    return (_rms(sim.pos, ref.pos), _rms(rotation_6d(sim.rot), rotation_6d(ref.rot)),
            _rms(sim.vel, ref.vel), _rms(sim.ang, ref.ang))


def balance_error(sim: LinkState, ref: LinkState) -> jax.Array:
    """Per-step balance error: mean |height error| [m] of the pelvis and the head, plus the
    distance between the simulated and reference pelvis up axes (0..2).

    The tracking terms average over 13 links, so the pelvis and head, whose dropping is a
    fall (core/sim/falls.py), weigh 2/13 of the position term; this term says "stay up"
    directly, so the gradient of a window that starts to tip over points back up.
    """
    heights = jnp.abs(sim.pos[(0, HEAD), 2] - ref.pos[(0, HEAD), 2]).mean()
    up = jnp.array([0.0, 0.0, 1.0])
    tilt = jnp.sqrt(jnp.sum((quat_rotate(sim.rot[0], up) - quat_rotate(ref.rot[0], up)) ** 2)
                    + 1e-6)
    return heights + tilt


def pose_error(sim: LinkState, ref: LinkState) -> jax.Array:
    """Per-step RMS [m] of the link positions relative to the pelvis, the simulated ones in
    the simulated pelvis's heading frame and the reference ones in the reference's."""

    def local(links: LinkState) -> jax.Array:
        _, inverse_heading = heading_frame(links.pos[0], links.rot[0])
        return quat_rotate(inverse_heading, links.pos - links.pos[0])

    return _rms(local(sim), local(ref))


def demo_replay(config: TrainConfig, sim_config: SimConfig, sys: Any, state: Any,
                error: jax.Array, q: jax.Array, qd: jax.Array) -> tuple[Any, jax.Array]:
    """Demo replay: past `replay_threshold_m` of mean body error, the state restarts from the
    reference frame (q (35,), qd (34,)); no gradient flows through the reset. Returns the
    state and whether it was reset."""
    reset = jax.lax.stop_gradient(error) > config.replay_threshold_m
    ref_state = jax.lax.stop_gradient(init(sim_config, sys, q, qd))
    return jax.tree.map(lambda r, s: jnp.where(reset, r, s), ref_state, state), reset


def make_lead_in(config: TrainConfig, sim_config: SimConfig, sys: Any, model: SkillCVAE,
                 bank: ReferenceBank, norm: Normalizer):
    """lead_in(params, key, start, state, pushed_at) -> (state, steps): the policy's own
    tracking from `state` at reference frame `start` for a random 0..`config.lead_in` steps
    (demo replay on, no gradient), pushed from step `pushed_at` on (-1: never) when
    `config.push_lead_in`. The window that follows starts at frame start + steps there."""
    maybe_push = make_push(config, sim_config, sys)

    def lead_in(params: Any, key: jax.Array, start: jax.Array, state: Any,
                pushed_at: jax.Array) -> tuple[Any, jax.Array]:
        params, state = jax.lax.stop_gradient((params, state))
        length_key, key = jax.random.split(key)
        steps = jax.random.randint(length_key, (), 0, config.lead_in + 1)
        q, qd, ref = bank.window(start, config.lead_in + 1)
        targets = reference_target(ref, q, qd)
        # Keys for pushes are split off only when the lead-in pushes, so that runs without
        # it draw exactly what they drew before.
        push_keys = ()
        if config.push_lead_in:
            push_key, key = jax.random.split(key)
            push_keys = (jax.random.split(push_key, config.lead_in),)

        def step(state, inputs):
            t, z_key, *push_key = inputs
            now = state
            if push_key:
                now = maybe_push(state, push_key[0], is_push(config, pushed_at, t) & (t < steps))
            target = jax.tree.map(lambda x: x[t + 1], targets)
            moved, _ = track(sim_config, sys, model, params, norm, now, target, z_key)
            moved, _ = demo_replay(config, sim_config, sys, moved,
                                   body_error(sim_link_state(moved).pos, target.links.pos),
                                   q[t + 1], qd[t + 1])
            return jax.tree.map(lambda m, s: jnp.where(t < steps, m, s), moved, state), None

        state, _ = jax.lax.scan(step, state, (jnp.arange(config.lead_in),
                                              jax.random.split(key, config.lead_in), *push_keys))
        return state, steps

    return lead_in


def slow_start(config: TrainConfig, sim_config: SimConfig, sys: Any, state: Any,
               key: jax.Array) -> tuple[Any, jax.Array]:
    """With probability `config.slow_start_share`, the state with all its velocities (root
    and joints, qd (34,)) scaled by a factor uniform in [0, 1); otherwise the state. Returns
    the state and the factor (1 when not slowed)."""
    pick_key, scale_key = jax.random.split(key)
    slowed = jax.random.uniform(pick_key) < config.slow_start_share
    scale = jnp.where(slowed, jax.random.uniform(scale_key), 1.0)
    return init(sim_config, sys, humanoid_q(state), humanoid_qd(state) * scale), scale


def make_rollout_loss(config: TrainConfig, skill: SkillConfig, sim_config: SimConfig, sys: Any,
                      model: SkillCVAE, bank: ReferenceBank, norm: Normalizer):
    """loss(params, key, start) -> (scalar, Metrics) for one window from frame `start`
    (after the lead-in, when `config.lead_in` > 0)."""
    if config.push_lead_in and config.push_every <= 0:
        raise ValueError("push_lead_in keeps the pushes' rhythm into the window: it needs "
                         "push_every > 0")
    timed_pushes = config.push_share > 0.0 and config.push_strike_share > 0.0
    if timed_pushes and config.push_lead_in:
        raise ValueError("strike-timed pushes are timed within the window: push_lead_in "
                         "would shift them off their frames")
    lead_in = make_lead_in(config, sim_config, sys, model, bank, norm)
    maybe_push = make_push(config, sim_config, sys)
    if timed_pushes:
        after_strike = jnp.asarray(after_foot_strikes(bank, config.push_after_strike))

    def rollout_loss(params: Any, key: jax.Array, start: jax.Array):
        noise_key, lead_key, key = jax.random.split(key, 3)
        # Keys for pushes are split off only when there are pushes, so that runs without
        # them draw exactly what they drew before pushes existed.
        pushed_at = jnp.int32(-1)
        if config.push_share > 0.0:
            push_key, key = jax.random.split(key)
            pushed_at = push_step(config, push_key)
        angle_key, rate_key = jax.random.split(noise_key)
        q0 = bank.q[start].at[7:].add(
            config.init_angle_noise * jax.random.normal(angle_key, (28,)))
        qd0 = bank.qd[start].at[6:].add(
            config.init_rate_noise * jax.random.normal(rate_key, (28,)))
        state = init(sim_config, sys, q0, qd0)
        # The step of the push schedule the window starts at: with pushes in the lead-in,
        # the schedule runs from the lead-in's start.
        pushes_from = jnp.int32(0)
        if config.lead_in > 0:
            state, steps = lead_in(params, lead_key, start, state, pushed_at)
            start = start + steps
            if config.push_lead_in:
                pushes_from = steps
        if timed_pushes:
            key, timed_key = jax.random.split(key)
            pushed_at = strike_timed_push_step(
                config, timed_key, pushed_at,
                jax.lax.dynamic_slice(after_strike, (start,), (config.push_before,)))
        scale = jnp.float32(1.0)
        if config.slow_start_share > 0.0:
            key, slow_key = jax.random.split(key)
            state, scale = slow_start(config, sim_config, sys, state, slow_key)
        # Only slowed windows need re-timing: at rate 1 the slowed window is the window.
        if config.slow_start_share > 0.0 and config.slow_start_ramp > 0:
            q, qd, ref = bank.slowed_window(start, config.window + 1, scale,
                                            config.slow_start_ramp)
        else:
            q, qd, ref = bank.window(start, config.window + 1)
        targets = reference_target(ref, q, qd)

        def step(carry, t):
            state, key = carry
            key, z_key = jax.random.split(key)
            if config.push_share > 0.0:
                key, impulse_key = jax.random.split(key)
                state = maybe_push(state, impulse_key, is_push(config, pushed_at, pushes_from + t))
            target = jax.tree.map(lambda x: x[t + 1], targets)
            state, info = track(sim_config, sys, model, params, norm, state, target, z_key)
            reached = target.links  # the reference frame this step should arrive at
            sim = sim_link_state(state)
            terms = tracking_terms(sim, reached)
            error = body_error(sim.pos, reached.pos)
            balance = balance_error(sim, reached)
            pose = pose_error(sim, reached)
            tracking = (config.pos_weight * terms[0] + config.rot_weight * terms[1]
                        + config.vel_weight * terms[2] + config.ang_weight * terms[3]
                        + config.pose_weight * pose)
            share = tracking_share(config, pushed_at, pushes_from + t)
            loss = share * tracking + config.balance_weight * balance
            state, reset = demo_replay(config, sim_config, sys, state, error, q[t + 1],
                                       qd[t + 1])
            # Truncated back-propagation through time.
            cut = (t + 1) % config.truncate_every == 0
            state = jax.tree.map(lambda s: jnp.where(cut, jax.lax.stop_gradient(s), s), state)
            return (state, key), (loss, *terms, info.kl, balance, pose, error, reset)

        # Rematerialise each control step in the backward pass: less memory traffic, and
        # measured faster on this CPU than storing every substep's residuals.
        _, (loss, pos, rot, vel, ang, kl, balance, pose, error, reset) = jax.lax.scan(
            jax.checkpoint(step), (state, key), jnp.arange(config.window))
        total = jnp.mean(loss) + skill.kl_weight * jnp.mean(kl) / skill.latent
        metrics = Metrics(total, pos.mean(), rot.mean(), vel.mean(), ang.mean(), kl.mean(),
                          balance.mean(), pose.mean(), error.mean(), reset.mean())
        return total, metrics

    return rollout_loss
