"""The all-MiniLM-L6-v2 BERT encoder in Flax linen, with its sentence-transformers pooling.

Inference only: there is no dropout, and every token has segment (token type) 0.
"""

from collections.abc import Mapping
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict

# Full float32 matmuls: the default precision may use TF32 or bf16 passes on GPU/TPU, which costs
# agreement with the reference embeddings for a model this small that is cheap to run anyway.
_PRECISION = jax.lax.Precision.HIGHEST
# Denominator floor of torch.nn.functional.normalize, used by the reference pooling.
_NORM_EPS = 1e-12


@dataclass(frozen=True)
class MiniLMConfig:
    """Architecture of all-MiniLM-L6-v2 (hashable, so it can be a static jit argument)."""

    vocab_size: int = 30522  # uncased BERT WordPiece vocabulary
    hidden_size: int = 384  # width of every token feature
    num_layers: int = 6  # transformer encoder blocks
    num_heads: int = 12  # attention heads per block (head width 32)
    intermediate_size: int = 1536  # hidden width of each block's feed-forward network
    max_positions: int = 512  # learned absolute position embeddings, the longest input
    type_vocab_size: int = 2  # segment embeddings; only segment 0 is used
    layer_norm_eps: float = 1e-12  # LayerNorm epsilon of the original BERT


def _layer_norm(config: MiniLMConfig, name: str) -> nn.LayerNorm:
    # Two-pass variance (mean of squared deviations) as in the reference, not E[x^2] - E[x]^2.
    return nn.LayerNorm(epsilon=config.layer_norm_eps, use_fast_variance=False, name=name)


def _dense(features: int, name: str) -> nn.Dense:
    return nn.Dense(features, precision=_PRECISION, name=name)


class _Embeddings(nn.Module):
    """Token + position + segment-0 embeddings, layer-normalised: (B, L) ids -> (B, L, H)."""

    config: MiniLMConfig

    @nn.compact
    def __call__(self, input_ids: jax.Array) -> jax.Array:
        c = self.config
        positions = jnp.arange(input_ids.shape[1])
        x = nn.Embed(c.vocab_size, c.hidden_size, name="word")(input_ids)
        x = x + nn.Embed(c.max_positions, c.hidden_size, name="position")(positions)
        x = x + nn.Embed(c.type_vocab_size, c.hidden_size, name="token_type")(
            jnp.zeros_like(input_ids)
        )
        return _layer_norm(c, "norm")(x)


class _SelfAttention(nn.Module):
    """Multi-head self-attention over real tokens: (B, L, H), (B, L) bool -> (B, L, H)."""

    config: MiniLMConfig

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        c = self.config
        head_dim = c.hidden_size // c.num_heads
        batch, length, _ = x.shape

        def split_heads(name: str) -> jax.Array:  # (B, L, heads, head_dim)
            return _dense(c.hidden_size, name)(x).reshape(batch, length, c.num_heads, head_dim)

        query, key, value = split_heads("query"), split_heads("key"), split_heads("value")
        scores = jnp.einsum("bqhd,bkhd->bhqk", query, key, precision=_PRECISION)
        scores = scores / np.sqrt(head_dim)
        # Replace (not add to) padded keys' scores: a finite minimum keeps softmax NaN-free even
        # if a row had no real key, and nothing can overflow to -inf.
        scores = jnp.where(mask[:, None, None, :], scores, jnp.finfo(scores.dtype).min)
        weights = jax.nn.softmax(scores, axis=-1)
        context = jnp.einsum("bhqk,bkhd->bqhd", weights, value, precision=_PRECISION)
        return _dense(c.hidden_size, "out")(context.reshape(batch, length, c.hidden_size))


class _EncoderLayer(nn.Module):
    """Post-LayerNorm BERT block: attention then exact-GELU feed-forward, each residual."""

    config: MiniLMConfig

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        c = self.config
        x = _layer_norm(c, "attention_norm")(x + _SelfAttention(c, name="attention")(x, mask))
        hidden = jax.nn.gelu(_dense(c.intermediate_size, "intermediate")(x), approximate=False)
        return _layer_norm(c, "output_norm")(x + _dense(c.hidden_size, "output")(hidden))


class MiniLM(nn.Module):
    """BERT encoder: (B, L) int ids and (B, L) bool mask -> (B, L, H) last hidden states."""

    config: MiniLMConfig

    @nn.compact
    def __call__(self, input_ids: jax.Array, mask: jax.Array) -> jax.Array:
        c = self.config
        if input_ids.shape[1] > c.max_positions:
            raise ValueError(f"{input_ids.shape[1]} tokens exceed {c.max_positions} positions")
        x = _Embeddings(c, name="embeddings")(input_ids)
        for index in range(c.num_layers):
            x = _EncoderLayer(c, name=f"layer_{index}")(x, mask)
        return x


def params_from_safetensors(
    tensors: Mapping[str, np.ndarray], config: MiniLMConfig = MiniLMConfig()
) -> dict:
    """Map Hugging Face BertModel tensor names to the `MiniLM` params pytree.

    Torch linear weights are (out, in) and Flax kernels (in, out), hence the transposes. The
    unused pooler and position_ids buffers are ignored. Raises ValueError if a shape differs
    from what `MiniLM(config)` expects, so a wrong checkpoint fails at load, not inside jit.
    """

    def dense(prefix: str) -> dict:
        return {"kernel": tensors[f"{prefix}.weight"].T, "bias": tensors[f"{prefix}.bias"]}

    def norm(prefix: str) -> dict:
        return {"scale": tensors[f"{prefix}.weight"], "bias": tensors[f"{prefix}.bias"]}

    def embed(name: str) -> dict:
        return {"embedding": tensors[f"embeddings.{name}.weight"]}

    params: dict = {
        "embeddings": {
            "word": embed("word_embeddings"),
            "position": embed("position_embeddings"),
            "token_type": embed("token_type_embeddings"),
            "norm": norm("embeddings.LayerNorm"),
        }
    }
    for index in range(config.num_layers):
        prefix = f"encoder.layer.{index}"
        params[f"layer_{index}"] = {
            "attention": {
                "query": dense(f"{prefix}.attention.self.query"),
                "key": dense(f"{prefix}.attention.self.key"),
                "value": dense(f"{prefix}.attention.self.value"),
                "out": dense(f"{prefix}.attention.output.dense"),
            },
            "attention_norm": norm(f"{prefix}.attention.output.LayerNorm"),
            "intermediate": dense(f"{prefix}.intermediate.dense"),
            "output": dense(f"{prefix}.output.dense"),
            "output_norm": norm(f"{prefix}.output.LayerNorm"),
        }

    dummy = jnp.zeros((1, 1), jnp.int32)
    expected = jax.eval_shape(MiniLM(config).init, jax.random.key(0), dummy, dummy.astype(bool))
    got = {path: np.shape(leaf) for path, leaf in flatten_dict(params, sep="/").items()}
    want = {path: leaf.shape for path, leaf in flatten_dict(expected["params"], sep="/").items()}
    if got != want:
        wrong = sorted(path for path in got.keys() | want.keys() if got.get(path) != want.get(path))
        raise ValueError(f"safetensors weights do not match the MiniLM config at {wrong}")
    return jax.tree.map(lambda leaf: jnp.asarray(leaf, jnp.float32), params)


def token_features(
    params: dict, input_ids: jax.Array, mask: jax.Array, config: MiniLMConfig = MiniLMConfig()
) -> jax.Array:
    """Last hidden states (B, L, H) for (B, L) int ids and (B, L) mask (bool or 0/1).

    Features at padded positions are computed but meaningless; use `mask` to ignore them.
    """
    return MiniLM(config).apply({"params": params}, input_ids, mask.astype(bool))


def mean_pool(features: jax.Array, mask: jax.Array) -> jax.Array:
    """L2-normalised mean of (B, L, H) features over real tokens of the (B, L) mask -> (B, H)."""
    keep = mask.astype(bool)[..., None]
    total = jnp.where(keep, features, 0.0).sum(axis=1)
    mean = total / jnp.maximum(keep.sum(axis=1), 1)
    return mean / jnp.maximum(jnp.linalg.norm(mean, axis=-1, keepdims=True), _NORM_EPS)


def sentence_embedding(
    params: dict, input_ids: jax.Array, mask: jax.Array, config: MiniLMConfig = MiniLMConfig()
) -> jax.Array:
    """Unit-norm sentence embeddings (B, H) for (B, L) int ids and (B, L) mask (bool or 0/1)."""
    return mean_pool(token_features(params, input_ids, mask, config), mask)
