"""Train the skill CVAE by back-propagating through Brax (DiffMimic-style, no RL).

    .venv/bin/python -m core.skills.train [--iterations N] [--run-dir runs/tracker] [--export]

Each iteration rolls `batch` windows of reference motion (random clips, mirrored included,
random start frames, small initial-state noise; optionally after a no-gradient lead-in of
the policy's own tracking) through the closed loop of `tracker.track`, with truncated
back-propagation, demo replay (reset to the reference when the mean body error exceeds
0.2 m) and global-norm clipping of each window's gradient. Loss = tracking terms + lambda
KL, every term logged by name. The run directory holds resumable state
(Flax msgpack) and a JSON-lines log; `--export` writes the committed checkpoint (see
`core.skills.checkpoint`).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from tqdm import tqdm

from core.checkpoint import drop_log_after, load_json, save_json
from core.cpu_cores import add_cpu_cores_option, parse_cores, pin_to_cores
from core.data.foot_contact import pin_feet
from core.data.library import load_library
from core.rotations import quat_rotate, rotation_6d
from core.sim.falls import HEAD, body_error
from core.sim.simulator import SimConfig, humanoid_q, humanoid_qd, init, load_system
from core.skills.model import SIM_INPUT_SIZE, TARGET_INPUT_SIZE, SkillConfig, SkillCVAE
from core.skills.observation import LinkState, heading_frame
from core.skills.push_schedule import (
    is_push,
    make_push,
    push_step,
    strike_timed_push_step,
    tracking_share,
)
from core.skills.references import (
    ReferenceBank,
    after_foot_strikes,
    build_bank,
    load_plans,
    make_start_sampler,
    normalizer_from_bank,
)
from core.skills.tracker import Normalizer, reference_target, sim_link_state, track
from core.skills.warm_start import warm_start


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper values where it gives them)."""

    iterations: int = 2000  # optimiser steps (4-9 s each alone on 2 cores: docs/tracker.md)
    batch: int = 4  # rollout windows per step (paper: 300 on an A100; 2 CPU cores here)
    window: int = 24  # control steps per rollout window (0.8 s at 30 Hz)
    truncate_every: int = 8  # cut the gradient through the sim state this often [steps]
    learning_rate: float = 3e-4  # Adam (paper: 3e-4)
    # Iterations over which the learning rate ramps up from 0 (0 = none). A run continued
    # --init-from a checkpoint starts with fresh Adam moments, whose first steps move every
    # weight by about the full rate; on the walk specialist that undid the run it continued
    # (docs/tracker.md, session 16).
    warmup: int = 0
    # Cosine decay of the learning rate, after the warm-up, to this at the run's last
    # iteration (None = constant), over the run's own steps (a run --init-from a checkpoint
    # at iteration k takes iterations - k): a chain of runs at falling constant rates took
    # 16 h (docs/tracker.md, session 42).
    final_learning_rate: float | None = None
    grad_clip: float = 0.4  # global-norm clipping per window (public code: 0.4, per batch)
    replay_threshold_m: float = 0.2  # demo replay: reset when mean body error exceeds this
    # Up to this many control steps (uniform per window) of the policy's own tracking, with
    # no gradient, before each window: windows then start from the drifted states the
    # policy reaches on its own, not only from the reference (0 = off).
    lead_in: int = 0
    init_angle_noise: float = 0.02  # [rad] std of the initial joint-angle noise
    init_rate_noise: float = 0.1  # [rad/s] std of the initial joint-rate noise
    # Fraction of windows that start slowed: every velocity of the state a window starts
    # from (after the lead-in) scaled by a factor uniform in [0, 1). In the product each plan
    # after a reset starts the character at rest under a reference already walking; a
    # tracker that only ever started on the reference's own velocities falls about 1.3 s
    # into such a plan, and into the walk itself started at rest (docs/tracker.md,
    # session 17). 0 = off.
    slow_start_share: float = 0.0
    # Re-time the reference of each slowed window: its clock starts at the window's slowing
    # factor and speeds up to 1 by a smoothstep over this many control steps, as the actor's
    # `start_ramp_frames` re-times a plan from standing (core.actor.targets.ramp_clock), so a
    # window started at rest is asked to accelerate with its reference instead of being
    # left behind by it (and reset by demo replay before it could fall). 0 = the reference
    # as it is.
    slow_start_ramp: int = 0
    loop_seconds: float = 10.0  # looping clips are extended to this for sampling
    # Library clips the windows are drawn from; empty = every clip, mirrored included. One
    # clip makes a specialist, DiffMimic's setting (one policy per motion).
    clips: tuple[str, ...] = ()
    # Sampling weight of each of `clips`' windows, in their order (empty = all equal): a
    # clip weighted 2 gets twice the windows of one weighted 1, e.g. to keep the turns
    # that a run with pushes traded away (docs/tracker.md, session 26).
    clip_weights: tuple[float, ...] = ()
    # Hold each stance foot's ankle where it settles (core.data.foot_contact.pin_feet): the
    # captured stance feet slide, which a simulated foot cannot follow (docs/tracker.md).
    pin_feet: bool = False
    # Plans the planner made in the waypoint task (core/actor/collect_plans.py, .npz), added
    # to the windows: in the product the tracker follows plans, started from standing after
    # every reset, not the clips (docs/tracker.md, session 14). "" = none.
    plans: str = ""
    plan_share: float = 0.5  # fraction of windows drawn from the plans (when there are plans)
    # Fraction of windows in which the pelvis is pushed once by an impulse like a hit of
    # the evaluation's box (core.sim.perturbation.push, PushConfig), so that the gradient
    # sees the recovery from a hit; trackers trained without it fall in most of the
    # evaluation's runs with boxes thrown (docs/tracker.md). 0 = off.
    push_share: float = 0.0
    # The push comes at a control step uniform in [0, this) of its window, where a box
    # thrown at the window's start would arrive (it flies 9-11 steps).
    push_before: int = 24
    # Push a pushed window again every this many control steps after its first push, as
    # the evaluation throws a box every second (30 steps): a tracker trained on one push
    # per window plateaued at 44-46 of 70 runs with boxes falling (docs/tracker.md,
    # session 31). 0 = one push per window.
    push_every: int = 0
    # Where pushes land: "pelvis" (its origin, every run before session 32) or "box_hits"
    # (a link drawn as often as the evaluation's boxes hit it, core.sim.perturbation
    # BOX_HIT_LINKS: arms and legs more than the pelvis).
    push_at: str = "pelvis"
    # Start the pushes in the lead-in, on the same rhythm of one every `push_every` steps,
    # so that windows begin part-way through the recovery from a hit, as the evaluation's
    # runs go on after their first box; otherwise the lead-in follows the reference
    # unpushed and every window starts on track. Needs push_every > 0.
    push_lead_in: bool = False
    # Impulses this many times the evaluation's box hits (PushConfig's magnitudes): > 1
    # trains on harder hits than the ones the tracker is judged by.
    push_scale: float = 1.0
    # Share of the pushes from the front, against the body's heading (PushConfig's
    # from_front_share): the walk falls after boxes that hit it from the front, but a last
    # stage trained so fell more often, not less (docs/tracker.md, session 45).
    push_from_front: float = 0.0
    # For this many control steps after each push the tracking terms (all but the balance
    # term) count less, from 1 / (push_grace + 1) just after it back up to all of it, so
    # that the gradient lets a hit body step away from the reference and come back, where
    # the full terms hold it to the reference however it falls. 0 = none.
    push_grace: int = 0
    # Share of the pushed windows whose first push is timed 1..`push_after_strike` control
    # steps after a foot of the reference strikes the floor (references.after_foot_strikes),
    # where the walk is toppled by light hits (docs/tracker.md, session 46); the rest stay
    # uniform. Measured: closer tracking of the walking clips, the falls as before (session
    # 47). 0 = off.
    push_strike_share: float = 0.0
    push_after_strike: int = 4  # [control steps] the latest timed push after a strike
    pos_weight: float = 1.0  # body position term (public code: 1)
    rot_weight: float = 0.25  # body 6D rotation term (0.25)
    vel_weight: float = 0.08  # body linear velocity term (0.08)
    ang_weight: float = 0.02  # body angular velocity term (0.02)
    balance_weight: float = 0.0  # root and head height + root up-axis term (balance_error)
    # Body positions relative to the pelvis, each in its own heading frame (pose_error): the
    # pose without where the body is, so that lagging the reference is not undone by leaning
    # towards it (docs/tracker.md, session 9).
    pose_weight: float = 0.0
    checkpoint_every: int = 25  # save resumable state this often [iterations]
    warm_start_steps: int = 3000  # supervised PD feed-forward fit before physics (warm_start)
    seed: int = 0  # PRNG seed of the initial weights, the warm start and the windows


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


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    iteration: int
    key: jax.Array


def init_params(skill: SkillConfig, seed: int) -> Any:
    model = SkillCVAE(skill)
    return model.init(jax.random.PRNGKey(seed), jnp.zeros(SIM_INPUT_SIZE),
                      jnp.zeros(TARGET_INPUT_SIZE))


def make_optimizer(config: TrainConfig, steps: int | None = None
                   ) -> optax.GradientTransformation:
    """Adam, after a linear warm-up of `config.warmup` iterations, optionally decaying to
    `config.final_learning_rate` by a cosine over the run's `steps` (default: all
    `config.iterations`); the gradient clipping happens per rollout window, before
    averaging (`train`)."""
    if config.final_learning_rate is not None:
        steps = config.iterations if steps is None else steps
        return optax.adam(optax.warmup_cosine_decay_schedule(
            0.0, config.learning_rate, config.warmup, max(steps, config.warmup + 1),
            config.final_learning_rate))
    if config.warmup <= 0:
        return optax.adam(config.learning_rate)
    return optax.adam(optax.linear_schedule(0.0, config.learning_rate, config.warmup))


def save_run(run_dir: Path, state: TrainState, configs: dict[str, Any]) -> None:
    """Resumable state (params, optimizer moments, PRNG key) as Flax msgpack bytes, beside
    the progress JSON. (The committed checkpoint is safetensors; this file is a run's.)"""
    tree = {"params": state.params, "opt_state": state.opt_state,
            "key": np.asarray(jax.random.key_data(state.key))}
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "state.msgpack.tmp"
    tmp.write_bytes(serialization.to_bytes(tree))
    tmp.replace(run_dir / "state.msgpack")
    save_json(run_dir / "progress.json", {"iteration": state.iteration, **configs})


def load_run(run_dir: Path, template: TrainState) -> TrainState | None:
    path = run_dir / "state.msgpack"
    if not path.exists():
        return None
    like = {"params": template.params, "opt_state": template.opt_state,
            "key": np.asarray(jax.random.key_data(template.key))}
    tree = serialization.from_bytes(like, path.read_bytes())
    iteration = load_json(run_dir / "progress.json")["iteration"]
    key = jax.random.wrap_key_data(jnp.asarray(tree["key"]))
    return TrainState(tree["params"], tree["opt_state"], iteration, key)


def train(config: TrainConfig, skill: SkillConfig, sim_config: SimConfig, run_dir: Path,
          progress: bool = True, init_from: Path | None = None) -> TrainState:
    """Run (or resume) training in `run_dir`; returns the final state. A new run starts from
    the exported checkpoint `init_from` when given (fresh optimizer moments)."""
    library = load_library()
    plans, plans_about = load_plans(Path(config.plans)) if config.plans else ([], None)
    bank = build_bank(library, config.loop_seconds, config.clips or None,
                      pin_feet if config.pin_feet else None, plans)
    loaded = None
    if init_from is not None:
        from core.skills.checkpoint import load_tracker

        loaded = load_tracker(init_from)
    # A continued network keeps the input statistics it was trained with, whatever clips
    # this run draws from.
    norm = normalizer_from_bank(bank) if loaded is None else loaded.norm
    sample_starts = make_start_sampler(bank, config.lead_in + config.window + 1,
                                       config.plan_share, config.clip_weights)
    sys = load_system(sim_config)
    model = SkillCVAE(skill)
    first_iteration = 0 if loaded is None else int(loaded.info["iteration"])
    optimizer = make_optimizer(config, config.iterations - first_iteration)
    loss_fn = make_rollout_loss(config, skill, sim_config, sys, model, bank, norm)

    window_grad = jax.value_and_grad(loss_fn, has_aux=True)

    def clipped_window_grad(params, key, start):
        """One window's gradient, clipped to `grad_clip` on its own. Gradients through
        contact-rich physics occasionally explode (norms of 1e12 seen): clipping the batch
        as a whole would let one such window set the direction of the whole update."""
        (_, metrics), grads = window_grad(params, key, start)
        norm = optax.global_norm(grads)
        scale = jnp.where(jnp.isfinite(norm), jnp.minimum(1.0, config.grad_clip / (norm + 1e-12)),
                          0.0)
        return jax.tree.map(lambda g: jnp.where(scale > 0, g * scale, 0.0), grads), metrics, norm

    @jax.jit
    def update(params, opt_state, key):
        pick_key, roll_key = jax.random.split(key)
        start = sample_starts(pick_key, config.batch)
        # Windows one after another (lax.map), not vmapped: batched, every window pays for
        # the others' contact-solver work and selects (measured 2x slower on 2 cores).
        grads, metrics, norms = jax.lax.map(
            lambda args: clipped_window_grad(params, *args),
            (jax.random.split(roll_key, config.batch), start))
        grads = jax.tree.map(lambda g: g.mean(axis=0), grads)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        metrics = jax.tree.map(jnp.mean, metrics)
        return optax.apply_updates(params, updates), opt_state, metrics, jnp.median(norms)

    params = init_params(skill, config.seed)
    earlier_wall = 0.0
    if loaded is not None:
        params = loaded.params
        earlier_wall = float(loaded.info["wall_seconds"])
    state = TrainState(params, optimizer.init(params), first_iteration,
                       jax.random.PRNGKey(config.seed + 1 + first_iteration))
    configs = {"train": asdict(config), "skill": asdict(skill), "sim": asdict(sim_config),
               "library_hash": library.content_hash(), "plans": plans_about,
               "init_from": None if init_from is None else str(init_from)}
    resumed = load_run(run_dir, state)
    if resumed is not None:
        if resumed.iteration > config.iterations:
            raise ValueError(f"{run_dir} is at iteration {resumed.iteration}, past the "
                             f"{config.iterations} asked for")
        state = resumed
        saved = load_json(run_dir / "progress.json")
        for name in ("warm_start_error_rad", "warm_start_seconds", "init_from"):
            configs[name] = saved.get(name)
    elif init_from is None and config.warm_start_steps > 0 and not skill.residual_on_feedforward:
        begin = time.perf_counter()
        params, error = warm_start(params, model, bank, norm, jax.random.PRNGKey(config.seed + 7),
                                   config.warm_start_steps, progress=progress)
        state = state._replace(params=params, opt_state=optimizer.init(params))
        configs["warm_start_error_rad"] = error
        configs["warm_start_seconds"] = time.perf_counter() - begin
    if (run_dir / "progress.json").exists():  # keep what a resumed run was continued from
        earlier_wall = load_json(run_dir / "progress.json").get("earlier_wall_seconds", 0.0)
    configs["earlier_wall_seconds"] = earlier_wall
    save_json(run_dir / "normalizer.json", {k: np.asarray(v).tolist()
                                            for k, v in norm._asdict().items()})
    log_path = run_dir / "log.jsonl"
    drop_log_after(log_path, state.iteration)
    bar = tqdm(total=config.iterations, initial=state.iteration, disable=not progress,
               desc="tracker", dynamic_ncols=True)
    params, opt_state, key = state.params, state.opt_state, state.key
    iteration = state.iteration
    while iteration < config.iterations:
        key, step_key = jax.random.split(key)
        start_time = time.perf_counter()
        params, opt_state, metrics, grad_norm = update(params, opt_state, step_key)
        metrics = {k: float(v) for k, v in metrics._asdict().items()}
        iteration += 1
        record = {"iteration": iteration, **metrics, "grad_norm": float(grad_norm),
                  "seconds": time.perf_counter() - start_time, "time": time.time()}
        with log_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        bar.set_postfix(loss=f"{metrics['loss']:.3f}", err=f"{metrics['body_error_m']:.3f}",
                        replay=f"{metrics['replay_rate']:.2f}")
        bar.update(1)
        if iteration % config.checkpoint_every == 0 and iteration < config.iterations:
            save_run(run_dir, TrainState(params, opt_state, iteration, key), configs)
    bar.close()
    # Saved at the end even when nothing ran: a run stopped at a saved iteration and resumed
    # with that as its --iterations then records the run it is, the same draws and steps as
    # a run asked for that many from the start (at a constant learning rate; a cosine decay,
    # --final-learning-rate, spans the iterations the run was started with).
    final = TrainState(params, opt_state, iteration, key)
    save_run(run_dir, final, configs)
    return final


def argument_parser() -> argparse.ArgumentParser:
    """The command line of `main`; each setting a card reproduces (core.skills.checkpoint's
    TRAIN_FLAGS, SKILL_FLAGS, SIM_FLAGS) is one of its options."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/tracker"))
    parser.add_argument("--iterations", type=int, default=TrainConfig.iterations)
    parser.add_argument("--batch", type=int, default=TrainConfig.batch)
    parser.add_argument("--window", type=int, default=TrainConfig.window)
    parser.add_argument("--truncate-every", type=int, default=TrainConfig.truncate_every)
    parser.add_argument("--learning-rate", type=float, default=TrainConfig.learning_rate)
    parser.add_argument("--final-learning-rate", type=float,
                        default=TrainConfig.final_learning_rate,
                        help="cosine-decay the learning rate to this by the last iteration "
                             "(a run from scratch; default: constant)")
    parser.add_argument("--warmup", type=int, default=TrainConfig.warmup,
                        help="iterations of linear learning-rate warm-up (for --init-from)")
    parser.add_argument("--balance-weight", type=float, default=TrainConfig.balance_weight)
    parser.add_argument("--pos-weight", type=float, default=TrainConfig.pos_weight,
                        help="weight of the world-frame body position term")
    parser.add_argument("--pose-weight", type=float, default=TrainConfig.pose_weight,
                        help="weight of the pelvis-relative, heading-frame position term")
    parser.add_argument("--replay-threshold", type=float,
                        default=TrainConfig.replay_threshold_m,
                        help="demo replay resets a window past this mean body error [m]")
    parser.add_argument("--lead-in", type=int, default=TrainConfig.lead_in,
                        help="up to this many steps of the policy's own tracking (no "
                             "gradient) before each window")
    parser.add_argument("--slow-start-share", type=float, default=TrainConfig.slow_start_share,
                        help="fraction of windows started with their velocities scaled by a "
                             "factor uniform in [0, 1)")
    parser.add_argument("--slow-start-ramp", type=int, default=TrainConfig.slow_start_ramp,
                        help="re-time a slowed window's reference to start at its factor and "
                             "reach full speed over this many steps (0: as it is)")
    parser.add_argument("--clips", nargs="+", default=[],
                        help="train on these library clips only (default: all of them)")
    parser.add_argument("--clip-weights", type=float, nargs="+", default=[],
                        help="sampling weight of each of --clips' windows, in their order "
                             "(default: all equal)")
    parser.add_argument("--pin-feet", action="store_true",
                        help="train on the clips with their stance feet pinned "
                             "(core.data.foot_contact)")
    parser.add_argument("--plans", default=TrainConfig.plans,
                        help="also draw windows from these planner plans (an .npz of "
                             "core.actor.collect_plans)")
    parser.add_argument("--plan-share", type=float, default=TrainConfig.plan_share,
                        help="fraction of the windows drawn from --plans")
    parser.add_argument("--push-share", type=float, default=TrainConfig.push_share,
                        help="fraction of windows in which the pelvis is pushed once by an "
                             "impulse like a hit of the evaluation's box")
    parser.add_argument("--push-every", type=int, default=TrainConfig.push_every,
                        help="push a pushed window again every N control steps (0: once)")
    parser.add_argument("--push-at", choices=("pelvis", "box_hits"), default=TrainConfig.push_at,
                        help="where pushes land: the pelvis, or links as often as boxes hit them")
    parser.add_argument("--push-lead-in", action="store_true",
                        help="push in the lead-in too, on the --push-every rhythm, so that "
                             "windows start part-way through a recovery")
    parser.add_argument("--push-scale", type=float, default=TrainConfig.push_scale,
                        help="impulses this many times the evaluation's box hits")
    parser.add_argument("--push-from-front", type=float, default=TrainConfig.push_from_front,
                        help="share of the pushes from the front, against the body's heading")
    parser.add_argument("--push-grace", type=int, default=TrainConfig.push_grace,
                        help="control steps after each push over which the tracking terms "
                             "ramp back up from 1 / (N + 1) (0: none)")
    parser.add_argument("--push-strike-share", type=float,
                        default=TrainConfig.push_strike_share,
                        help="share of the pushed windows whose first push comes 1..N control "
                             "steps after a foot of the reference strikes the floor")
    parser.add_argument("--push-after-strike", type=int, default=TrainConfig.push_after_strike,
                        help="N of --push-strike-share [control steps]")
    parser.add_argument("--seed", type=int, default=TrainConfig.seed,
                        help="PRNG seed of the initial weights, the warm start and the windows "
                             "(another seed reruns a recipe to see how much runs differ)")
    parser.add_argument("--substeps", type=int, default=SimConfig.substeps)
    parser.add_argument("--solver-iterations", type=int, default=SimConfig.solver_iterations,
                        help="contact-solver iterations per physics step (cost of gradients)")
    parser.add_argument("--limit-total-torque", action="store_true",
                        help="clip the whole PD torque to the limit (DeepMimic), not only the "
                             "stiffness term (SimConfig.limit_total_torque)")
    parser.add_argument("--hidden", type=int, nargs="+", default=list(SkillConfig.hidden))
    parser.add_argument("--action-scale", type=float, default=SkillConfig.action_scale,
                        help="[rad] largest PD target offset from the current joint angles")
    parser.add_argument("--balance-feedback", action="store_true",
                        help="add core/skills/balance.py's hip feedback to the PD targets")
    parser.add_argument("--feedback-on-current", action="store_true",
                        help="the balance feedback compares with the reference of the present "
                             "frame t instead of the target frame t + 1")
    parser.add_argument("--residual-on-feedforward", action="store_true",
                        help="decoder offsets on the target's PD feed-forward instead of on "
                             "the current angles (no warm start then: a zero decoder is it)")
    parser.add_argument("--target-reach", type=float, default=SkillConfig.target_reach_m,
                        help="[m] govern the target to within this of the body, horizontally "
                             "(core/skills/governor.py; default: off)")
    parser.add_argument("--init-from", type=Path, default=None,
                        help="start a new run from this exported checkpoint (e.g. to continue "
                             "the committed one)")
    parser.add_argument("--export", type=Path, default=None,
                        help="after training, write the checkpoint directory here")
    add_cpu_cores_option(parser)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = argument_parser().parse_args(argv)
    pin_to_cores(parse_cores(args.cpu_cores))
    config = replace(TrainConfig(), iterations=args.iterations, batch=args.batch,
                     window=args.window, truncate_every=args.truncate_every,
                     learning_rate=args.learning_rate, warmup=args.warmup,
                     final_learning_rate=args.final_learning_rate,
                     balance_weight=args.balance_weight,
                     pos_weight=args.pos_weight, pose_weight=args.pose_weight,
                     replay_threshold_m=args.replay_threshold, lead_in=args.lead_in,
                     slow_start_share=args.slow_start_share,
                     slow_start_ramp=args.slow_start_ramp,
                     clips=tuple(args.clips), clip_weights=tuple(args.clip_weights),
                     pin_feet=args.pin_feet, plans=args.plans,
                     plan_share=args.plan_share, push_share=args.push_share,
                     push_every=args.push_every, push_at=args.push_at,
                     push_lead_in=args.push_lead_in, push_scale=args.push_scale,
                     push_from_front=args.push_from_front, push_grace=args.push_grace,
                     push_strike_share=args.push_strike_share,
                     push_after_strike=args.push_after_strike, seed=args.seed)
    skill = replace(SkillConfig(), hidden=tuple(args.hidden), action_scale=args.action_scale,
                    balance_feedback=args.balance_feedback,
                    feedback_on_current=args.feedback_on_current,
                    residual_on_feedforward=args.residual_on_feedforward,
                    target_reach_m=args.target_reach)
    sim_config = replace(SimConfig(), substeps=args.substeps,
                         solver_iterations=args.solver_iterations,
                         limit_total_torque=args.limit_total_torque)
    saved = args.run_dir / "progress.json"
    if saved.exists():  # resuming: the run's own settings win over the defaults
        data = load_json(saved)
        # Runs saved before the balance term and the lead-in existed trained without them.
        saved_train = {"balance_weight": 0.0, "lead_in": 0, **data["train"]}
        saved_train["clips"] = tuple(saved_train.get("clips", ()))
        saved_train["clip_weights"] = tuple(saved_train.get("clip_weights", ()))
        config = replace(TrainConfig(**saved_train), iterations=args.iterations)
        skill = SkillConfig(**{**data["skill"], "hidden": tuple(data["skill"]["hidden"])})
        sim_config = SimConfig(**data["sim"])
    start = time.perf_counter()
    state = train(config, skill, sim_config, args.run_dir, init_from=args.init_from)
    print(f"trained to iteration {state.iteration} in {time.perf_counter() - start:.0f} s")
    if args.export is not None:
        from core.skills.checkpoint import export_checkpoint

        export_checkpoint(args.run_dir, args.export)


if __name__ == "__main__":
    main()
