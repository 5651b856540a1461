"""Train the diffusion planner on the text-motion corpus.

    .venv/bin/python -m core.planner.train [--iterations N] [--run-dir runs/planner]
                                           [--export checkpoints/planner]

Data: the corpus's train pairs, each canonicalised (start at the origin facing +x), turned
into planner features, normalised by statistics of the train split, padded to 196 frames
with a frame mask. Frozen MiniLM token features of every caption are computed once and
cached (keyed by a hash of the captions, the encoder and the token count). Each iteration
draws a batch of pairs, a timestep t ~ U[0, N) and noise per pair, drops the text for 10%
of them (classifier-free guidance) and regresses x0 with an MSE over valid frames only
(InsActor / MDM). Adam at 2e-4 (paper) after a short linear warm-up, global-norm clipping,
and an exponential moving average of the weights, which is what gets exported: diffusion
samples are sensitive to the last steps' weight noise at a constant learning rate, and the
EMA is a cheap average over the last ~1000 steps (Ho et al. 2020 use one too).
The run directory holds resumable state (Flax msgpack) and a JSON-lines log; `--export`
writes the committed checkpoint: params.safetensors, config.json, card.md and the curve.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from tqdm import tqdm

from core.checkpoint import drop_log_after, load_json, load_tensors, save_json, save_tensors
from core.data.library import default_cache_dir
from core.planner.features import (
    FEATURE_SIZE,
    FEATURES_VERSION,
    LAYOUT,
    ROOT_ENCODINGS,
    ROOT_XY,
    FeatureStats,
    canonicalize,
    encode_root,
    features_from_q,
)
from core.planner.model import Denoiser, DenoiserConfig, count_params, init_params
from core.planner.planner import encode_texts
from core.planner.sampling import SamplerConfig
from core.planner.schedule import Schedule, ScheduleConfig
from core.text.encoder import INSTALL_COMMAND, TextEncoder

REPO = Path(__file__).resolve().parents[2]
CURVE_PNG = REPO / "docs" / "images" / "planner_training.png"
TEXT_ENCODER_ID = "sentence-transformers/all-MiniLM-L6-v2 token features (" + \
    INSTALL_COMMAND.split()[-1] + ")"


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper values where it gives them)."""

    iterations: int = 6000  # optimiser steps
    batch: int = 32  # pairs per step
    learning_rate: float = 2e-4  # Adam (paper: 2e-4)
    warmup: int = 200  # linear learning-rate warm-up [iterations]
    grad_clip: float = 1.0  # global-norm clipping
    cond_drop: float = 0.1  # fraction of samples trained without text (paper: ~10%)
    root_weight: float = 1.0  # loss weight of the root x, y and heading features (see loss)
    root_encoding: str = "steps"  # root x, y as "steps" or "positions" (features.encode_root)
    path_weight: float = 0.0  # with steps: loss weight of the integrated root path [1/m^2]
    ema_decay: float = 0.999  # EMA of the weights; ramped up as (1 + n) / (10 + n) early on
    std_floor: float = 1e-2  # lower bound on a feature's std for normalisation
    val_pairs: int = 64  # held-out (test split) pairs for the periodic validation loss
    val_every: int = 250  # validation loss this often [iterations] (EMA weights)
    checkpoint_every: int = 100  # save resumable state this often [iterations]
    seed: int = 0
    pin_feet: bool = False  # the corpus with its stance feet pinned (CorpusConfig.pin_feet)


class PlannerData(NamedTuple):
    """Padded training arrays (device-resident, indexed inside the jitted step)."""

    features: jax.Array  # (N, T, F) normalised features, zero on padded frames
    lengths: jax.Array  # (N,) int32 valid frames
    text_index: jax.Array  # (N,) int32 row of each pair's caption in `tokens`
    tokens: jax.Array  # (U, L, 384) float16 frozen MiniLM token features, unique captions
    token_mask: jax.Array  # (U, L) bool


def sequence_features(q: np.ndarray) -> np.ndarray:
    """Raw planner features (T, F) float32 of a motion q (T, 35), canonicalised first."""
    canonical, _ = canonicalize(np.asarray(q, np.float64))
    return features_from_q(canonical).astype(np.float32)


def run_feature_stats(run_dir: Path, pairs: Sequence[tuple[np.ndarray, str]],
                      std_floor: float, root_encoding: str = "positions") -> FeatureStats:
    """Feature statistics of a run (root x, y in `root_encoding`): computed from `pairs` and
    saved on the first start, read back when resuming (so a resumed run keeps its
    normalisation)."""
    path = run_dir / "feature_stats.safetensors"
    if path.exists():
        return FeatureStats.from_tensors(load_tensors(path))
    stats = FeatureStats.from_sequences(
        [encode_root(sequence_features(q), root_encoding) for q, _ in pairs], std_floor)
    save_tensors(path, stats.tensors())
    return stats


def caption_features(encoder: TextEncoder, captions: Sequence[str], length: int,
                     cache_dir: Path | None, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """MiniLM token features (U, length, 384) float16 and masks (U, length) of `captions`,
    read from or written to `cache_dir` (no caching when None)."""
    digest = hashlib.sha256(f"{TEXT_ENCODER_ID}|{length}|".encode())
    for caption in captions:
        digest.update(caption.encode() + b"\0")
    path = None if cache_dir is None else cache_dir / f"planner_text_{digest.hexdigest()[:16]}.npz"
    if path is not None and path.exists():
        with np.load(path) as data:
            return data["tokens"], data["mask"]
    chunks = [encode_texts(encoder, captions[i:i + batch], length)
              for i in range(0, len(captions), batch)]
    tokens = np.concatenate([c[0] for c in chunks]).astype(np.float16)
    mask = np.concatenate([c[1] for c in chunks])
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, tokens=tokens, mask=mask)
        tmp.replace(path)
    return tokens, mask


def prepare_data(pairs: Sequence[tuple[np.ndarray, str]], stats: FeatureStats,
                 config: DenoiserConfig, encoder: TextEncoder,
                 cache_dir: Path | None, root_encoding: str = "positions") -> PlannerData:
    """PlannerData of (q (T_i, 35), caption) pairs, T_i <= max_frames, the root x, y in
    `root_encoding` (the evaluator reads positions)."""
    frames = config.max_frames
    features = np.zeros((len(pairs), frames, FEATURE_SIZE), np.float32)
    lengths = np.zeros(len(pairs), np.int32)
    for i, (q, _) in enumerate(pairs):
        if not 1 <= len(q) <= frames:
            raise ValueError(f"pair {i} has {len(q)} frames, expected 1..{frames}")
        features[i, :len(q)] = stats.normalize(encode_root(sequence_features(q), root_encoding))
        lengths[i] = len(q)
    captions = sorted({caption for _, caption in pairs})
    row = {caption: i for i, caption in enumerate(captions)}
    tokens, mask = caption_features(encoder, captions, config.text_tokens, cache_dir)
    return PlannerData(jnp.asarray(features), jnp.asarray(lengths),
                       jnp.asarray([row[c] for _, c in pairs], jnp.int32),
                       jnp.asarray(tokens), jnp.asarray(mask))


def feature_weights(root_weight: float) -> np.ndarray:
    """(F,) loss weight per feature: `root_weight` on root x, y and heading, 1 elsewhere.

    The root trajectory is 4 of 99 features, so an unweighted MSE lets the denoiser be
    sloppy exactly where waypoints are inpainted: plans then jump to pinned root values
    instead of walking there. Emphasising these features is the remedy GMD (Karunratanakul
    et al., ICCV 2023) found for diffusion models that ignore sparse root keyframes.
    """
    weights = np.ones(FEATURE_SIZE, np.float32)
    weights[LAYOUT["root_xy"]] = root_weight
    weights[LAYOUT["heading_cos_sin"]] = root_weight
    return weights


def masked_mse(prediction: jax.Array, target: jax.Array, frame_mask: jax.Array,
               weights: jax.Array | None = None) -> jax.Array:
    """Weighted mean squared error over valid frames (B, T) of (B, T, F) arrays.

    weights: (F,) per-feature weights (None: all 1); the mean is over the weight mass, so a
    uniform weight of 1 is the plain MSE. Padded entries are selected away with `where`
    (NaN there cannot leak) and the count is floored, so an all-padding batch gives 0.
    """
    weights = jnp.ones(prediction.shape[-1]) if weights is None else weights
    error = jnp.where(frame_mask[..., None], weights * (prediction - target) ** 2, 0.0)
    count = jnp.maximum(frame_mask.sum() * weights.sum(), 1e-6)
    return error.sum() / count


class PathTerm(NamedTuple):
    """The integrated-path loss term of a steps-encoded planner (`root_path_error`)."""

    weight: float  # [1/m^2]
    mean: jax.Array  # (2,) [m] the root steps' normalisation
    std: jax.Array  # (2,) [m]


def root_path_error(prediction: jax.Array, target: jax.Array, frame_mask: jax.Array,
                    term: PathTerm) -> jax.Array:
    """Mean squared distance [m^2] between the root paths (cumulative sums) of predicted and
    true normalised steps (B, T, F), over the valid frames (B, T).

    Why: per-frame step errors that the x0 MSE finds small add up along the sequence; a
    steps planner trained on the MSE alone let "stands still" drift 0.3-0.6 m in 6 s
    (docs/planner.md). This term charges the drift itself, like MDM's geometric losses.
    """
    def path(x: jax.Array) -> jax.Array:
        steps = jnp.where(frame_mask[..., None], x[..., ROOT_XY] * term.std + term.mean, 0.0)
        return jnp.cumsum(steps, axis=1)

    error = jnp.where(frame_mask[..., None], (path(prediction) - path(target)) ** 2, 0.0)
    return error.sum() / jnp.maximum(2.0 * frame_mask.sum(), 1e-6)


def diffusion_loss(model: Denoiser, schedule: Schedule, params: Any, data: PlannerData,
                   index: jax.Array, key: jax.Array, cond_drop: float,
                   weights: jax.Array | None = None, path: PathTerm | None = None) -> jax.Array:
    """x0 MSE of the pairs `index` (B,) at random timesteps, text dropped at `cond_drop`,
    features weighted by `weights` (F,) (`feature_weights`; None: unweighted), plus
    `path.weight` x `root_path_error` when `path` is given."""
    t_key, noise_key, drop_key = jax.random.split(key, 3)
    x0 = data.features[index]
    frame_mask = jnp.arange(x0.shape[1]) < data.lengths[index][:, None]
    t = jax.random.randint(t_key, index.shape, 0, schedule.num_steps)
    x_t = schedule.q_sample(x0, t, jax.random.normal(noise_key, x0.shape))
    x_t = jnp.where(frame_mask[..., None], x_t, 0.0)  # as the sampler keeps padding
    drop = jax.random.uniform(drop_key, index.shape) < cond_drop
    text = data.text_index[index]
    prediction = model.apply(params, x_t, t, data.tokens[text].astype(jnp.float32),
                             data.token_mask[text], frame_mask, drop)
    loss = masked_mse(prediction, x0, frame_mask, weights)
    if path is not None:
        loss = loss + path.weight * root_path_error(prediction, x0, frame_mask, path)
    return loss


class TrainState(NamedTuple):
    params: Any
    ema: Any
    opt_state: Any
    iteration: int
    key: jax.Array


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    warmup = optax.linear_schedule(0.0, config.learning_rate, max(config.warmup, 1))
    schedule = optax.join_schedules([warmup, optax.constant_schedule(config.learning_rate)],
                                    [config.warmup])
    return optax.chain(optax.clip_by_global_norm(config.grad_clip), optax.adam(schedule))


def make_update(config: TrainConfig, model: Denoiser, schedule: Schedule,
                optimizer: optax.GradientTransformation, stats: FeatureStats):
    """update(params, ema, opt_state, iteration, data, key) -> (params, ema, opt_state,
    loss, grad_norm), jit-compiled. `stats` normalise the training features."""
    weights = jnp.asarray(feature_weights(config.root_weight))
    path = None
    if config.path_weight > 0:
        if config.root_encoding != "steps":
            raise ValueError("path_weight needs root_encoding 'steps'")
        path = PathTerm(config.path_weight, jnp.asarray(stats.mean[ROOT_XY]),
                        jnp.asarray(stats.std[ROOT_XY]))

    @jax.jit
    def update(params, ema, opt_state, iteration, data, key):
        index_key, loss_key = jax.random.split(key)
        index = jax.random.randint(index_key, (config.batch,), 0, data.lengths.shape[0])
        loss, grads = jax.value_and_grad(diffusion_loss, argnums=2)(
            model, schedule, params, data, index, loss_key, config.cond_drop, weights, path)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        decay = jnp.minimum(config.ema_decay, (1.0 + iteration) / (10.0 + iteration))
        ema = jax.tree_util.tree_map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)
        return params, ema, opt_state, loss, optax.tree.norm(grads)

    return update


def make_validation(model: Denoiser, schedule: Schedule, data: PlannerData, seed: int):
    """val(params) -> loss on all pairs of `data` at fixed timesteps, noise and no dropout."""
    count = int(data.lengths.shape[0])
    index = jnp.arange(count)
    key = jax.random.PRNGKey(seed)

    @jax.jit
    def val(params, data):
        return diffusion_loss(model, schedule, params, data, index, key, 0.0)

    return lambda params: val(params, data)


def save_run(run_dir: Path, state: TrainState, progress: dict[str, Any]) -> None:
    """Resumable state (params, EMA, optimiser moments, PRNG key) as Flax msgpack bytes,
    beside the progress JSON. (The committed checkpoint is safetensors; this is a run's.)"""
    tree = {"params": state.params, "ema": state.ema, "opt_state": state.opt_state,
            "key": np.asarray(jax.random.key_data(state.key))}
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "state.msgpack.tmp"
    tmp.write_bytes(serialization.to_bytes(tree))
    tmp.replace(run_dir / "state.msgpack")
    save_json(run_dir / "progress.json", {**progress, "iteration": state.iteration})


def load_run(run_dir: Path, template: TrainState) -> TrainState | None:
    path = run_dir / "state.msgpack"
    if not path.exists():
        return None
    like = {"params": template.params, "ema": template.ema, "opt_state": template.opt_state,
            "key": np.asarray(jax.random.key_data(template.key))}
    tree = serialization.from_bytes(like, path.read_bytes())
    iteration = load_json(run_dir / "progress.json")["iteration"]
    key = jax.random.wrap_key_data(jnp.asarray(tree["key"]))
    return TrainState(tree["params"], tree["ema"], tree["opt_state"], iteration, key)


def corpus_pairs(val_pairs: int, seed: int, pin_feet: bool = False
                 ) -> tuple[list, list, str]:
    """(train pairs, validation pairs drawn from the test split, corpus hash) of the
    default corpus, or of the one with pinned stance feet."""
    from core.data.corpus import CorpusConfig, load_corpus

    corpus = load_corpus(config=CorpusConfig(pin_feet=pin_feet))
    train = [(p.q, p.caption) for p in corpus.split("train")]
    test = corpus.split("test")
    pick = np.random.default_rng(seed).choice(len(test), min(val_pairs, len(test)),
                                              replace=False)
    val = [(test[i].q, test[i].caption) for i in sorted(pick)]
    return train, val, corpus.content_hash()


def train(config: TrainConfig, model_config: DenoiserConfig, run_dir: Path, *,
          schedule_config: ScheduleConfig | None = None,
          pairs: Sequence[tuple[np.ndarray, str]] | None = None,
          val_pairs: Sequence[tuple[np.ndarray, str]] = (), data_hash: str = "custom",
          encoder: TextEncoder | None = None, cache_dir: Path | None = None,
          init_from: Path | None = None, progress: bool = True) -> TrainState:
    """Run (or resume) training in `run_dir`; returns the final state.

    pairs: (q (T, 35), caption) training pairs; None loads the corpus (train split, with
    `config.val_pairs` test pairs for validation and the corpus hash as `data_hash`).
    cache_dir: where caption features are cached (None with the corpus: the default cache).
    init_from: a planner checkpoint directory whose weights a new run starts from (same
    network shape; ignored when resuming): fine-tuning, e.g. into another root encoding.
    """
    schedule_config = schedule_config or ScheduleConfig()
    if pairs is None:
        pairs, val_pairs, data_hash = corpus_pairs(config.val_pairs, config.seed,
                                                   config.pin_feet)
        cache_dir = cache_dir or default_cache_dir()
    encoder = encoder or TextEncoder()
    stats = run_feature_stats(run_dir, pairs, config.std_floor, config.root_encoding)
    data = prepare_data(pairs, stats, model_config, encoder, cache_dir, config.root_encoding)
    val = None
    if val_pairs:
        val_data = prepare_data(val_pairs, stats, model_config, encoder, cache_dir,
                                config.root_encoding)
        val = make_validation(Denoiser(model_config), Schedule.from_config(schedule_config),
                              val_data, config.seed + 2)
    model = Denoiser(model_config)
    schedule = Schedule.from_config(schedule_config)
    optimizer = make_optimizer(config)
    update = make_update(config, model, schedule, optimizer, stats)
    params = init_params(model_config, jax.random.PRNGKey(config.seed))
    previous = load_json(run_dir / "progress.json") if (run_dir / "progress.json").exists() \
        else {}
    initial = previous.get("init_from")
    if init_from is not None and not previous:
        params = checkpoint_params(init_from, params)
        initial = {"checkpoint": str(init_from),
                   "iterations": load_json(init_from / "config.json")["iterations"]}
    state = TrainState(params, params, optimizer.init(params), 0,
                       jax.random.PRNGKey(config.seed + 1))
    state = load_run(run_dir, state) or state
    # A run continued with another root weight (e.g. fine-tuning) records from when each held.
    # (A run saved before the weight existed trained with 1.)
    earlier = previous["train"].get("root_weight", 1.0) if previous else config.root_weight
    phases = previous.get("phases") or [{"from_iteration": 0, "root_weight": earlier}]
    if phases[-1]["root_weight"] != config.root_weight:
        phases.append({"from_iteration": state.iteration, "root_weight": config.root_weight})
    run_info = {"phases": phases, "train": asdict(config), "model": asdict(model_config),
                "schedule": asdict(schedule_config), "data_hash": data_hash,
                "train_pairs": len(pairs), "val_pairs": len(val_pairs),
                "params_count": count_params(params), "init_from": initial}

    def step(params, ema, opt_state, iteration, key):
        params, ema, opt_state, loss, grad_norm = update(params, ema, opt_state, iteration,
                                                         data, key)
        return params, ema, opt_state, {"loss": float(loss), "grad_norm": float(grad_norm)}

    return run_loop(step, state, config.iterations, run_dir, run_info,
                    checkpoint_every=config.checkpoint_every, val_every=config.val_every,
                    validate=None if val is None else lambda ema: {"val_loss": float(val(ema))},
                    desc="planner", shown=("loss", "val_loss"), progress=progress)


def checkpoint_params(directory: Path, like: Any) -> Any:
    """The weights {"params": ...} of the planner checkpoint in `directory`, checked against
    the shapes of `like` (a network of another shape cannot be fine-tuned from it)."""
    loaded = {"params": load_tensors(directory / "params.safetensors")["params"]}
    shapes = jax.tree_util.tree_map(np.shape, like)
    if jax.tree_util.tree_map(np.shape, loaded) != shapes:
        raise ValueError(f"{directory}: its network has another shape than this run's")
    return jax.tree_util.tree_map(jnp.asarray, loaded)


StepFn = Callable[[Any, Any, Any, int, jax.Array], tuple[Any, Any, Any, dict[str, float]]]


def run_loop(step: StepFn, state: TrainState, iterations: int, run_dir: Path,
             run_info: dict[str, Any], *, checkpoint_every: int, val_every: int,
             validate: Callable[[Any], dict[str, float]] | None, desc: str,
             shown: Sequence[str], progress: bool = True) -> TrainState:
    """The resumable loop of the EMA trainers (this one and the evaluator's).

    step(params, ema, opt_state, iteration, key) -> (params, ema, opt_state, metrics) makes
    one update; every iteration appends {"iteration", **metrics, "seconds", "time"} (plus
    validate(ema)'s metrics every `val_every` and at the end) to run_dir/log.jsonl, the bar
    shows the `shown` metrics, and the state is saved every `checkpoint_every` and at the end.
    """
    log_path = run_dir / "log.jsonl"
    drop_log_after(log_path, state.iteration)
    bar = tqdm(total=iterations, initial=state.iteration, disable=not progress, desc=desc,
               dynamic_ncols=True)
    params, ema, opt_state, key = state.params, state.ema, state.opt_state, state.key
    iteration = state.iteration
    while iteration < iterations:
        key, step_key = jax.random.split(key)
        start = time.perf_counter()
        params, ema, opt_state, metrics = step(params, ema, opt_state, iteration, step_key)
        record = {"iteration": iteration + 1, **metrics,
                  "seconds": time.perf_counter() - start, "time": time.time()}
        iteration += 1
        if validate is not None and (iteration % val_every == 0 or iteration == iterations):
            record |= validate(ema)
        with log_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        bar.set_postfix({name: f"{record[name]:.4f}" for name in shown if name in record})
        bar.update(1)
        if iteration % checkpoint_every == 0 or iteration == iterations:
            save_run(run_dir, TrainState(params, ema, opt_state, iteration, key), run_info)
    bar.close()
    return TrainState(params, ema, opt_state, iteration, key)


def read_log(run_dir: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]


def plot_curve(log: list[dict[str, float]], path: Path) -> None:
    """Training loss (raw and smoothed) and validation loss against iteration, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = np.array([r["iteration"] for r in log])
    loss = np.array([r["loss"] for r in log])
    width = max(1, len(loss) // 50)
    smooth = np.convolve(loss, np.ones(width) / width, mode="valid")
    fig, ax = plt.subplots(figsize=(7, 3.8))
    ax.plot(it, loss, alpha=0.25, color="tab:blue")
    ax.plot(it[width - 1:], smooth, color="tab:blue", label="train (batch)")
    val = [(r["iteration"], r["val_loss"]) for r in log if "val_loss" in r]
    if val:
        ax.plot(*zip(*val, strict=True), "o-", color="tab:orange", label="held-out (EMA)")
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("x0 MSE (normalised features)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def export_ema_weights(run_dir: Path, out_dir: Path) -> tuple[dict[str, Any], list[dict]]:
    """out_dir/params.safetensors from the run's latest state (EMA weights + feature
    statistics), shared by the EMA trainers' exports; returns the run's progress record
    and its log up to that state's iteration."""
    progress = load_json(run_dir / "progress.json")
    state = serialization.msgpack_restore((run_dir / "state.msgpack").read_bytes())
    stats = load_tensors(run_dir / "feature_stats.safetensors")
    iteration = progress["iteration"]
    save_tensors(out_dir / "params.safetensors",
                 {"params": state["ema"]["params"], "feature_stats": stats},
                 metadata={"iteration": str(iteration)})
    return progress, [r for r in read_log(run_dir) if r["iteration"] <= iteration]


def checkpoint_lineage(initial: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The planner checkpoints a run was fine-tuned from, earliest first: per stage its
    directory, the command(s) of its card, iterations, optimiser seconds and corpus hash.
    Read from each stage's config.json and card.md, so a committed checkpoint keeps its
    history when the run directories are gone."""
    if not initial:
        return []
    directory = Path(initial["checkpoint"])
    stage = load_json(directory / "config.json")
    command = next(line for line in (directory / "card.md").read_text().splitlines()
                   if line.startswith("- Command")).split(": ", 1)[1]
    return [*(stage.get("lineage") or checkpoint_lineage(stage.get("init_from"))),
            {"checkpoint": str(directory), "commands": command,
             "iterations": stage["iterations"], "wall_seconds": stage["wall_seconds"],
             "corpus_hash": stage["corpus_hash"]}]


def export_checkpoint(run_dir: Path, out_dir: Path, curve_png: Path = CURVE_PNG) -> None:
    """Write params.safetensors (EMA weights + feature statistics), config.json and card.md
    for the run's latest state, and the training curve to `curve_png`."""
    progress, log = export_ema_weights(run_dir, out_dir)
    iteration = progress["iteration"]
    tail = log[-100:]
    final_loss = float(np.mean([r["loss"] for r in tail]))
    vals = [r["val_loss"] for r in log if "val_loss" in r]
    wall = float(sum(r["seconds"] for r in log))
    info = {
        "format": "insactor-planner",
        "model": progress["model"],
        "schedule": progress["schedule"],
        "sampler": asdict(SamplerConfig()),
        "features": {"version": FEATURES_VERSION, "size": FEATURE_SIZE,
                     "layout": {k: [s.start, s.stop] for k, s in LAYOUT.items()},
                     "root_encoding": progress["train"]["root_encoding"]},
        "text_encoder": TEXT_ENCODER_ID,
        "corpus_hash": progress["data_hash"],
        "train": progress["train"],
        "train_pairs": progress["train_pairs"],
        "params_count": progress["params_count"],
        "iterations": iteration,
        "wall_seconds": wall,
        "final_loss_last_100": final_loss,
        "final_val_loss": vals[-1] if vals else None,
        "init_from": progress.get("init_from"),
        "lineage": checkpoint_lineage(progress.get("init_from")),
    }
    save_json(out_dir / "config.json", info)
    plot_curve(log, curve_png)
    model = progress["model"]
    phases = progress.get("phases") or [{"from_iteration": 0, "root_weight": 1.0}]
    ends = [phase["from_iteration"] for phase in phases[1:]] + [iteration]
    initial = progress.get("init_from")
    start_flag = f" --init-from {initial['checkpoint']}" if initial else ""
    train_config = progress["train"]
    path_flag = (f" --root-encoding {train_config['root_encoding']}"
                 + (f" --path-weight {train_config['path_weight']:g}"
                    if train_config.get("path_weight") else "")
                 + (" --pin-feet" if train_config.get("pin_feet") else ""))
    card = [
        "# Diffusion planner checkpoint",
        "",
        "Text-conditioned x0-predicting transformer (core/planner/model.py) over planner "
        "features (core/planner/features.py), trained by core/planner/train.py.",
        "",
        "- Command" + ("s, in order" if len(phases) > 1 else "") + ": " + "; ".join(
            f"`.venv/bin/python -m core.planner.train --iterations {end} --run-dir {run_dir}"
            + (start_flag if index == 0 else "")
            + (f" --root-weight {phase['root_weight']:g}" if phase["root_weight"] != 1 else "")
            + (path_flag if index == 0 else "")
            + (f" --export {out_dir}`" if end == iteration else "`")
            for index, (phase, end) in enumerate(zip(phases, ends, strict=True))),
        *([f"- Initialised from the planner in `{initial['checkpoint']}` ({initial['iterations']}"
           " iterations), fine-tuned here. How that one was made, earliest stage first:"]
          if initial else []),
        *[f"  - `{stage['checkpoint']}`: {stage['commands']} ({stage['iterations']} "
          f"iterations, {stage['wall_seconds'] / 3600:.2f} h, corpus {stage['corpus_hash']})"
          for stage in info["lineage"]],
        f"- Root x, y encoded as {progress['train']['root_encoding']} "
        "(`core.planner.features.encode_root`)"
        + (f"; integrated root path loss weight {progress['train']['path_weight']:g} "
           "(`root_path_error`)" if progress["train"].get("path_weight") else ""),
        "- Root-trajectory loss weight (`feature_weights`): " + ", ".join(
            f"{phase['root_weight']:g} from iteration {phase['from_iteration']}"
            for phase in phases) + "; the held-out loss is always unweighted",
        f"- Iterations: {iteration} at batch {progress['train']['batch']}; optimiser time "
        f"{wall / 3600:.2f} h on the 2-core development CPU (sum of per-iteration times)"
        + (f"; {(wall + sum(st['wall_seconds'] for st in info['lineage'])) / 3600:.2f} h "
           "with the stages before it" if info["lineage"] else ""),
        f"- Data: text-motion corpus {progress['data_hash']}, {progress['train_pairs']} train "
        "pairs" + (", stance feet pinned (`CorpusConfig.pin_feet`)"
                   if train_config.get("pin_feet") else "")
        + "; features normalised by train-split statistics (in params.safetensors)",
        f"- Network: {progress['params_count'] / 1e6:.2f} M parameters; latent "
        f"{model['latent']}, {model['layers']} blocks, {model['heads']} heads, MLP "
        f"{model['ff']}, {model['frames_per_token']} frames per token; "
        f"{model['text_layers']} text layers over {TEXT_ENCODER_ID}",
        f"- Diffusion: {progress['schedule']['num_steps']} steps, linear betas "
        f"{progress['schedule']['beta_start']:g} to {progress['schedule']['beta_end']:g}; "
        "sampling DDIM 50 steps, guidance 2.5; exported weights are the EMA "
        f"({progress['train']['ema_decay']})",
        f"- Final training loss (mean of the last 100 iterations): {final_loss:.4f}"
        + (f"; held-out loss (EMA): {vals[-1]:.4f}" if vals else ""),
        "",
        "![training curve](../../docs/images/planner_training.png)",
    ]
    (out_dir / "card.md").write_text("\n".join(card) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/planner"))
    parser.add_argument("--iterations", type=int, default=TrainConfig.iterations)
    parser.add_argument("--batch", type=int, default=TrainConfig.batch)
    parser.add_argument("--root-weight", type=float, default=None,
                        help="loss weight of the root trajectory features (default "
                             f"{TrainConfig.root_weight}; given when resuming, it changes "
                             "the run's weight from its current iteration on)")
    parser.add_argument("--root-encoding", choices=ROOT_ENCODINGS,
                        default=TrainConfig.root_encoding,
                        help="root x, y as per-frame steps or absolute positions (new runs)")
    parser.add_argument("--path-weight", type=float, default=TrainConfig.path_weight,
                        help="with steps: weight of the integrated root path loss (new runs)")
    parser.add_argument("--pin-feet", action="store_true",
                        help="train on the corpus with its stance feet pinned (new runs)")
    parser.add_argument("--init-from", type=Path, default=None,
                        help="a planner checkpoint directory a new run starts from")
    parser.add_argument("--export", type=Path, default=None,
                        help="after training, write the checkpoint directory here")
    args = parser.parse_args(argv)
    weight = {} if args.root_weight is None else {"root_weight": args.root_weight}
    config = replace(TrainConfig(), iterations=args.iterations, batch=args.batch,
                     root_encoding=args.root_encoding, path_weight=args.path_weight,
                     pin_feet=args.pin_feet, **weight)
    model_config = DenoiserConfig()
    schedule_config = ScheduleConfig()
    saved = args.run_dir / "progress.json"
    if saved.exists():  # resuming: the run's own settings win over the defaults
        data = load_json(saved)
        # Runs saved before the root encoding was an option trained on positions.
        saved_train = {"root_encoding": "positions", "path_weight": 0.0, "pin_feet": False,
                       **data["train"]}
        config = replace(TrainConfig(**saved_train), iterations=args.iterations, **weight)
        model_config = DenoiserConfig(**data["model"])
        schedule_config = ScheduleConfig(**data["schedule"])
    start = time.perf_counter()
    state = train(config, model_config, args.run_dir, schedule_config=schedule_config,
                  init_from=args.init_from)
    print(f"trained to iteration {state.iteration} in {time.perf_counter() - start:.0f} s")
    if args.export is not None:
        export_checkpoint(args.run_dir, args.export)


if __name__ == "__main__":
    main()
