"""The evaluation metrics on constructed cases, and the contrastive evaluator: masking,
normalisation, a tiny training run with resume, and the export / load round trip."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.checkpoint import load_json
from core.eval.evaluator import ContrastiveModel, Evaluator, EvaluatorConfig, init_params
from core.eval.metrics import (
    diversity,
    fid,
    interval,
    multimodal_distance,
    r_precision,
    repeated,
)
from core.eval.train_evaluator import EvalTrainConfig, batch_loss, export_checkpoint, train
from core.planner.features import FEATURE_SIZE, FeatureStats
from core.planner.train import prepare_data, read_log, sequence_features
from core.text.encoder import TextEncoder

TINY = EvaluatorConfig(width=16, dilations=(1, 2), heads=2, text_tokens=16, text_width=32,
                       embed=8)


def synthetic_motion(rng: np.random.Generator, frames: int) -> np.ndarray:
    """A valid q (frames, 35): a walk-like root path and sinusoidal hinge angles."""
    t = np.arange(frames)[:, None] / 30.0
    yaw = rng.uniform(-np.pi, np.pi) + 0.3 * rng.normal() * t[:, 0]
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
    root = np.concatenate([rng.normal(size=2) + rng.normal(size=2) * t, 0.9 + 0 * t], -1)
    hinges = 0.5 * np.sin(rng.uniform(1, 6, 28) * t + rng.uniform(0, 6, 28))
    return np.concatenate([root, quat, hinges], -1).astype(np.float32)


@pytest.fixture(scope="module")
def encoder() -> TextEncoder:
    return TextEncoder()


@pytest.fixture(scope="module")
def pairs() -> list[tuple[np.ndarray, str]]:
    rng = np.random.default_rng(0)
    verbs = ["walks", "runs", "jumps", "kicks", "crawls", "spins", "waves", "dances"]
    return [(synthetic_motion(rng, int(rng.integers(30, 197))),
             f"a person {verbs[i % 8]} {'slowly' if i // 8 % 2 else 'quickly'} "
             f"{'left' if i // 16 else 'right'}") for i in range(32)]


def test_fid_identical_and_shifted_sets() -> None:
    rng = np.random.default_rng(0)
    real = rng.normal(size=(500, 6)) @ rng.normal(size=(6, 6))
    assert abs(fid(real, real)) < 1e-6
    shift = np.array([1.0, -2.0, 0.5, 0.0, 3.0, 1.0])
    # Same sample covariance, means apart by `shift`: FID is exactly |shift|^2.
    assert fid(real, real + shift) == pytest.approx(shift @ shift, rel=1e-6)
    assert fid(real, rng.normal(size=(500, 6))) > 1.0


def test_r_precision_perfect_and_random() -> None:
    rng = np.random.default_rng(1)
    emb = rng.normal(size=(100, 16))
    assert r_precision(emb, emb, rng) == {1: 1.0, 2: 1.0, 3: 1.0}
    # Unrelated texts and motions: the true caption's rank is uniform over the 32 of a pool.
    draws = [r_precision(rng.normal(size=(320, 8)), rng.normal(size=(320, 8)), rng)
             for _ in range(10)]
    for k in (1, 2, 3):
        assert np.mean([d[k] for d in draws]) == pytest.approx(k / 32, abs=0.012)
    with pytest.raises(ValueError, match="at least 32"):
        r_precision(emb[:31], emb[:31], rng)


def test_multimodal_distance_and_diversity() -> None:
    text = np.zeros((4, 3))
    motion = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]])
    assert multimodal_distance(text, motion) == pytest.approx(2.0)
    assert diversity(np.ones((300, 5)), np.random.default_rng(0)) == 0.0
    # Independent N(0, I) rows in D dims: |x - y| ~ sqrt(2) chi_D, mean ~ sqrt(2 (D - 1/2)).
    points = np.random.default_rng(2).normal(size=(3000, 64))
    expected = np.sqrt(2 * 63.5)
    assert diversity(points, np.random.default_rng(3)) == pytest.approx(expected, rel=0.03)
    # Distances scale and do not move with a translation (same draws: same seed).
    value = diversity(points, np.random.default_rng(4))
    assert diversity(2 * points + 5, np.random.default_rng(4)) == pytest.approx(2 * value)
    with pytest.raises(ValueError, match="at least 300"):
        diversity(points[:299], np.random.default_rng(0))


def test_interval_and_repeated() -> None:
    result = interval([1.0, 2.0, 3.0])
    assert result.mean == 2.0
    assert result.half_width == pytest.approx(1.96 * np.sqrt(2 / 3) / np.sqrt(3))
    assert str(result) == "2.000 ± 0.924"
    draws = repeated(lambda rng: float(rng.normal()), repetitions=3, seed=5)
    assert len(set(draws.values)) == 3  # independent generators
    assert repeated(lambda rng: float(rng.normal()), 3, seed=5) == draws  # reproducible
    emb = np.random.default_rng(0).normal(size=(64, 4))
    scores = repeated(lambda rng: r_precision(emb, emb, rng))
    assert scores[1].mean == 1.0 and scores[1].half_width == 0.0


def test_config_json_round_trip() -> None:
    assert EvaluatorConfig.from_json(TINY.to_json()) == TINY


def test_embeddings_are_unit_norm_and_ignore_padding() -> None:
    params = init_params(TINY, jax.random.PRNGKey(0))
    model = ContrastiveModel(TINY)
    rng = np.random.default_rng(0)
    features = rng.normal(size=(3, TINY.max_frames, FEATURE_SIZE)).astype(np.float32)
    lengths = np.array([20, 196, 101])
    mask = np.arange(TINY.max_frames) < lengths[:, None]
    other = np.where(mask[..., None], features, 1e3 * rng.normal(size=features.shape))
    embed = jax.jit(lambda f: model.apply(params, f, mask, method="embed_motion"))
    a, b = np.asarray(embed(features)), np.asarray(embed(other.astype(np.float32)))
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(a, b, atol=1e-6)
    changed = features.copy()
    changed[0, 5] += 1.0  # a valid frame does matter
    assert not np.allclose(np.asarray(embed(changed))[0], a[0], atol=1e-4)
    tokens = jnp.asarray(rng.normal(size=(2, TINY.text_tokens, 384)), jnp.float32)
    token_mask = np.arange(TINY.text_tokens) < np.array([[5], [16]])
    text = model.apply(params, tokens, token_mask, method="embed_text")
    padded = jnp.where(token_mask[..., None], tokens, 7.0)
    np.testing.assert_allclose(np.linalg.norm(text, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(model.apply(params, padded, token_mask, method="embed_text"),
                               text, atol=1e-6)


def test_tiny_training_resume_export_and_load(pairs: list, encoder: TextEncoder,
                                              tmp_path: Path) -> None:
    config = EvalTrainConfig(iterations=40, batch=16, learning_rate=3e-3, warmup=5,
                             val_pairs=16, val_every=20, checkpoint_every=20)
    run_dir = tmp_path / "run"
    state = train(config, TINY, run_dir, pairs, pairs[:16], encoder=encoder, progress=False)
    assert state.iteration == 40
    # As if stopped after logging an iteration its saved state never reached: resuming
    # drops that record and logs the iteration once, as it ran.
    with (run_dir / "log.jsonl").open("a") as f:
        f.write(json.dumps({"iteration": 41, "loss": float("nan")}) + "\n")
    state = train(replace(config, iterations=45), TINY, run_dir, pairs, pairs[:16],
                  encoder=encoder, progress=False)
    log = read_log(run_dir)
    assert [r["iteration"] for r in log] == list(range(1, 46))
    assert all(np.isfinite(r["loss"]) for r in log) and "val_top1" in log[19]
    # The InfoNCE loss over all 32 pairs went down.
    stats = FeatureStats.from_sequences([sequence_features(q) for q, _ in pairs])
    data = prepare_data(pairs, stats, TINY, encoder, None)
    model, index = ContrastiveModel(TINY), jnp.arange(len(pairs))
    before, _ = batch_loss(model, init_params(TINY, jax.random.PRNGKey(config.seed)), data,
                           index)
    after, _ = batch_loss(model, state.params, data, index)
    assert float(after) < 0.8 * float(before), (before, after)

    out = tmp_path / "export"
    accuracy = export_checkpoint(run_dir, out, {"train": pairs}, encoder)
    assert set(accuracy["train"]) == {"top1", "top2", "top3"}
    info = load_json(out / "config.json")
    assert info["iterations"] == 45 and info["retrieval"] == accuracy
    assert "core.eval.train_evaluator --iterations 45" in (out / "card.md").read_text()
    loaded = Evaluator.load(out, encoder)
    assert loaded.config == TINY
    direct = Evaluator(TINY, state.ema, stats, encoder)
    motions = [q for q, _ in pairs[:5]]
    captions = [c for _, c in pairs[:5]]
    np.testing.assert_array_equal(loaded.embed_motions(motions), direct.embed_motions(motions))
    np.testing.assert_array_equal(loaded.embed_texts(captions), direct.embed_texts(captions))
    assert loaded.embed_motions(motions).shape == (5, TINY.embed)
