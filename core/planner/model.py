"""The planner's denoiser: a text-conditioned transformer over motion frames, predicting x0.

    tokens (B, L, 384) frozen MiniLM features --Dense--> 4 trainable self-attention layers
        -> text context (B, L, Dt) and its masked mean (B, Dt)           [once per plan]
    x_t (B, T, F) --patches of p frames--> Dense -> + sinusoidal position (B, T/p, D)
        -> N blocks [self-attention over frames, cross-attention to the text, MLP], each
           sub-layer pre-LayerNorm modulated by (shift, scale, gate) from the conditioning
           vector c = MLP(sinusoid(t)) + Dense(text mean): adaLN-Zero (Peebles & Xie 2023,
           DiT), the role of MotionDiffuse's "stylization" blocks
        -> modulated LayerNorm -> Dense (zero-initialised) -> x0_hat (B, T, F)

x0 prediction as in InsActor / MDM (Tevet et al. 2023). Variable length by a frame mask:
padded frames are zeroed on input and output, and are masked out as attention keys with
`jnp.where` (never multiplication, which would leak NaN); a padded frame can therefore not
change any valid output. Classifier-free guidance (Ho & Salimans 2022): where `drop_cond`
is True the text context is replaced by a learned null token, so the output does not depend
on the text at all.

Default size (latent 256, 4 layers, 4 heads, MLP 512, 2 frames per token; 8.2 M parameters)
is set by the 2-core development CPU, not by the paper (8 layers, latent 512): a training
step at batch 32 must take ~1-2 s so that ~6000 steps (~65 epochs of the 2,883 train pairs)
fit in 2-3 hours, and a guided 50-step DDIM plan (each step a batch of 2 through the
network) should take under a second. Pairing frames into tokens (like DiT's patches) halves
the sequence to 98 tokens; the motion is smooth at 30 fps, and the output layer
(256 -> 2 x 99) is not a bottleneck. Measured on that CPU while another training job shared
it (load ~5): training step at batch 32 1.3-1.8 s; 196-frame plan, 50 DDIM steps with
guidance, 0.79 s (one token per frame: 2.0-2.5 s). The text side follows the paper: frozen
token features + 4 trainable transformer layers.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from core.planner.features import FEATURE_SIZE

# Attention logits of masked keys; finite, so a row with every key masked stays finite.
MASKED_LOGIT = -1e9


@dataclass(frozen=True)
class DenoiserConfig:
    """Network shape; stored in the checkpoint's config.json."""

    # Per-frame feature size F (core.planner.features.FEATURE_SIZE).
    feature_size: int = FEATURE_SIZE
    # Longest sequence [frames at 30 fps] (InsActor / HumanML3D: 196); sets the input shape.
    max_frames: int = 196
    # Consecutive frames per transformer token (1 = one token per frame, as MotionDiffuse).
    frames_per_token: int = 2
    # Width of the motion transformer (paper: 512).
    latent: int = 256
    # Motion transformer blocks (paper: 8 in the text, 4 in its public code).
    layers: int = 4
    # Attention heads in the motion blocks.
    heads: int = 4
    # Hidden width of each motion block's MLP.
    ff: int = 512
    # Width of the frozen text features (all-MiniLM-L6-v2: 384).
    text_input: int = 384
    # Text tokens per caption, [CLS] and [SEP] included (corpus captions have at most 36).
    text_tokens: int = 40
    # Width of the trainable text layers (paper: 256).
    text_latent: int = 256
    # Trainable transformer layers on top of the frozen text features (paper: 4).
    text_layers: int = 4
    # Attention heads in the text layers.
    text_heads: int = 4
    # Hidden width of the text layers' MLPs.
    text_ff: int = 512

    def __post_init__(self) -> None:
        if self.max_frames % self.frames_per_token:
            raise ValueError(f"max_frames {self.max_frames} is not a multiple of "
                             f"frames_per_token {self.frames_per_token}")
        for width, heads in ((self.latent, self.heads), (self.text_latent, self.text_heads)):
            if width % heads:
                raise ValueError(f"width {width} is not divisible by {heads} heads")

    @property
    def num_tokens(self) -> int:
        """Motion tokens per sequence."""
        return self.max_frames // self.frames_per_token

    def to_json(self) -> str:
        """The config as a JSON object (sorted keys)."""
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> DenoiserConfig:
        """Inverse of `to_json`; unknown keys raise TypeError."""
        return cls(**json.loads(text))


class TextContext(NamedTuple):
    """What the motion blocks see of the caption (computed once per plan)."""

    tokens: jax.Array  # (B, L, Dt) contextual text tokens
    mask: jax.Array  # (B, L) bool, real tokens
    pooled: jax.Array  # (B, Dt) masked mean of `tokens`


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal embedding (B, dim) of integer timesteps t (B,) (Vaswani et al. 2017; DDPM)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    angles = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


def masked_attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: jax.Array) -> jax.Array:
    """Softmax attention. q (B, Tq, H, Dh), k, v (B, Tk, H, Dh), key_mask (B, Tk) bool.

    Masked keys get a large negative logit and their values are zeroed, both by `jnp.where`,
    so whatever they hold (even NaN, which a zero weight would still turn into NaN) cannot
    reach the output. Returns (B, Tq, H, Dh).
    """
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(q.shape[-1])
    logits = jnp.where(key_mask[:, None, None, :], logits, MASKED_LOGIT)
    weights = jax.nn.softmax(logits, axis=-1)
    v = jnp.where(key_mask[:, :, None, None], v, 0.0)
    return jnp.einsum("bhqk,bkhd->bqhd", weights, v)


class Attention(nn.Module):
    """Multi-head attention of queries x (B, Tq, D) over context (B, Tk, Dc) -> (B, Tq, D)."""

    heads: int

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array, key_mask: jax.Array) -> jax.Array:
        width = x.shape[-1]
        head_dim = width // self.heads

        def project(inputs: jax.Array, name: str) -> jax.Array:
            out = nn.Dense(width, name=name)(inputs)
            return out.reshape(*out.shape[:-1], self.heads, head_dim)

        out = masked_attention(project(x, "query"), project(context, "key"),
                               project(context, "value"), key_mask)
        return nn.Dense(width, name="out")(out.reshape(*x.shape[:-1], width))


class MLP(nn.Module):
    """Dense -> GELU -> Dense, (..., D) -> (..., D)."""

    hidden: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return nn.Dense(x.shape[-1])(nn.gelu(nn.Dense(self.hidden)(x)))


class TextLayer(nn.Module):
    """Pre-LayerNorm transformer encoder layer over text tokens (B, L, Dt)."""

    heads: int
    ff: int

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        h = nn.LayerNorm()(x)
        x = x + Attention(self.heads)(h, h, mask)
        return x + MLP(self.ff)(nn.LayerNorm()(x))


def _modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    """adaLN: per-example shift and scale (B, D) applied to normalised x (B, T, D)."""
    return x * (1.0 + scale[:, None]) + shift[:, None]


class MotionBlock(nn.Module):
    """Self-attention, cross-attention and MLP, each gated adaLN-Zero (DiT) by c (B, D)."""

    heads: int
    ff: int

    @nn.compact
    def __call__(self, x: jax.Array, frame_mask: jax.Array, c: jax.Array,
                 text: TextContext) -> jax.Array:
        width = x.shape[-1]
        # Zero init: every block starts as the identity, so the deep stack trains stably.
        mod = nn.Dense(9 * width, kernel_init=nn.initializers.zeros, name="adaln")(nn.silu(c))
        chunks = jnp.split(mod, 9, axis=-1)

        def norm(inputs: jax.Array, k: int, name: str) -> jax.Array:
            normed = nn.LayerNorm(use_bias=False, use_scale=False, name=name)(inputs)
            return _modulate(normed, chunks[3 * k], chunks[3 * k + 1])

        h = norm(x, 0, "norm_self")
        x = x + chunks[2][:, None] * Attention(self.heads, name="self_attn")(h, h, frame_mask)
        h = norm(x, 1, "norm_cross")
        x = x + chunks[5][:, None] * Attention(self.heads, name="cross_attn")(
            h, text.tokens, text.mask)
        h = norm(x, 2, "norm_mlp")
        return x + chunks[8][:, None] * MLP(self.ff, name="mlp")(h)


def sinusoidal_positions(length: int, dim: int) -> jax.Array:
    """Fixed positional encoding (length, dim) (Vaswani et al. 2017, as MDM)."""
    return timestep_embedding(jnp.arange(length), dim)


class Denoiser(nn.Module):
    """x0-predicting denoiser; see the module docstring. `__call__` = `denoise(encode_text)`."""

    config: DenoiserConfig

    def setup(self) -> None:
        cfg = self.config
        self.text_in = nn.Dense(cfg.text_latent)
        self.text_layers = [TextLayer(cfg.text_heads, cfg.text_ff) for _ in range(cfg.text_layers)]
        self.text_norm = nn.LayerNorm()
        # The "no text" condition of classifier-free guidance: one learned token.
        self.null_token = self.param("null_token", nn.initializers.normal(0.02),
                                     (cfg.text_latent,))
        self.time_mlp = [nn.Dense(cfg.latent), nn.Dense(cfg.latent)]
        self.text_to_cond = nn.Dense(cfg.latent)
        self.motion_in = nn.Dense(cfg.latent)
        self.blocks = [MotionBlock(cfg.heads, cfg.ff) for _ in range(cfg.layers)]
        self.final_adaln = nn.Dense(2 * cfg.latent, kernel_init=nn.initializers.zeros)
        self.final_norm = nn.LayerNorm(use_bias=False, use_scale=False)
        # Zero init: the first prediction is x0 = 0, the data mean in normalised features.
        self.motion_out = nn.Dense(cfg.frames_per_token * cfg.feature_size,
                                   kernel_init=nn.initializers.zeros)

    def encode_text(self, tokens: jax.Array, token_mask: jax.Array,
                    drop_cond: jax.Array) -> TextContext:
        """tokens (B, L, 384) float, token_mask (B, L) bool, drop_cond (B,) bool.

        Where drop_cond is True the result is the null context (one learned token), whatever
        the tokens are: selected by `jnp.where`, so not even NaN in them gets through.
        """
        x = self.text_in(jnp.where(token_mask[..., None], tokens, 0.0))
        for layer in self.text_layers:
            x = layer(x, token_mask)
        x = self.text_norm(x)
        only_first = jnp.arange(tokens.shape[1]) == 0
        mask = jnp.where(drop_cond[:, None], only_first[None], token_mask)
        x = jnp.where(drop_cond[:, None, None], self.null_token, x)
        x = jnp.where(mask[..., None], x, 0.0)
        count = jnp.maximum(mask.sum(axis=1, keepdims=True), 1)
        return TextContext(x, mask, x.sum(axis=1) / count)

    def denoise(self, x_t: jax.Array, t: jax.Array, text: TextContext,
                frame_mask: jax.Array) -> jax.Array:
        """x_t (B, T, F) normalised features, t (B,) int timesteps, frame_mask (B, T) bool with
        T a multiple of frames_per_token and <= max_frames. Returns x0_hat (B, T, F), zero on
        padded frames."""
        cfg = self.config
        batch, frames, features = x_t.shape
        p = cfg.frames_per_token
        x = jnp.where(frame_mask[..., None], x_t, 0.0).reshape(batch, frames // p, p * features)
        token_mask = frame_mask.reshape(batch, frames // p, p).any(axis=-1)
        x = self.motion_in(x) + sinusoidal_positions(frames // p, cfg.latent)
        temb = timestep_embedding(t, cfg.latent)
        c = self.time_mlp[1](nn.silu(self.time_mlp[0](temb))) + self.text_to_cond(text.pooled)
        for block in self.blocks:
            x = block(x, token_mask, c, text)
        shift, scale = jnp.split(self.final_adaln(nn.silu(c)), 2, axis=-1)
        x = self.motion_out(_modulate(self.final_norm(x), shift, scale))
        return jnp.where(frame_mask[..., None], x.reshape(batch, frames, features), 0.0)

    def __call__(self, x_t: jax.Array, t: jax.Array, tokens: jax.Array, token_mask: jax.Array,
                 frame_mask: jax.Array, drop_cond: jax.Array) -> jax.Array:
        """x0_hat (B, T, F) from x_t (B, T, F), t (B,), text tokens (B, L, 384) with their
        mask (B, L), frame_mask (B, T) and drop_cond (B,) bool."""
        return self.denoise(x_t, t, self.encode_text(tokens, token_mask, drop_cond), frame_mask)


@functools.cache
def _jitted_init(config: DenoiserConfig) -> Callable[[jax.Array], dict]:
    # Jitted (and compiled once per config): op-by-op initialisation takes ~10 s on a CPU.
    def init(key: jax.Array) -> dict:
        x = jnp.zeros((1, config.max_frames, config.feature_size))
        tokens = jnp.zeros((1, config.text_tokens, config.text_input))
        token_mask = jnp.ones((1, config.text_tokens), bool)
        frame_mask = jnp.ones((1, config.max_frames), bool)
        t = jnp.zeros((1,), jnp.int32)
        return Denoiser(config).init(key, x, t, tokens, token_mask, frame_mask,
                                     jnp.zeros((1,), bool))

    return jax.jit(init)


def init_params(config: DenoiserConfig, key: jax.Array) -> dict:
    """Freshly initialised parameters {"params": ...} for `Denoiser(config)`."""
    return _jitted_init(config)(key)


def count_params(params: dict) -> int:
    """Number of scalars in a params pytree."""
    return sum(int(leaf.size) for leaf in jax.tree_util.tree_leaves(params))
