"""The skill CVAE: encoder q(z | s_t, s*_{t+1}) and decoder p(a | s_t, z) (InsActor, Sec. 3.3).

Inputs are normalised with fixed statistics of the motion library (saved with the weights).
The decoder's action is a change of PD targets relative to the current simulated joint
angles: an output of zero holds the present pose, so outputs stay small and well scaled.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp

from core.character.skeleton import SKELETON
from core.skills.observation import STATE_SIZE

JOINTS = SKELETON.act_size  # 28
SIM_INPUT_SIZE = STATE_SIZE + 2 * JOINTS  # link features + joint angles + joint rates
TARGET_INPUT_SIZE = STATE_SIZE + JOINTS  # target link features + joint-angle differences


@dataclass(frozen=True)
class SkillConfig:
    """Sizes of the CVAE and the weight of its prior term."""

    hidden: tuple[int, ...] = (512, 512, 512)  # MLP widths, encoder and decoder (paper: 3 x 512)
    latent: int = 64  # skill embedding size (paper: 64)
    # lambda (paper: 0.01) on KL(q(z|s,s*) || N(0, I)) per latent dimension (the summed KL
    # over 64 dims against our per-step RMS losses collapsed the posterior: 0.06 nats in
    # all after 330 iterations of an earlier run, leaving the decoder blind to the target).
    kl_weight: float = 0.01
    action_scale: float = 0.5  # [rad] decoder output (tanh) times this = PD target offset
    # Add core/skills/balance.py's hand-written hip feedback to the PD targets (not in the
    # paper): the decoder then learns a residual on a controller that stays up longer.
    balance_feedback: bool = False
    # The feedback compares with the reference of the present instant (frame t) instead of
    # the target frame t + 1 (checkpoints before session 9 did the latter).
    feedback_on_current: bool = False
    # Offsets on the target's PD feed-forward q*_{t+1} + kd/kp qd*_{t+1} instead of on the
    # current angles (not in the paper): the untrained network is then the hand-written
    # controller (which the warm start otherwise imitates, clipped to action_scale).
    residual_on_feedforward: bool = False
    # [m] the reference governor (core/skills/governor.py, not in the paper): a target whose
    # pelvis is farther than this from the simulated one, horizontally, is moved towards the
    # body until it is this far. None: off (every checkpoint before session 41).
    target_reach_m: float | None = None

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> SkillConfig:
        data = json.loads(text)
        data["hidden"] = tuple(data["hidden"])
        return cls(**data)


SMALL_INIT = nn.initializers.variance_scaling(0.01, "fan_in", "truncated_normal")


class MLP(nn.Module):
    """ELU MLP whose last layer starts small (or at zero) so initial outputs are near zero."""

    hidden: tuple[int, ...]
    out: int
    output_init: nn.initializers.Initializer = SMALL_INIT

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.elu(nn.Dense(width)(x))
        return nn.Dense(self.out, kernel_init=self.output_init)(x)


class SkillCVAE(nn.Module):
    """Encoder and decoder; `__call__` runs both (used for initialisation)."""

    config: SkillConfig

    def setup(self) -> None:
        self.encoder = MLP(self.config.hidden, 2 * self.config.latent)
        # With `residual_on_feedforward` the decoder starts silent, offsets of exactly zero:
        # the hand-written controller, which a small random start made fall 0.28 s sooner
        # (docs/tracker.md, session 9). Its last layer still gets gradients.
        self.decoder = MLP(self.config.hidden, JOINTS,
                           nn.initializers.zeros if self.config.residual_on_feedforward
                           else SMALL_INIT)

    def encode(self, sim: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Posterior mean and log-variance (..., latent) from normalised sim (..., 251) and
        target (..., 223) features."""
        out = self.encoder(jnp.concatenate([sim, target], axis=-1))
        mean, log_var = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_var, -10.0, 5.0)

    def decode(self, sim: jax.Array, z: jax.Array) -> jax.Array:
        """PD target offsets (..., 28) [rad] from normalised sim features and a skill z."""
        raw = self.decoder(jnp.concatenate([sim, z], axis=-1))
        return self.config.action_scale * jnp.tanh(raw)

    def __call__(self, sim: jax.Array, target: jax.Array) -> jax.Array:
        mean, _ = self.encode(sim, target)
        return self.decode(sim, mean)


def reparameterize(key: jax.Array, mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """z = mean + sigma * eps, eps ~ N(0, I) (Kingma & Welling 2014)."""
    return mean + jnp.exp(0.5 * log_var) * jax.random.normal(key, mean.shape)


def kl_to_standard_normal(mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """KL(N(mean, exp(log_var)) || N(0, I)) summed over the last axis, closed form."""
    return 0.5 * jnp.sum(jnp.exp(log_var) + mean**2 - 1.0 - log_var, axis=-1)
