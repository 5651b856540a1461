"""Contrastive text-motion evaluator: motion and caption mapped into one unit-norm space.

The paper's metrics (R-precision, FID, multimodal distance, diversity) are computed on the
features of such an evaluator (Guo et al. 2022, "T2M"). Ours is trained on our corpus's train
split only, CLIP-style (symmetric InfoNCE with a learnable temperature):

- Motion side: the normalised planner features (core/planner/features.py; canonical, so the
  evaluator is invariant to where and facing which way a motion happens) with a frame mask.
  A per-frame linear embedding plus a learned position table, dilated residual 1D
  convolutions (kernel 3, dilations 1-2-4-8: a 31-frame receptive field, enough for a step
  cycle or a kick), one masked self-attention block (so the order of concepts, "walk then
  turn", is visible: pooling alone would lose it), then attention pooling over valid frames.
  Convolutions over a 196-frame, 128-wide sequence are cheap on a CPU, unlike a deep
  transformer; about 0.6 M parameters.
- Text side: frozen MiniLM token features (the planner's text input, same cache), attention
  pooled over real tokens and passed through an MLP. Token features rather than the mean
  sentence embedding, so the head can weigh the words that name the concepts.

Both ends are L2-normalised 256-d vectors. Padding never reaches a valid frame's value:
padded frames are zeroed before every convolution (the same as the convolution's own zero
padding) and masked out of attention and pooling, so an embedding does not depend on what
the padded frames hold.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from core.checkpoint import load_json, load_tensors
from core.planner.features import FEATURE_SIZE, FeatureStats
from core.planner.train import caption_features, sequence_features
from core.text.encoder import TextEncoder

NEG_INF = -1e9  # masked logits: large but finite, so an all-masked row cannot give NaN


@dataclass(frozen=True)
class EvaluatorConfig:
    """Evaluator architecture (the export's config.json carries it)."""

    max_frames: int = 196  # frames per padded motion (the planner's window)
    feature_size: int = FEATURE_SIZE  # planner features per frame
    width: int = 128  # motion encoder channels
    kernel: int = 3  # temporal convolution kernel [frames]
    dilations: tuple[int, ...] = (1, 2, 4, 8)  # one residual conv block per dilation
    heads: int = 4  # self-attention heads (motion side)
    attention_layers: int = 1  # masked self-attention blocks after the convolutions
    text_tokens: int = 40  # MiniLM tokens per caption (the planner's length: shared cache)
    text_width: int = 256  # text head hidden size
    embed: int = 256  # size of the shared unit-norm space
    init_temperature: float = 0.07  # InfoNCE temperature at initialisation (CLIP)
    max_logit_scale: float = 100.0  # cap on 1 / temperature (CLIP), keeps logits bounded

    def to_json(self) -> str:
        """The config as a JSON object (sorted keys)."""
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> EvaluatorConfig:
        """Inverse of `to_json`; unknown keys raise TypeError."""
        data = json.loads(text)
        data["dilations"] = tuple(data["dilations"])  # JSON has lists only
        return cls(**data)


def unit(x: jax.Array) -> jax.Array:
    """x (..., D) scaled to unit L2 norm (floored, so a zero vector stays finite)."""
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-6)


def attention_pool(h: jax.Array, mask: jax.Array) -> jax.Array:
    """Weighted mean (B, D) of h (B, T, D) over entries where mask (B, T) is True, with
    weights from a learned score; must be called inside a compact module."""
    score = nn.Dense(1)(nn.LayerNorm()(h))[..., 0]
    weights = jax.nn.softmax(jnp.where(mask, score, NEG_INF), axis=-1)
    return jnp.einsum("bt,btd->bd", jnp.where(mask, weights, 0.0), h)


class MotionEncoder(nn.Module):
    config: EvaluatorConfig

    @nn.compact
    def __call__(self, features: jax.Array, frame_mask: jax.Array) -> jax.Array:
        """features (B, T, F) normalised, frame_mask (B, T) bool -> (B, embed) unit norm."""
        c = self.config
        valid = frame_mask[..., None]
        position = self.param("position", nn.initializers.normal(0.02),
                              (c.max_frames, c.width))
        h = nn.Dense(c.width)(jnp.where(valid, features, 0.0)) + position[:features.shape[1]]
        h = jnp.where(valid, h, 0.0)
        for dilation in c.dilations:
            y = jnp.where(valid, nn.LayerNorm()(h), 0.0)  # padded frames read as zeros
            y = nn.Conv(c.width, (c.kernel,), kernel_dilation=(dilation,), padding="SAME")(y)
            h = jnp.where(valid, h + nn.gelu(y), 0.0)
        key_mask = frame_mask[:, None, None, :]  # (B, 1, Tq, Tk) broadcast over queries
        for _ in range(c.attention_layers):
            h = h + nn.MultiHeadDotProductAttention(c.heads)(nn.LayerNorm()(h), mask=key_mask)
            y = nn.Dense(c.width)(nn.gelu(nn.Dense(2 * c.width)(nn.LayerNorm()(h))))
            h = jnp.where(valid, h + y, 0.0)
        pooled = attention_pool(h, frame_mask)
        return unit(nn.Dense(c.embed)(nn.gelu(nn.Dense(c.width)(pooled))))


class TextHead(nn.Module):
    config: EvaluatorConfig

    @nn.compact
    def __call__(self, tokens: jax.Array, token_mask: jax.Array) -> jax.Array:
        """tokens (B, L, 384) frozen MiniLM features, token_mask (B, L) -> (B, embed)."""
        c = self.config
        h = nn.gelu(nn.Dense(c.text_width)(nn.LayerNorm()(tokens)))
        pooled = attention_pool(h, token_mask)
        return unit(nn.Dense(c.embed)(nn.gelu(nn.Dense(c.text_width)(pooled))))


class ContrastiveModel(nn.Module):
    """Both encoders and the learnable logit scale (log 1 / temperature)."""

    config: EvaluatorConfig

    def setup(self) -> None:
        self.motion = MotionEncoder(self.config)
        self.text = TextHead(self.config)
        init = float(np.log(1.0 / self.config.init_temperature))
        # Shape (1,), not (): the safetensors round trip does not keep 0-d arrays.
        self.log_scale = self.param("log_scale", nn.initializers.constant(init), (1,))

    def __call__(self, features: jax.Array, frame_mask: jax.Array, tokens: jax.Array,
                 token_mask: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(motion (B, embed), text (B', embed), logit scale ()) embeddings."""
        return self.motion(features, frame_mask), self.text(tokens, token_mask), self.scale()

    def embed_motion(self, features: jax.Array, frame_mask: jax.Array) -> jax.Array:
        return self.motion(features, frame_mask)

    def embed_text(self, tokens: jax.Array, token_mask: jax.Array) -> jax.Array:
        return self.text(tokens, token_mask)

    def scale(self) -> jax.Array:
        return jnp.exp(jnp.minimum(self.log_scale[0], np.log(self.config.max_logit_scale)))


def init_params(config: EvaluatorConfig, key: jax.Array) -> Any:
    """Fresh parameters for `ContrastiveModel(config)`."""
    features = jnp.zeros((1, config.max_frames, config.feature_size))
    tokens = jnp.zeros((1, config.text_tokens, 384))
    return ContrastiveModel(config).init(key, features, jnp.ones((1, config.max_frames), bool),
                                         tokens, jnp.ones((1, config.text_tokens), bool))


def info_nce(motion: jax.Array, text: jax.Array, scale: jax.Array,
             text_index: jax.Array) -> jax.Array:
    """Symmetric InfoNCE of matched rows motion (B, D), text (B, D) at logit `scale`.

    text_index (B,) names each row's caption: rows sharing a caption are all positives
    (targets spread evenly over them), so a repeated caption in a batch is not a negative.
    """
    logits = scale * motion @ text.T
    same = (text_index[:, None] == text_index[None, :]).astype(logits.dtype)
    targets = same / same.sum(axis=1, keepdims=True)
    motion_to_text = -(targets * jax.nn.log_softmax(logits, axis=1)).sum(axis=1)
    text_to_motion = -(targets * jax.nn.log_softmax(logits, axis=0).T).sum(axis=1)
    return 0.5 * (motion_to_text.mean() + text_to_motion.mean())


def pad_motions(q_list: Sequence[np.ndarray], stats: FeatureStats,
                max_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised, zero-padded features (N, max_frames, F) and masks (N, max_frames) of
    motions q (T_i, 35), T_i in 1..max_frames (each canonicalised first)."""
    features = np.zeros((len(q_list), max_frames, FEATURE_SIZE), np.float32)
    mask = np.zeros((len(q_list), max_frames), bool)
    for i, q in enumerate(q_list):
        if not 1 <= len(q) <= max_frames:
            raise ValueError(f"motion {i} has {len(q)} frames, expected 1..{max_frames}")
        features[i, :len(q)] = stats.normalize(sequence_features(q))
        mask[i, :len(q)] = True
    return features, mask


def _batched(fn: Any, arrays: tuple[np.ndarray, ...], batch: int) -> np.ndarray:
    """fn over rows of `arrays` in chunks of exactly `batch` (the last one padded by
    repeating row 0), so the jitted fn compiles once; results (N, ...) as NumPy."""
    count = len(arrays[0])
    out = []
    for start in range(0, count, batch):
        chunk = [a[start:start + batch] for a in arrays]
        fill = batch - len(chunk[0])
        chunk = [np.concatenate([c, np.repeat(c[:1], fill, 0)]) if fill else c for c in chunk]
        out.append(np.asarray(fn(*chunk))[:batch - fill])
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


class Evaluator:
    """A trained evaluator: `embed_motions` and `embed_texts` into the shared space."""

    def __init__(self, config: EvaluatorConfig, params: Any, stats: FeatureStats,
                 encoder: TextEncoder | None = None, batch: int = 64) -> None:
        """`encoder` (frozen MiniLM) is created on the first `embed_texts` when None."""
        self.config, self.params, self.stats, self.batch = config, params, stats, batch
        self._encoder = encoder
        model = ContrastiveModel(config)
        self._motion = jax.jit(lambda p, f, m: model.apply(p, f, m, method="embed_motion"))
        self._text = jax.jit(lambda p, t, m: model.apply(p, t, m, method="embed_text"))

    @classmethod
    def load(cls, directory: Path, encoder: TextEncoder | None = None) -> Evaluator:
        """From an export: config.json's "model" and params.safetensors (weights + stats)."""
        directory = Path(directory)
        info = load_json(directory / "config.json")
        tensors = load_tensors(directory / "params.safetensors")
        config = EvaluatorConfig.from_json(json.dumps(info["model"]))
        params = jax.tree_util.tree_map(jnp.asarray, {"params": tensors["params"]})
        return cls(config, params, FeatureStats.from_tensors(tensors["feature_stats"]), encoder)

    @property
    def encoder(self) -> TextEncoder:
        if self._encoder is None:
            self._encoder = TextEncoder()
        return self._encoder

    def embed_motions(self, q_list: Sequence[np.ndarray]) -> np.ndarray:
        """Unit-norm embeddings (N, embed) float32 of motions q (T_i, 35), T_i <= max_frames."""
        features, mask = pad_motions(q_list, self.stats, self.config.max_frames)
        return _batched(lambda f, m: self._motion(self.params, f, m), (features, mask),
                        self.batch).reshape(len(q_list), self.config.embed)

    def embed_texts(self, captions: Sequence[str]) -> np.ndarray:
        """Unit-norm embeddings (N, embed) float32 of captions."""
        # float16 token features, exactly as training stored them (caption_features)
        tokens, mask = caption_features(self.encoder, list(captions), self.config.text_tokens,
                                        None)
        tokens = tokens.astype(np.float32)
        return _batched(lambda t, m: self._text(self.params, t, m), (tokens, mask),
                        self.batch).reshape(len(captions), self.config.embed)
