"""Train the contrastive text-motion evaluator on the corpus's train split.

    .venv/bin/python -m core.eval.train_evaluator [--iterations N] [--run-dir runs/evaluator]
                                                  [--export checkpoints/evaluator]

Data as the planner's (core/planner/train.py, whose helpers are reused): train pairs,
canonicalised planner features normalised by train-split statistics, padded to 196 frames
with a mask, and cached frozen MiniLM token features of the captions. Each iteration draws
a batch of pairs and takes a symmetric InfoNCE step (core/eval/evaluator.py); AdamW after a
linear warm-up, global-norm clipping, and an EMA of the weights, which is exported. The test
split is never trained on: it only gives the logged held-out loss / top-1 accuracy and the
card's retrieval accuracy. The run directory holds resumable state (msgpack) and log.jsonl.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from core.checkpoint import load_json, save_json
from core.data.library import default_cache_dir
from core.eval.evaluator import ContrastiveModel, Evaluator, EvaluatorConfig, info_nce, init_params
from core.eval.metrics import r_precision
from core.planner.features import FEATURES_VERSION
from core.planner.model import count_params
from core.planner.train import (
    TEXT_ENCODER_ID,
    PlannerData,
    TrainState,
    export_ema_weights,
    load_run,
    prepare_data,
    run_feature_stats,
    run_loop,
)
from core.text.encoder import TextEncoder

Pairs = Sequence[tuple[np.ndarray, str]]


@dataclass(frozen=True)
class EvalTrainConfig:
    """Optimisation settings of the evaluator."""

    iterations: int = 1000  # optimiser steps (~22 epochs of the 2883 train pairs)
    batch: int = 64  # pairs per step (InfoNCE negatives: batch - 1)
    learning_rate: float = 5e-4  # AdamW peak
    weight_decay: float = 1e-4  # AdamW, on weight matrices only (not biases, norms, scale)
    warmup: int = 100  # linear learning-rate warm-up [iterations]
    grad_clip: float = 1.0  # global-norm clipping
    ema_decay: float = 0.995  # EMA of the weights; ramped up as (1 + n) / (10 + n) early on
    std_floor: float = 1e-2  # lower bound on a feature's std for normalisation
    val_pairs: int = 256  # test-split pairs for the held-out loss / top-1 (one batch)
    val_every: int = 100  # held-out metrics this often [iterations] (EMA weights)
    checkpoint_every: int = 100  # save resumable state this often [iterations]
    seed: int = 0


def make_optimizer(config: EvalTrainConfig) -> optax.GradientTransformation:
    warmup = optax.linear_schedule(0.0, config.learning_rate, max(config.warmup, 1))
    schedule = optax.join_schedules([warmup, optax.constant_schedule(config.learning_rate)],
                                    [config.warmup])
    return optax.chain(optax.clip_by_global_norm(config.grad_clip),
                       optax.adamw(schedule, weight_decay=config.weight_decay,
                                   mask=lambda p: jax.tree_util.tree_map(lambda x: x.ndim > 1, p)))


def batch_loss(model: ContrastiveModel, params, data: PlannerData,
               index: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(InfoNCE loss, motion-to-text top-1 accuracy within the batch) of pairs `index` (B,)."""
    frame_mask = jnp.arange(data.features.shape[1]) < data.lengths[index][:, None]
    text = data.text_index[index]
    motion, caption, scale = model.apply(params, data.features[index], frame_mask,
                                         data.tokens[text].astype(jnp.float32),
                                         data.token_mask[text])
    hit = text[jnp.argmax(motion @ caption.T, axis=1)] == text
    return info_nce(motion, caption, scale, text), hit.mean()


def make_update(config: EvalTrainConfig, model: ContrastiveModel,
                optimizer: optax.GradientTransformation):
    """update(params, ema, opt_state, iteration, data, key) -> (params, ema, opt_state, loss,
    accuracy, grad_norm), jit-compiled."""

    @jax.jit
    def update(params, ema, opt_state, iteration, data, key):
        # Distinct pairs per batch: a repeated pair would be its own hard negative.
        count = data.lengths.shape[0]
        index = jax.random.choice(key, count, (min(config.batch, count),), replace=False)
        (loss, accuracy), grads = jax.value_and_grad(
            lambda p: batch_loss(model, p, data, index), has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        decay = jnp.minimum(config.ema_decay, (1.0 + iteration) / (10.0 + iteration))
        ema = jax.tree_util.tree_map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)
        return params, ema, opt_state, loss, accuracy, optax.tree.norm(grads)

    return update


def corpus_splits() -> tuple[list, list, str]:
    """(train pairs, test pairs, corpus hash) of the cached corpus, as (q, caption)."""
    from core.data.corpus import load_corpus

    corpus = load_corpus()
    train_pairs = [(p.q, p.caption) for p in corpus.split("train")]
    test_pairs = [(p.q, p.caption) for p in corpus.split("test")]
    return train_pairs, test_pairs, corpus.content_hash()


def train(config: EvalTrainConfig, model_config: EvaluatorConfig, run_dir: Path,
          pairs: Pairs, val_pairs: Pairs = (), *, data_hash: str = "custom",
          encoder: TextEncoder | None = None, cache_dir: Path | None = None,
          progress: bool = True) -> TrainState:
    """Run (or resume) training on `pairs` (q (T, 35), caption) in `run_dir`; returns the
    final state. `val_pairs` (up to `config.val_pairs` used) give the logged held-out loss."""
    encoder = encoder or TextEncoder()
    stats = run_feature_stats(run_dir, pairs, config.std_floor)
    # prepare_data reads only max_frames and text_tokens from the config, which ours shares.
    data = prepare_data(pairs, stats, model_config, encoder, cache_dir)
    model = ContrastiveModel(model_config)
    val = None
    if val_pairs:
        pick = np.random.default_rng(config.seed).choice(
            len(val_pairs), min(config.val_pairs, len(val_pairs)), replace=False)
        val_data = prepare_data([val_pairs[i] for i in sorted(pick)], stats, model_config,
                                encoder, cache_dir)
        val_index = jnp.arange(len(pick))
        val_fn = jax.jit(lambda p, d: batch_loss(model, p, d, val_index))

        def val(p):
            return val_fn(p, val_data)

    optimizer = make_optimizer(config)
    update = make_update(config, model, optimizer)
    params = init_params(model_config, jax.random.PRNGKey(config.seed))
    state = TrainState(params, params, optimizer.init(params), 0,
                       jax.random.PRNGKey(config.seed + 1))
    state = load_run(run_dir, state) or state
    run_info = {"train": asdict(config), "model": json.loads(model_config.to_json()),
                "data_hash": data_hash, "train_pairs": len(pairs),
                "params_count": count_params(params)}

    def step(params, ema, opt_state, iteration, key):
        params, ema, opt_state, loss, accuracy, grad_norm = update(
            params, ema, opt_state, iteration, data, key)
        return params, ema, opt_state, {"loss": float(loss), "top1": float(accuracy),
                                        "grad_norm": float(grad_norm)}

    def validate(ema):
        val_loss, val_top1 = val(ema)
        return {"val_loss": float(val_loss), "val_top1": float(val_top1)}

    return run_loop(step, state, config.iterations, run_dir, run_info,
                    checkpoint_every=config.checkpoint_every, val_every=config.val_every,
                    validate=None if val is None else validate, desc="evaluator",
                    shown=("loss", "val_top1"), progress=progress)


def retrieval(evaluator: Evaluator, pairs: Pairs, seed: int = 0) -> dict[str, float]:
    """R-precision top-1/2/3 (pool 32) of `pairs` under `evaluator`, one draw."""
    motions = evaluator.embed_motions([q for q, _ in pairs])
    texts = evaluator.embed_texts([c for _, c in pairs])
    scores = r_precision(texts, motions, np.random.default_rng(seed))
    return {f"top{k}": v for k, v in scores.items()}


def export_checkpoint(run_dir: Path, out_dir: Path, splits: dict[str, Pairs],
                      encoder: TextEncoder | None = None) -> dict[str, dict[str, float]]:
    """Write params.safetensors (EMA weights + feature statistics), config.json and card.md
    for the run's latest state; the card gets R-precision of each split in `splits` (>= 32
    pairs each), measured on the exported files. Returns those accuracies."""
    progress, log = export_ema_weights(run_dir, out_dir)
    iteration = progress["iteration"]
    wall = float(sum(r["seconds"] for r in log))
    final_loss = float(np.mean([r["loss"] for r in log[-100:]]))
    info = {"format": "insactor-evaluator", "model": progress["model"],
            "features": {"version": FEATURES_VERSION}, "text_encoder": TEXT_ENCODER_ID,
            "corpus_hash": progress["data_hash"], "train": progress["train"],
            "train_pairs": progress["train_pairs"], "params_count": progress["params_count"],
            "iterations": iteration, "wall_seconds": wall, "final_loss_last_100": final_loss}
    save_json(out_dir / "config.json", info)
    evaluator = Evaluator.load(out_dir, encoder)
    accuracy = {name: retrieval(evaluator, pairs) for name, pairs in splits.items()}
    save_json(out_dir / "config.json", {**info, "retrieval": accuracy})
    rows = [f"| {name} | {len(splits[name])} | {a['top1']:.3f} | {a['top2']:.3f} | "
            f"{a['top3']:.3f} |" for name, a in accuracy.items()]
    card = [
        "# Text-motion evaluator checkpoint",
        "",
        "Contrastive (symmetric InfoNCE) motion encoder over planner features and text head "
        f"over {TEXT_ENCODER_ID} (core/eval/evaluator.py), trained by "
        "core/eval/train_evaluator.py on the train split only; the metrics of "
        "core/eval/metrics.py are computed in its 256-d unit-norm space.",
        "",
        f"- Command: `.venv/bin/python -m core.eval.train_evaluator --iterations {iteration} "
        f"--run-dir {run_dir} --export {out_dir}`",
        f"- Iterations: {iteration} at batch {progress['train']['batch']}; optimiser time "
        f"{wall / 60:.1f} min on the 2-core development CPU (sum of per-iteration times)",
        f"- Data: text-motion corpus {progress['data_hash']}, {progress['train_pairs']} train "
        "pairs; features normalised by train-split statistics (in params.safetensors)",
        f"- Network: {progress['params_count'] / 1e6:.2f} M parameters; exported weights are "
        f"the EMA ({progress['train']['ema_decay']})",
        f"- Final training loss (mean of the last 100 iterations): {final_loss:.4f}",
        "",
        "Retrieval accuracy (R-precision: each motion against its caption and 31 random "
        "others, one draw):",
        "",
        "| split | pairs | top-1 | top-2 | top-3 |",
        "|---|---|---|---|---|",
        *rows,
    ]
    (out_dir / "card.md").write_text("\n".join(card) + "\n")
    return accuracy


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/evaluator"))
    parser.add_argument("--iterations", type=int, default=EvalTrainConfig.iterations)
    parser.add_argument("--export", type=Path, default=None,
                        help="after training, write the checkpoint directory here")
    args = parser.parse_args(argv)
    config = replace(EvalTrainConfig(), iterations=args.iterations)
    model_config = EvaluatorConfig()
    saved = args.run_dir / "progress.json"
    if saved.exists():  # resuming: the run's own settings win over the defaults
        data = load_json(saved)
        config = replace(EvalTrainConfig(**data["train"]), iterations=args.iterations)
        model_config = EvaluatorConfig.from_json(json.dumps(data["model"]))
    train_pairs, test_pairs, data_hash = corpus_splits()
    encoder = TextEncoder()
    start = time.perf_counter()
    state = train(config, model_config, args.run_dir, train_pairs, test_pairs,
                  data_hash=data_hash, encoder=encoder, cache_dir=default_cache_dir())
    print(f"trained to iteration {state.iteration} in {time.perf_counter() - start:.0f} s")
    if args.export is not None:
        accuracy = export_checkpoint(args.run_dir, args.export,
                                     {"train": train_pairs, "test": test_pairs}, encoder)
        print(json.dumps(accuracy, indent=2))


if __name__ == "__main__":
    main()
