"""The paper's text-to-motion metrics (Guo et al. 2022 protocol), on evaluator embeddings.

Pure NumPy/SciPy; every function takes embeddings (N, D) (rows of `text_emb` and
`motion_emb` matched: row i of each is one caption and its motion) and, where it samples, a
`numpy.random.Generator`. Distances are Euclidean, as in T2M's evaluation code (on unit-norm
embeddings this ranks the same as cosine similarity).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import linalg


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances (N, M) between rows of a (N, D) and b (M, D), in float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    squared = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(squared, 0.0))  # rounding can make tiny negatives


def r_precision(text_emb: np.ndarray, motion_emb: np.ndarray, rng: np.random.Generator,
                pool: int = 32, top_k: Sequence[int] = (1, 2, 3)) -> dict[int, float]:
    """Fraction of motions whose own caption ranks in the top k, for each k in `top_k`.

    Each motion i is ranked (by distance) against a pool of its caption and `pool - 1`
    other captions drawn at random from the rest of the set, without replacement; N >= pool.
    """
    count = len(motion_emb)
    if count < pool:
        raise ValueError(f"R-precision needs at least {pool} pairs, got {count}")
    hits = {k: 0 for k in top_k}
    for i in range(count):
        others = rng.choice(count - 1, pool - 1, replace=False)
        others = others + (others >= i)  # skip i itself
        candidates = np.concatenate([[i], others])
        dist = pairwise_distances(motion_emb[i:i + 1], text_emb[candidates])[0]
        # Rank of the true caption: how many others are strictly closer (ties favour it).
        rank = int((dist[1:] < dist[0]).sum())
        for k in top_k:
            hits[k] += rank < k
    return {k: hits[k] / count for k in top_k}


def fid(real_feats: np.ndarray, gen_feats: np.ndarray) -> float:
    """Frechet distance between Gaussians fitted to real (N, D) and generated (M, D) features:
    |mu_r - mu_g|^2 + tr(S_r + S_g - 2 (S_r S_g)^(1/2))."""
    real, gen = np.asarray(real_feats, np.float64), np.asarray(gen_feats, np.float64)
    mu_r, mu_g = real.mean(0), gen.mean(0)
    cov_r, cov_g = np.cov(real, rowvar=False), np.cov(gen, rowvar=False)
    root = linalg.sqrtm(cov_r @ cov_g)
    if not np.isfinite(root).all():
        # Singular product (e.g. fewer samples than dimensions): nudge both covariances,
        # as the reference FID implementation does.
        offset = np.eye(len(mu_r)) * 1e-6
        root = linalg.sqrtm((cov_r + offset) @ (cov_g + offset))
    # sqrtm of a product of PSD matrices is real in theory; rounding leaves tiny imaginary
    # parts, which carry no information.
    root = np.real(root)
    diff = mu_r - mu_g
    return float(diff @ diff + np.trace(cov_r) + np.trace(cov_g) - 2.0 * np.trace(root))


def multimodal_distance(text_emb: np.ndarray, motion_emb: np.ndarray) -> float:
    """Mean distance between matched text and motion embeddings (rows i of each)."""
    diff = np.asarray(text_emb, np.float64) - np.asarray(motion_emb, np.float64)
    return float(np.linalg.norm(diff, axis=1).mean())


def diversity(feats: np.ndarray, rng: np.random.Generator, pairs: int = 300) -> float:
    """Mean distance between `pairs` random pairs of rows of feats (N, D).

    As in T2M: two independent index draws of size `pairs` (without replacement each), so a
    pair may occasionally repeat a row with itself; N >= pairs.
    """
    count = len(feats)
    if count < pairs:
        raise ValueError(f"diversity needs at least {pairs} samples, got {count}")
    first = rng.choice(count, pairs, replace=False)
    second = rng.choice(count, pairs, replace=False)
    diff = np.asarray(feats, np.float64)[first] - np.asarray(feats, np.float64)[second]
    return float(np.linalg.norm(diff, axis=1).mean())


@dataclass(frozen=True)
class Interval:
    """Mean and 95% half-width (1.96 std / sqrt(n), population std) over repetitions."""

    mean: float
    half_width: float
    values: tuple[float, ...]

    def __str__(self) -> str:
        return f"{self.mean:.3f} ± {self.half_width:.3f}"


def interval(values: Sequence[float]) -> Interval:
    """The mean and 95% interval of repeated measurements (T2M's `get_metric_statistics`)."""
    array = np.asarray(values, np.float64)
    half = 1.96 * array.std() / np.sqrt(len(array))
    return Interval(float(array.mean()), float(half), tuple(float(v) for v in array))


def repeated(metric_fn: Callable[[np.random.Generator], float | dict],
             repetitions: int = 3, seed: int = 0) -> Interval | dict:
    """`metric_fn(rng)` run `repetitions` times with independent generators (from `seed`).

    A float result gives one Interval; a dict result (e.g. R-precision per k) gives a dict
    of Intervals with the same keys.
    """
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(repetitions)]
    results = [metric_fn(rng) for rng in rngs]
    if isinstance(results[0], dict):
        return {k: interval([r[k] for r in results]) for k in results[0]}
    return interval(results)
