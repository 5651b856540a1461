"""The DDPM noise schedule: forward noising, posteriors and respaced timesteps.

Nothing here knows about the denoiser. Timesteps are integer indices t in [0, N) into the
training schedule, x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps (Ho et al. 2020, eq. 4);
the index -1 stands for the clean data (abar = 1), the target of the last sampling step.
Arrays are float32 and every method is pure and jit-compilable; `Schedule` is a pytree, so
it can be passed to `jax.jit` as an argument.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class ScheduleConfig:
    """How the training noise schedule is built; stored beside checkpoints as JSON."""

    # Number of training diffusion steps N (InsActor / DDPM use 1000).
    num_steps: int = 1000
    # beta at the first step, t = 0 (Ho et al. 2020 and InsActor: 1e-4).
    beta_start: float = 1e-4
    # beta at the last step, t = N - 1 (Ho et al. 2020 and InsActor: 0.02).
    beta_end: float = 0.02
    # Shape of beta over t: "linear" (evenly spaced from beta_start to beta_end) is the only
    # one implemented; the field makes the choice explicit in config.json.
    beta_schedule: Literal["linear"] = "linear"

    def __post_init__(self) -> None:
        if not isinstance(self.num_steps, int) or self.num_steps < 1:
            raise ValueError(f"num_steps must be a positive integer, got {self.num_steps!r}")
        if not 0.0 < self.beta_start <= self.beta_end < 1.0:
            raise ValueError(
                f"need 0 < beta_start <= beta_end < 1, got {self.beta_start}, {self.beta_end}"
            )
        if self.beta_schedule != "linear":
            raise ValueError(f"unknown beta_schedule {self.beta_schedule!r}; only 'linear'")

    def to_json(self) -> str:
        """The config as a JSON object (sorted keys)."""
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ScheduleConfig:
        """Inverse of `to_json`; unknown keys raise TypeError, bad values ValueError."""
        return cls(**json.loads(text))


def _per_example(values: jax.Array, like: jax.Array) -> jax.Array:
    """Reshape per-example values (B,) or () so they broadcast against `like` (B, ...)."""
    return values.reshape(values.shape + (1,) * (like.ndim - values.ndim))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Schedule:
    """Schedule arrays, each (N,) float32, indexed by the timestep t in [0, N)."""

    betas: jax.Array
    alphas_cumprod: jax.Array
    # 1 - abar_t, computed in float64 before the cast: in float32, 1 - abar_t would round
    # the small values near t = 0 (abar_0 = 0.9999) to a few significant digits.
    one_minus_alphas_cumprod: jax.Array

    @classmethod
    def from_config(cls, config: ScheduleConfig) -> Schedule:
        """Build the arrays (in float64, stored as float32)."""
        betas = np.linspace(config.beta_start, config.beta_end, config.num_steps)
        log_alphas_cumprod = np.cumsum(np.log1p(-betas))
        return cls(
            betas=jnp.asarray(betas, jnp.float32),
            alphas_cumprod=jnp.asarray(np.exp(log_alphas_cumprod), jnp.float32),
            one_minus_alphas_cumprod=jnp.asarray(-np.expm1(log_alphas_cumprod), jnp.float32),
        )

    @property
    def num_steps(self) -> int:
        """N, the number of training steps (static: it is an array shape)."""
        return self.betas.shape[0]

    def alpha_bar(self, t: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(abar_t, 1 - abar_t) for integer t of any shape; t = -1 gives (1, 0), clean data."""
        t = jnp.asarray(t)
        clean = t < 0
        # Clamp the index and select with where(): no out-of-range gather, no NaN * 0.
        index = jnp.clip(t, 0, self.num_steps - 1)
        abar = jnp.where(clean, 1.0, self.alphas_cumprod[index])
        one_minus_abar = jnp.where(clean, 0.0, self.one_minus_alphas_cumprod[index])
        return abar, one_minus_abar

    def q_sample(self, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
        """Forward noising x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise.

        x0, noise: (B, ...); t: (B,) or () integer. Returns (B, ...).
        """
        abar, one_minus_abar = self.alpha_bar(t)
        return (
            _per_example(jnp.sqrt(abar), x0) * x0
            + _per_example(jnp.sqrt(one_minus_abar), x0) * noise
        )

    def noise_from_x0(self, x_t: jax.Array, t: jax.Array, x0: jax.Array) -> jax.Array:
        """The noise implied by a clean estimate: eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t).

        x_t, x0: (B, ...); t: (B,) or () with t >= 0 (at t = -1 the noise is undefined).
        """
        abar, one_minus_abar = self.alpha_bar(t)
        return (x_t - _per_example(jnp.sqrt(abar), x_t) * x0) / _per_example(
            jnp.sqrt(one_minus_abar), x_t
        )

    def posterior_mean_variance(
        self, x0: jax.Array, x_t: jax.Array, t: jax.Array, s: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """Mean and variance of q(x_s | x_t, x0) for s < t (default s = t - 1).

        Ho et al. 2020, eqs. 6-7, with the one-step beta_t replaced by
        beta_{t|s} = 1 - abar_t / abar_s so that respaced (s < t - 1) steps are exact too.
        x0, x_t: (B, ...); t, s: (B,) or () integer, s = -1 for the clean data.
        Returns mean (B, ...) and variance broadcastable to it, (B, 1, ...).
        """
        t = jnp.asarray(t)
        s = t - 1 if s is None else jnp.asarray(s)
        abar_t, one_minus_abar_t = self.alpha_bar(t)
        abar_s, one_minus_abar_s = self.alpha_bar(s)
        # Adjacent steps take beta_t itself: 1 - abar_t / abar_s in float32 would keep only
        # ~3 of its 7 significant digits.
        beta_ts = jnp.where(
            s == t - 1, self.betas[jnp.clip(t, 0, self.num_steps - 1)], 1.0 - abar_t / abar_s
        )
        coef_x0 = jnp.sqrt(abar_s) * beta_ts / one_minus_abar_t
        coef_xt = jnp.sqrt(1.0 - beta_ts) * one_minus_abar_s / one_minus_abar_t
        variance = one_minus_abar_s / one_minus_abar_t * beta_ts
        mean = _per_example(coef_x0, x0) * x0 + _per_example(coef_xt, x_t) * x_t
        return mean, _per_example(variance, x_t)

    def respaced(self, num_sampling_steps: int) -> jax.Array:
        """Descending timesteps (K,) int32 for a K-step sampler, from N - 1 down to 0.

        Evenly spaced with both ends included ("linspace" in Lin et al. 2024, table 2), so
        the first step starts where the training noise is largest and the last one denoises
        from t = 0 to the clean data. K = N gives every step. K is static.
        """
        n = self.num_steps
        if not 1 <= num_sampling_steps <= n:
            raise ValueError(f"num_sampling_steps must be in [1, {n}], got {num_sampling_steps}")
        # floor(x + 0.5), not np.round: banker's rounding could merge neighbours (1.5, 2.5).
        steps = np.floor(np.linspace(n - 1, 0, num_sampling_steps) + 0.5).astype(np.int32)
        return jnp.asarray(steps)
