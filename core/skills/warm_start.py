"""Supervised warm start of the skill CVAE, before training through the physics.

A randomly initialised decoder outputs zero offsets, i.e. "hold the current pose", and
back-propagation through contact-rich physics improves it only slowly on two CPU cores
(about 0.01 m of body error per 300 iterations, measured). So a new run first fits the
CVAE, without any simulation, to the controller a hand-written tracker would use: PD targets
at the next reference joint angles plus a damping feed-forward,

    target = q*_{t+1} + (kd / kp) * qd*_{t+1}

which makes the PD torque kp (q* - q) + kd (qd* - qd) (tracking the reference velocity
instead of braking to rest). Inputs are reference frames with noise on the joint angles
(link states recomputed by forward kinematics), so the fit also covers states off the
reference. The physics training then only has to learn what plain PD lacks: balance.
The squared error is summed over the 28 joints (a Gaussian likelihood's scale) so that the
KL term, lambda per latent dimension as in training, does not outweigh it: with a mean the
posterior collapsed (0.0005 nats) and the decoder learnt one average offset.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from core.character.kinematics import forward_kinematics
from core.skills.model import SkillCVAE, kl_to_standard_normal, reparameterize
from core.skills.observation import LinkState
from core.skills.references import ReferenceBank, window_starts
from core.skills.tracker import (
    Normalizer,
    normalized_inputs,
    offset_base,
    pd_feedforward_targets,
    reference_target,
)


def make_warm_start_loss(model: SkillCVAE, bank: ReferenceBank, norm: Normalizer,
                         kl_weight: float, angle_noise: float):
    """loss(params, key, frame) for one reference frame index -> (scalar, offset error)."""

    def loss(params: Any, key: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
        noise_key, z_key = jax.random.split(key)
        q = bank.q[t].at[7:].add(angle_noise * jax.random.normal(noise_key, (28,)))
        pos, rot = forward_kinematics(q)
        sim = LinkState(pos, rot, bank.links.vel[t], bank.links.ang[t])
        q_pair, qd_pair, links_pair = bank.window(t, 2)  # frames t and t + 1
        target = jax.tree.map(lambda x: x[1], reference_target(links_pair, q_pair, qd_pair))
        sim_in, target_in = normalized_inputs(norm, sim, target, q, bank.qd[t])
        mean, log_var = model.apply(params, sim_in, target_in, method=SkillCVAE.encode)
        z = reparameterize(z_key, mean, log_var)
        offsets = model.apply(params, sim_in, z, method=SkillCVAE.decode)
        wanted = (pd_feedforward_targets(target.joints, target.rates)
                  - offset_base(model.config, q, target))
        wanted = jnp.clip(wanted, -0.9 * model.config.action_scale, 0.9 * model.config.action_scale)
        squared = jnp.sum((offsets - wanted) ** 2)  # summed over joints: see module doc
        kl = kl_to_standard_normal(mean, log_var) / model.config.latent
        return squared + kl_weight * kl, jnp.sqrt(squared / wanted.shape[-1])

    return loss


def warm_start(params: Any, model: SkillCVAE, bank: ReferenceBank, norm: Normalizer,
               key: jax.Array, steps: int, batch: int = 256, learning_rate: float = 1e-3,
               angle_noise: float = 0.1, progress: bool = True) -> tuple[Any, float]:
    """Fit `params` to the PD feed-forward controller; returns (params, final RMS offset
    error [rad])."""
    frames = jnp.asarray(window_starts(bank, 2))
    loss = make_warm_start_loss(model, bank, norm, model.config.kl_weight, angle_noise)
    optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, steps))

    def batch_loss(params, key):
        pick, noise = jax.random.split(key)
        t = jax.random.choice(pick, frames, (batch,))
        values, errors = jax.vmap(loss, in_axes=(None, 0, 0))(
            params, jax.random.split(noise, batch), t)
        return values.mean(), jnp.sqrt(jnp.mean(errors**2))

    @jax.jit
    def update(params, opt_state, key):
        (_, error), grads = jax.value_and_grad(batch_loss, has_aux=True)(params, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, error

    opt_state = optimizer.init(params)
    errors = []
    for k in tqdm(jax.random.split(key, steps), desc="warm start", disable=not progress,
                  dynamic_ncols=True):
        params, opt_state, error = update(params, opt_state, k)
        errors.append(float(error))
    return params, float(np.mean(errors[-20:])) if errors else float("nan")
