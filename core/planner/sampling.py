"""Samplers for an x0-predicting denoiser: DDPM, DDIM, classifier-free guidance, inpainting.

A denoiser is any function `x0_fn(x_t, t, cond) -> x0_hat` with x_t, x0_hat (B, T, D)
(frames x features), t (B,) int32 training timesteps in [0, N) and `cond` a pytree whose
leaves all have the batch axis first (text features, their mask, the frame mask the network
attends with, ...). The samplers know nothing else about it; they only need the `Schedule`.

Each sampler is one `jax.lax.scan` over respaced timesteps (t_i, s_i), s_i = t_{i+1} and
s_{K-1} = -1 (clean). One step, with one PRNG key per step split from the caller's key:
    1. inpainting: the known entries of x_t are replaced by the known values noised to t;
    2. x0_hat = x0_fn(x_t, t, cond);
    3. x_s from (x_t, x0_hat) by the DDPM posterior or the DDIM update;
    4. padded frames are set back to zero.
After the loop the known entries are restored exactly, then padded frames zeroed again.
Everything is pure and jit-compilable; `x0_fn`, `shape` and the step count are static.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import jax
import jax.numpy as jnp

from core.planner.schedule import Schedule

Cond = Any  # a pytree of arrays, each with the batch axis first (or None)
# (x_t (B, T, D), t (B,) int32, cond) -> x0_hat (B, T, D)
X0Fn = Callable[[jax.Array, jax.Array, Cond], jax.Array]
# (x_t (B, T, D), t (B,) int32, cond, drop_cond (B,) bool) -> x0_hat (B, T, D); where
# drop_cond is True the network ignores `cond` (e.g. swaps in a learned null text embedding).
DroppableX0Fn = Callable[[jax.Array, jax.Array, Cond, jax.Array], jax.Array]
# (x_t, x0_hat, t, s, key) -> x_s, all (B, T, D) except t, s (B,) and the key.
_StepFn = Callable[[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


@dataclass(frozen=True)
class SamplerConfig:
    """How plans are sampled at inference; stored beside checkpoints as JSON."""

    # "ddim" (Song et al. 2021) or "ddpm" (ancestral sampling, Ho et al. 2020).
    method: Literal["ddim", "ddpm"] = "ddim"
    # Respaced denoising steps; InsActor's code samples with DDIM in 50 steps.
    num_steps: int = 50
    # DDIM stochasticity: 0 is deterministic (InsActor), 1 is the DDPM posterior variance.
    # Unused by "ddpm".
    eta: float = 0.0
    # Classifier-free guidance scale, consumed by `classifier_free_guidance` when the caller
    # builds the denoiser (InsActor evaluates with 2.5; 1 is the conditional model alone).
    guidance_scale: float = 2.5

    def __post_init__(self) -> None:
        if self.method not in ("ddim", "ddpm"):
            raise ValueError(f"unknown method {self.method!r}; expected 'ddim' or 'ddpm'")
        if not isinstance(self.num_steps, int) or self.num_steps < 1:
            raise ValueError(f"num_steps must be a positive integer, got {self.num_steps!r}")
        if self.eta < 0.0:
            raise ValueError(f"eta must be >= 0, got {self.eta}")

    def to_json(self) -> str:
        """The config as a JSON object (sorted keys)."""
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> SamplerConfig:
        """Inverse of `to_json`; unknown keys raise TypeError, bad values ValueError."""
        return cls(**json.loads(text))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Inpainting:
    """Known entries of the sample: where `mask` is True, the result takes `values`.

    mask: bool, broadcastable to the sample (B, T, D), e.g. (B, T, D) or (T, D);
    values: (B, T, D); entries outside the mask are never read (NaN there is harmless).
    release: int, broadcastable like mask, or None (every entry hard). An entry with
    release r > 0 is a guide, not a constraint: it is inpainted only at steps t >= r, left
    to the network below, and not restored at the end. Entries with release 0 are hard.
    """

    mask: jax.Array
    values: jax.Array
    release: jax.Array | None = None

    def _active(self, t: jax.Array) -> jax.Array:
        if self.release is None:
            return self.mask
        return jnp.logical_and(self.mask, t[:, None, None] >= self.release)

    def replace_noised(
        self, schedule: Schedule, x_t: jax.Array, t: jax.Array, key: jax.Array
    ) -> jax.Array:
        """x_t with its known entries (those still held at step t) replaced by the known
        values noised to step t.

        The replacement of Diffuser (Janner et al. 2022) and RePaint (Lugmayr et al. 2022,
        eq. 8, without resampling): the network sees known entries at the noise level it
        was trained for. x_t (B, T, D), t (B,). Fresh noise at every step, as in RePaint.
        """
        noised = schedule.q_sample(self.values, t, jax.random.normal(key, x_t.shape, x_t.dtype))
        return jnp.where(self._active(t), noised, x_t)

    def restore(self, x: jax.Array) -> jax.Array:
        """x with its hard known entries set to the known values exactly, (B, T, D)."""
        hard = self.mask if self.release is None else jnp.logical_and(self.mask,
                                                                     self.release <= 0)
        return jnp.where(hard, self.values, x)


def classifier_free_guidance(x0_fn: DroppableX0Fn, scale: float | jax.Array) -> X0Fn:
    """Wrap a denoiser trained with condition dropout into a guided one (Ho & Salimans 2022).

    x0 = x0_uncond + scale * (x0_cond - x0_uncond), written as
    x0_cond + (scale - 1) * (x0_cond - x0_uncond) so that scale = 1 returns the conditional
    prediction bit for bit. The conditional and unconditional halves go through the network
    as one batch of 2B (one call per step), told apart by `drop_cond`. `scale` may be traced.
    """

    def guided(x_t: jax.Array, t: jax.Array, cond: Cond) -> jax.Array:
        batch = x_t.shape[0]

        def twice(leaf: jax.Array) -> jax.Array:
            return jnp.concatenate([leaf, leaf], axis=0)

        drop_cond = jnp.arange(2 * batch) >= batch  # first half conditional, second dropped
        both = x0_fn(twice(x_t), twice(t), jax.tree_util.tree_map(twice, cond), drop_cond)
        x0_cond, x0_uncond = both[:batch], both[batch:]
        return x0_cond + (scale - 1.0) * (x0_cond - x0_uncond)

    return guided


def ddpm_step(
    schedule: Schedule,
    x_t: jax.Array,
    x0_hat: jax.Array,
    t: jax.Array,
    s: jax.Array,
    key: jax.Array,
) -> jax.Array:
    """Ancestral step: draw x_s ~ q(x_s | x_t, x0 = x0_hat) (Ho et al. 2020, eq. 6).

    x_t, x0_hat (B, T, D); t, s (B,) with s < t. At s = -1 the variance is zero.
    """
    mean, variance = schedule.posterior_mean_variance(x0_hat, x_t, t, s)
    return mean + jnp.sqrt(variance) * jax.random.normal(key, x_t.shape, x_t.dtype)


def ddim_step(
    schedule: Schedule,
    x_t: jax.Array,
    x0_hat: jax.Array,
    t: jax.Array,
    s: jax.Array,
    key: jax.Array,
    eta: float | jax.Array = 0.0,
) -> jax.Array:
    """DDIM step (Song et al. 2021, eq. 12), from the x0 estimate and the noise it implies.

    x_s = sqrt(abar_s) x0_hat + sqrt(1 - abar_s - sigma^2) eps_hat + sigma z, with
    sigma^2 = eta^2 (1 - abar_s) / (1 - abar_t) (1 - abar_t / abar_s) (eq. 16), which is
    eta^2 times the DDPM posterior variance. x_t, x0_hat (B, T, D); t, s (B,) with s < t.
    """
    abar_s, one_minus_abar_s = schedule.alpha_bar(s)
    eps_hat = schedule.noise_from_x0(x_t, t, x0_hat)
    _, posterior_variance = schedule.posterior_mean_variance(x0_hat, x_t, t, s)
    sigma2 = eta**2 * posterior_variance  # (B, 1, 1): per example, broadcast over frames
    sqrt_abar_s = jnp.sqrt(abar_s).reshape(sigma2.shape)
    # max(., 0): float rounding must not push the square root's argument below zero.
    direction = jnp.sqrt(jnp.maximum(one_minus_abar_s.reshape(sigma2.shape) - sigma2, 0.0))
    z = jax.random.normal(key, x_t.shape, x_t.dtype)
    return sqrt_abar_s * x0_hat + direction * eps_hat + jnp.sqrt(sigma2) * z


def _zero_padding(x: jax.Array, frame_mask: jax.Array | None) -> jax.Array:
    """x (B, T, D) with the frames where frame_mask (B, T) is False set to zero."""
    return x if frame_mask is None else jnp.where(frame_mask[..., None], x, 0.0)


def _sample_loop(
    schedule: Schedule,
    x0_fn: X0Fn,
    step: _StepFn,
    key: jax.Array,
    shape: tuple[int, int, int],
    cond: Cond,
    num_steps: int,
    frame_mask: jax.Array | None,
    inpaint: Inpainting | None,
) -> jax.Array:
    """The loop shared by the samplers (see the module docstring); returns (B, T, D)."""
    batch = shape[0]
    timesteps = schedule.respaced(num_steps)
    targets = jnp.concatenate([timesteps[1:], jnp.full((1,), -1, jnp.int32)])
    key_init, key_loop = jax.random.split(key)
    x_init = _zero_padding(jax.random.normal(key_init, shape), frame_mask)

    def body(
        x_t: jax.Array, step_in: tuple[jax.Array, jax.Array, jax.Array]
    ) -> tuple[jax.Array, None]:
        t, s, step_key = step_in
        key_inpaint, key_step = jax.random.split(step_key)
        t_batch = jnp.full((batch,), t)
        if inpaint is not None:
            x_t = inpaint.replace_noised(schedule, x_t, t_batch, key_inpaint)
        x0_hat = x0_fn(x_t, t_batch, cond)
        x_s = step(x_t, x0_hat, t_batch, jnp.full((batch,), s), key_step)
        return _zero_padding(x_s, frame_mask), None

    step_keys = jax.random.split(key_loop, num_steps)
    x, _ = jax.lax.scan(body, x_init, (timesteps, targets, step_keys))
    if inpaint is not None:
        x = inpaint.restore(x)
    return _zero_padding(x, frame_mask)


def ddpm_sample(
    schedule: Schedule,
    x0_fn: X0Fn,
    key: jax.Array,
    shape: tuple[int, int, int],
    cond: Cond = None,
    *,
    num_steps: int | None = None,
    frame_mask: jax.Array | None = None,
    inpaint: Inpainting | None = None,
) -> jax.Array:
    """DDPM ancestral sampling (Ho et al. 2020, Algorithm 2) with an x0-predicting denoiser.

    shape: (B, T, D), static; num_steps: respaced steps, default every training step (the
    posterior stays exact for respaced steps, see `Schedule.posterior_mean_variance`);
    frame_mask: (B, T) bool, False on padding, which stays zero; inpaint: known entries.
    Returns the sample x0 (B, T, D).
    """

    def step(
        x_t: jax.Array, x0_hat: jax.Array, t: jax.Array, s: jax.Array, step_key: jax.Array
    ) -> jax.Array:
        return ddpm_step(schedule, x_t, x0_hat, t, s, step_key)

    steps = schedule.num_steps if num_steps is None else num_steps
    return _sample_loop(schedule, x0_fn, step, key, shape, cond, steps, frame_mask, inpaint)


def ddim_sample(
    schedule: Schedule,
    x0_fn: X0Fn,
    key: jax.Array,
    shape: tuple[int, int, int],
    cond: Cond = None,
    *,
    num_steps: int = 50,
    eta: float | jax.Array = 0.0,
    frame_mask: jax.Array | None = None,
    inpaint: Inpainting | None = None,
) -> jax.Array:
    """DDIM sampling (Song et al. 2021) in `num_steps` respaced steps; eta 0 is deterministic
    given the initial noise, eta 1 matches `ddpm_sample` with the same key.

    shape: (B, T, D), static; frame_mask: (B, T) bool, False on padding, which stays zero;
    inpaint: known entries. Returns the sample x0 (B, T, D).
    """

    def step(
        x_t: jax.Array, x0_hat: jax.Array, t: jax.Array, s: jax.Array, step_key: jax.Array
    ) -> jax.Array:
        return ddim_step(schedule, x_t, x0_hat, t, s, step_key, eta)

    return _sample_loop(schedule, x0_fn, step, key, shape, cond, num_steps, frame_mask, inpaint)


def sample(
    schedule: Schedule,
    config: SamplerConfig,
    x0_fn: X0Fn,
    key: jax.Array,
    shape: tuple[int, int, int],
    cond: Cond = None,
    *,
    frame_mask: jax.Array | None = None,
    inpaint: Inpainting | None = None,
) -> jax.Array:
    """Sample with the method, step count and eta of `config` (guidance is applied by the
    caller when it builds `x0_fn`, see `classifier_free_guidance`). Returns (B, T, D)."""
    if config.method == "ddpm":
        return ddpm_sample(
            schedule,
            x0_fn,
            key,
            shape,
            cond,
            num_steps=config.num_steps,
            frame_mask=frame_mask,
            inpaint=inpaint,
        )
    return ddim_sample(
        schedule,
        x0_fn,
        key,
        shape,
        cond,
        num_steps=config.num_steps,
        eta=config.eta,
        frame_mask=frame_mask,
        inpaint=inpaint,
    )
