"""How rough is the tracker's loss? Adam on one fixed window, at several learning rates.

    .venv/bin/python -m bench.tracker_window [--lr 3e-4 1e-4 3e-5] [--steps 12]

From the server's checkpoint, the same rollout window (walk, from frame 10; no initial
noise, no demo replay, the gradient through the whole window) is optimised alone, every
step with the same skill samples, so the loss can only move because the weights did. A
learning rate at which even this loss does not fall steadily is too large for training on
random windows (docs/tracker.md). Prints one line per step and, with --json, a last line
{lr: [loss per step]}.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
import optax

from core.data.library import load_library
from core.sim.simulator import load_system
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.references import build_bank
from core.skills.train_config import TrainConfig
from core.skills.window_loss import make_rollout_loss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lr", type=float, nargs="+", default=[3e-4, 1e-4, 3e-5])
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--window", type=int, default=24, help="control steps")
    parser.add_argument("--clip", default="walk")
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    bank = build_bank(load_library())
    tracker = load_tracker(args.tracker)
    config = replace(TrainConfig(), window=args.window, truncate_every=args.window,
                     init_angle_noise=0.0, init_rate_noise=0.0, replay_threshold_m=1e9)
    loss_fn = make_rollout_loss(config, tracker.skill_config, tracker.sim_config,
                                load_system(tracker.sim_config), tracker.model, bank,
                                tracker.norm)
    start = int(np.flatnonzero(np.asarray(bank.clip_id) == bank.names.index(args.clip))[0]) + 10
    key = jax.random.PRNGKey(0)
    value_and_grad = jax.jit(jax.value_and_grad(lambda p: loss_fn(p, key, start), has_aux=True))
    clip = optax.clip_by_global_norm(TrainConfig.grad_clip)
    curves = {}
    for lr in args.lr:
        optimizer = optax.chain(clip, optax.adam(lr))
        params = tracker.params
        opt_state = optimizer.init(params)
        curves[lr] = []
        for step in range(args.steps):
            (loss, metrics), grads = value_and_grad(params)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            curves[lr].append(float(loss))
            print(f"lr {lr:g} step {step:2d} loss {float(loss):.4f} "
                  f"body error {float(metrics.body_error_m):.4f} m", flush=True)
    if args.json:
        print(json.dumps({f"{lr:g}": losses for lr, losses in curves.items()}))


if __name__ == "__main__":
    main()
