"""Train the skill CVAE by back-propagating through Brax (DiffMimic-style, no RL).

    .venv/bin/python -m core.skills.train [--iterations N] [--run-dir runs/tracker] [--export]

Each iteration rolls `batch` windows of reference motion (random clips, mirrored included,
random start frames, small initial-state noise; optionally after a no-gradient lead-in of
the policy's own tracking) through the closed loop of `tracker.track`, with truncated
back-propagation, demo replay (reset to the reference when the mean body error exceeds
0.2 m) and global-norm clipping of each window's gradient. Loss = tracking terms + lambda
KL, every term logged by name (the window's loss: core/skills/window_loss.py; the settings
and the command line: core/skills/train_config.py). The run directory holds resumable state
(Flax msgpack) and a JSON-lines log; `--export` writes the committed checkpoint (see
`core.skills.checkpoint`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from tqdm import tqdm

from core.checkpoint import drop_log_after, load_json, save_json
from core.cpu_cores import parse_cores, pin_to_cores
from core.data.foot_contact import pin_feet
from core.data.library import load_library
from core.sim.simulator import SimConfig, load_system
from core.skills.model import SIM_INPUT_SIZE, TARGET_INPUT_SIZE, SkillConfig, SkillCVAE
from core.skills.references import build_bank, load_plans, make_start_sampler, normalizer_from_bank
from core.skills.train_config import (
    TrainConfig,
    argument_parser,
    configs_from_args,
    configs_from_progress,
)
from core.skills.warm_start import warm_start
from core.skills.window_loss import make_rollout_loss


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    iteration: int
    key: jax.Array


def init_params(skill: SkillConfig, seed: int) -> Any:
    model = SkillCVAE(skill)
    return model.init(jax.random.PRNGKey(seed), jnp.zeros(SIM_INPUT_SIZE),
                      jnp.zeros(TARGET_INPUT_SIZE))


def make_optimizer(config: TrainConfig, steps: int | None = None
                   ) -> optax.GradientTransformation:
    """Adam, after a linear warm-up of `config.warmup` iterations, optionally decaying to
    `config.final_learning_rate` by a cosine over the run's `steps` (default: all
    `config.iterations`); the gradient clipping happens per rollout window, before
    averaging (`train`)."""
    if config.final_learning_rate is not None:
        steps = config.iterations if steps is None else steps
        return optax.adam(optax.warmup_cosine_decay_schedule(
            0.0, config.learning_rate, config.warmup, max(steps, config.warmup + 1),
            config.final_learning_rate))
    if config.warmup <= 0:
        return optax.adam(config.learning_rate)
    return optax.adam(optax.linear_schedule(0.0, config.learning_rate, config.warmup))


def save_run(run_dir: Path, state: TrainState, configs: dict[str, Any]) -> None:
    """Resumable state (params, optimizer moments, PRNG key) as Flax msgpack bytes, beside
    the progress JSON. (The committed checkpoint is safetensors; this file is a run's.)"""
    tree = {"params": state.params, "opt_state": state.opt_state,
            "key": np.asarray(jax.random.key_data(state.key))}
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "state.msgpack.tmp"
    tmp.write_bytes(serialization.to_bytes(tree))
    tmp.replace(run_dir / "state.msgpack")
    save_json(run_dir / "progress.json", {"iteration": state.iteration, **configs})


def load_run(run_dir: Path, template: TrainState) -> TrainState | None:
    path = run_dir / "state.msgpack"
    if not path.exists():
        return None
    like = {"params": template.params, "opt_state": template.opt_state,
            "key": np.asarray(jax.random.key_data(template.key))}
    tree = serialization.from_bytes(like, path.read_bytes())
    iteration = load_json(run_dir / "progress.json")["iteration"]
    key = jax.random.wrap_key_data(jnp.asarray(tree["key"]))
    return TrainState(tree["params"], tree["opt_state"], iteration, key)


def train(config: TrainConfig, skill: SkillConfig, sim_config: SimConfig, run_dir: Path,
          progress: bool = True, init_from: Path | None = None) -> TrainState:
    """Run (or resume) training in `run_dir`; returns the final state. A new run starts from
    the exported checkpoint `init_from` when given (fresh optimizer moments)."""
    library = load_library()
    plans, plans_about = load_plans(Path(config.plans)) if config.plans else ([], None)
    bank = build_bank(library, config.loop_seconds, config.clips or None,
                      pin_feet if config.pin_feet else None, plans)
    loaded = None
    if init_from is not None:
        from core.skills.checkpoint import load_tracker

        loaded = load_tracker(init_from)
    # A continued network keeps the input statistics it was trained with, whatever clips
    # this run draws from.
    norm = normalizer_from_bank(bank) if loaded is None else loaded.norm
    sample_starts = make_start_sampler(bank, config.lead_in + config.window + 1,
                                       config.plan_share, config.clip_weights)
    sys = load_system(sim_config)
    model = SkillCVAE(skill)
    first_iteration = 0 if loaded is None else int(loaded.info["iteration"])
    optimizer = make_optimizer(config, config.iterations - first_iteration)
    loss_fn = make_rollout_loss(config, skill, sim_config, sys, model, bank, norm)

    window_grad = jax.value_and_grad(loss_fn, has_aux=True)

    def clipped_window_grad(params, key, start):
        """One window's gradient, clipped to `grad_clip` on its own. Gradients through
        contact-rich physics occasionally explode (norms of 1e12 seen): clipping the batch
        as a whole would let one such window set the direction of the whole update."""
        (_, metrics), grads = window_grad(params, key, start)
        norm = optax.global_norm(grads)
        scale = jnp.where(jnp.isfinite(norm), jnp.minimum(1.0, config.grad_clip / (norm + 1e-12)),
                          0.0)
        return jax.tree.map(lambda g: jnp.where(scale > 0, g * scale, 0.0), grads), metrics, norm

    @jax.jit
    def update(params, opt_state, key):
        pick_key, roll_key = jax.random.split(key)
        start = sample_starts(pick_key, config.batch)
        # Windows one after another (lax.map), not vmapped: batched, every window pays for
        # the others' contact-solver work and selects (measured 2x slower on 2 cores).
        grads, metrics, norms = jax.lax.map(
            lambda args: clipped_window_grad(params, *args),
            (jax.random.split(roll_key, config.batch), start))
        grads = jax.tree.map(lambda g: g.mean(axis=0), grads)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        metrics = jax.tree.map(jnp.mean, metrics)
        return optax.apply_updates(params, updates), opt_state, metrics, jnp.median(norms)

    params = init_params(skill, config.seed)
    earlier_wall = 0.0
    if loaded is not None:
        params = loaded.params
        earlier_wall = float(loaded.info["wall_seconds"])
    state = TrainState(params, optimizer.init(params), first_iteration,
                       jax.random.PRNGKey(config.seed + 1 + first_iteration))
    configs = {"train": asdict(config), "skill": asdict(skill), "sim": asdict(sim_config),
               "library_hash": library.content_hash(), "plans": plans_about,
               "init_from": None if init_from is None else str(init_from)}
    resumed = load_run(run_dir, state)
    if resumed is not None:
        if resumed.iteration > config.iterations:
            raise ValueError(f"{run_dir} is at iteration {resumed.iteration}, past the "
                             f"{config.iterations} asked for")
        state = resumed
        saved = load_json(run_dir / "progress.json")
        for name in ("warm_start_error_rad", "warm_start_seconds", "init_from"):
            configs[name] = saved.get(name)
    elif init_from is None and config.warm_start_steps > 0 and not skill.residual_on_feedforward:
        begin = time.perf_counter()
        params, error = warm_start(params, model, bank, norm, jax.random.PRNGKey(config.seed + 7),
                                   config.warm_start_steps, progress=progress)
        state = state._replace(params=params, opt_state=optimizer.init(params))
        configs["warm_start_error_rad"] = error
        configs["warm_start_seconds"] = time.perf_counter() - begin
    if (run_dir / "progress.json").exists():  # keep what a resumed run was continued from
        earlier_wall = load_json(run_dir / "progress.json").get("earlier_wall_seconds", 0.0)
    configs["earlier_wall_seconds"] = earlier_wall
    save_json(run_dir / "normalizer.json", {k: np.asarray(v).tolist()
                                            for k, v in norm._asdict().items()})
    log_path = run_dir / "log.jsonl"
    drop_log_after(log_path, state.iteration)
    bar = tqdm(total=config.iterations, initial=state.iteration, disable=not progress,
               desc="tracker", dynamic_ncols=True)
    params, opt_state, key = state.params, state.opt_state, state.key
    iteration = state.iteration
    while iteration < config.iterations:
        key, step_key = jax.random.split(key)
        start_time = time.perf_counter()
        params, opt_state, metrics, grad_norm = update(params, opt_state, step_key)
        metrics = {k: float(v) for k, v in metrics._asdict().items()}
        iteration += 1
        record = {"iteration": iteration, **metrics, "grad_norm": float(grad_norm),
                  "seconds": time.perf_counter() - start_time, "time": time.time()}
        with log_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        bar.set_postfix(loss=f"{metrics['loss']:.3f}", err=f"{metrics['body_error_m']:.3f}",
                        replay=f"{metrics['replay_rate']:.2f}")
        bar.update(1)
        if iteration % config.checkpoint_every == 0 and iteration < config.iterations:
            save_run(run_dir, TrainState(params, opt_state, iteration, key), configs)
    bar.close()
    # Saved at the end even when nothing ran: a run stopped at a saved iteration and resumed
    # with that as its --iterations then records the run it is, the same draws and steps as
    # a run asked for that many from the start (at a constant learning rate; a cosine decay,
    # --final-learning-rate, spans the iterations the run was started with).
    final = TrainState(params, opt_state, iteration, key)
    save_run(run_dir, final, configs)
    return final



def main(argv: list[str] | None = None) -> None:
    args = argument_parser().parse_args(argv)
    pin_to_cores(parse_cores(args.cpu_cores))
    config, skill, sim_config = configs_from_args(args)
    saved = args.run_dir / "progress.json"
    if saved.exists():  # resuming: the run's own settings win over the defaults
        config, skill, sim_config = configs_from_progress(load_json(saved), args.iterations)
    start = time.perf_counter()
    state = train(config, skill, sim_config, args.run_dir, init_from=args.init_from)
    print(f"trained to iteration {state.iteration} in {time.perf_counter() - start:.0f} s")
    if args.export is not None:
        from core.skills.checkpoint import export_checkpoint

        export_checkpoint(args.run_dir, args.export)


if __name__ == "__main__":
    main()
