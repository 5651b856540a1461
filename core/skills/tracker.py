"""Closed-loop skill tracking: one control step of (encode, decode, simulate) (Algorithm 1).

    z_t  = encoder(sim state s_t, planned / reference state s*_{t+1})
    a_t  = decoder(s_t, z_t)                 PD targets = sim joint angles + a_t
                                             (or the target's PD feed-forward + a_t)
    s_t+1 = physics(s_t, a_t)                8 Brax substeps at 240 Hz (docs/physics.md)

Training, evaluation and the live actor all run this same function.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from core.character.skeleton import SKELETON
from core.sim.assist import NO_ASSIST, AssistConfig, RootState
from core.sim.simulator import (
    SimConfig,
    control_step,
    humanoid_q,
    humanoid_qd,
    link_frames,
    link_velocities,
)
from core.skills.balance import balance_feedback
from core.skills.governor import governed_target
from core.skills.model import SkillConfig, SkillCVAE, kl_to_standard_normal, reparameterize
from core.skills.observation import LinkState, observe

_KP, _KD, _ = SKELETON.hinge_gains


class Normalizer(NamedTuple):
    """Fixed input statistics (computed from the motion library) for the CVAE's inputs."""

    sim_mean: jax.Array  # (251,)
    sim_std: jax.Array  # (251,)
    target_mean: jax.Array  # (223,)
    target_std: jax.Array  # (223,)


class TrackTarget(NamedTuple):
    """The next planned / reference frame the tracker is asked to reach (frame t + 1), and
    the planned / reference link states of the present instant (frame t)."""

    links: LinkState  # world-frame link states (13, ...) of frame t + 1
    joints: jax.Array  # (28,) [rad] hinge angles of frame t + 1
    rates: jax.Array  # (28,) [rad/s] hinge rates of frame t + 1
    # World-frame link states (13, ...) of frame t. The balance feedback compares the
    # simulated state with the reference of the same instant (its gains were tuned so);
    # against frame t + 1 the hand-written controller falls 0.33 s sooner (docs/tracker.md).
    current: LinkState


def reference_target(links: LinkState, q: jax.Array, qd: jax.Array) -> TrackTarget:
    """Time-major targets (T, ...) for reference frames' link states (T, 13, ...), q (T, 35)
    and qd (T, 34): entry i asks for frame i from frame i - 1 (entry 0 from frame 0 itself),
    so stepping from frame t tracks entry t + 1."""
    previous = np.maximum(np.arange(links.pos.shape[0]) - 1, 0)  # works on numpy and jax
    current = jax.tree.map(lambda x: x[previous], links)
    return TrackTarget(links, q[:, 7:], qd[:, 6:], current)


def pd_feedforward_targets(joints: jax.Array, rates: jax.Array) -> jax.Array:
    """PD targets (..., 28) [rad] that track hinge angles and rates (..., 28): the angle
    plus (kd / kp) x the rate, so that at the reference state the PD torque
    kp (q* - q) + kd (qd* - qd) tracks the reference velocity instead of braking to rest."""
    return joints + jnp.asarray(_KD / _KP, jnp.float32) * rates


class StepInfo(NamedTuple):
    """What one tracking step produced, for losses and logging."""

    pd_targets: jax.Array  # (28,) [rad]
    z: jax.Array  # (latent,)
    kl: jax.Array  # () nats


def sim_link_state(state: Any) -> LinkState:
    """The humanoid's world-frame link states from a Brax pipeline state."""
    pos, rot = link_frames(state)
    vel, ang = link_velocities(state)
    return LinkState(pos, rot, vel, ang)


def sim_features(sim: LinkState, target: TrackTarget, q: jax.Array, qd: jax.Array
                 ) -> tuple[jax.Array, jax.Array]:
    """Unnormalised CVAE inputs: sim (251,) = link features + joint angles + joint rates,
    target (223,) = next target link features + (target - sim) joint angles, in the sim
    heading frame. The joint-angle difference is what a PD target offset must undo, so the
    encoder gets it directly instead of having to infer it from 6D link rotations."""
    sim_obs, target_obs = observe(sim, target.links)
    return (jnp.concatenate([sim_obs, q[7:], qd[6:]], axis=-1),
            jnp.concatenate([target_obs, target.joints - q[7:]], axis=-1))


def normalized_inputs(norm: Normalizer, sim: LinkState, target: TrackTarget, q: jax.Array,
                      qd: jax.Array) -> tuple[jax.Array, jax.Array]:
    sim_in, target_in = sim_features(sim, target, q, qd)
    return (sim_in - norm.sim_mean) / norm.sim_std, (target_in - norm.target_mean) / norm.target_std


def policy(model: SkillCVAE, params: Any, norm: Normalizer, state: Any, target: TrackTarget,
           key: jax.Array | None) -> StepInfo:
    """PD targets for tracking `target` from `state`; z is sampled when `key` is given,
    the posterior mean otherwise. With `SkillConfig.target_reach_m` the target is governed
    first (core/skills/governor.py)."""
    q, qd = humanoid_q(state), humanoid_qd(state)
    sim = sim_link_state(state)
    if model.config.target_reach_m is not None:
        target = governed_target(target, sim.pos[0], model.config.target_reach_m)
    sim_in, target_in = normalized_inputs(norm, sim, target, q, qd)
    mean, log_var = model.apply(params, sim_in, target_in, method=SkillCVAE.encode)
    z = mean if key is None else reparameterize(key, mean, log_var)
    targets = offset_base(model.config, q, target) + model.apply(params, sim_in, z,
                                                                 method=SkillCVAE.decode)
    if model.config.balance_feedback:
        ref = target.current if model.config.feedback_on_current else target.links
        targets = targets + balance_feedback(sim, ref)
    return StepInfo(targets, z, kl_to_standard_normal(mean, log_var))


def offset_base(config: SkillConfig, q: jax.Array, target: TrackTarget) -> jax.Array:
    """(28,) [rad] what the decoder's offsets are added to: the current hinge angles, or
    with `residual_on_feedforward` the target's PD feed-forward (then a zero decoder is
    the hand-written controller, and the network learns a residual on it)."""
    if config.residual_on_feedforward:
        return pd_feedforward_targets(target.joints, target.rates)
    return q[7:]


def decode_skill(model: SkillCVAE, params: Any, norm: Normalizer, state: Any,
                 z: jax.Array) -> jax.Array:
    """PD targets (28,) [rad] for a given skill z (e.g. sampled from the prior)."""
    q, qd = humanoid_q(state), humanoid_qd(state)
    sim = sim_link_state(state)
    here = TrackTarget(sim, q[7:], qd[6:], sim)
    sim_in, _ = normalized_inputs(norm, sim, here, q, qd)
    return offset_base(model.config, q, here) + model.apply(params, sim_in, z,
                                                            method=SkillCVAE.decode)


def reference_root(target: TrackTarget) -> RootState:
    """The reference pelvis of the present instant (frame t), what the root assist holds."""
    links = target.current
    return RootState(links.pos[0], links.rot[0], links.vel[0], links.ang[0])


def track(sim_config: SimConfig, sys: Any, model: SkillCVAE, params: Any, norm: Normalizer,
          state: Any, target: TrackTarget, key: jax.Array | None,
          assist: AssistConfig = NO_ASSIST) -> tuple[Any, StepInfo]:
    """One closed-loop control step towards `target` (the next planned frame), with the
    optional root assist towards the reference pelvis of the present instant
    (`reference_root`, core/sim/assist.py)."""
    info = policy(model, params, norm, state, target, key)
    return control_step(sim_config, sys, state, info.pd_targets, assist,
                        reference_root(target)), info

