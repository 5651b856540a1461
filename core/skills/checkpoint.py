"""A tracker checkpoint: params.safetensors + config.json + card.md.

`export_checkpoint(run_dir, out_dir)` turns a training run into that directory (plus the
training-curve PNG in docs/); `load_tracker(out_dir)` rebuilds model, params, input
normaliser and simulation settings from the files alone.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from core.checkpoint import load_json, load_tensors, save_json, save_tensors
from core.sim.simulator import SimConfig
from core.skills.average import average_command
from core.skills.governor import governor_command
from core.skills.model import SkillConfig, SkillCVAE
from core.skills.tracker import Normalizer
from core.skills.train_config import TrainConfig

# The server's tracker and every bench's default: the locomotion tracker trained with every
# window pushed every second where the boxes land, then at a lower learning rate, then with
# the world body positions weighted up (1, 2, 4, then 8, the walks' windows drawn twice as
# often), then averaged with four short continuations of itself (core/skills/average.py):
# the lowest errors on the walking clips, as few falls under thrown boxes as any
# (docs/tracker.md, sessions 30-40), and since session 41 with the target governed to within
# 5 cm of the body (core/skills/governor.py): a third fewer falls under thrown boxes on the
# walking clips; since session 50 continued 800 iterations with windows of the planner's
# "a person stands still" and the standing pose held (`make train-locomotion-standing`):
# the governed tracker fell within 1.3 s of keeping still, this one stands (three times the
# falls under a box thrown every second on the walking clips, docs/tracker.md session 50).
# checkpoints/tracker is the all-clip recipe of `make
# train-all-clip-tracker` (session 9); `make train-tracker` (within the 3 h) makes
# checkpoints/locomotion_3h, its governed copy and locomotion_3h_lowered.
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "checkpoints" / "locomotion_standing"
CURVE_PNG = Path(__file__).resolve().parents[2] / "docs" / "images" / "tracker_training.png"


class LoadedTracker(NamedTuple):
    model: SkillCVAE
    params: Any
    norm: Normalizer
    sim_config: SimConfig
    skill_config: SkillConfig
    info: dict[str, Any]  # config.json as written


def load_tracker(directory: Path = DEFAULT_DIR) -> LoadedTracker:
    """The tracker in `directory` (default: the server's)."""
    if not (directory / "params.safetensors").exists():
        raise FileNotFoundError(f"no tracker checkpoint in {directory}: train one (README, "
                                "'Retraining every checkpoint')")
    info = load_json(directory / "config.json")
    tensors = load_tensors(directory / "params.safetensors")
    skill = SkillConfig(**{**info["skill"], "hidden": tuple(info["skill"]["hidden"])})
    norm = Normalizer(**{k: jnp.asarray(v) for k, v in tensors["normalizer"].items()})
    params = {"params": _to_jax(tensors["params"]["params"])}
    return LoadedTracker(SkillCVAE(skill), params, norm, SimConfig(**info["sim"]), skill, info)


def _to_jax(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _to_jax(v) for k, v in tree.items()}
    return jnp.asarray(tree)


def read_log(run_dir: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]


def plot_curve(log: list[dict[str, float]], path: Path) -> None:
    """Loss and mean body error against iteration, smoothed, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = np.array([r["iteration"] for r in log])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, label in zip(axes, ("loss", "body_error_m", "replay_rate"),
                              ("loss", "mean body error [m]", "demo-replay rate"), strict=True):
        y = np.array([r[key] for r in log])
        width = max(1, len(y) // 50)
        smooth = np.convolve(y, np.ones(width) / width, mode="valid")
        ax.plot(it, y, alpha=0.25, color="tab:blue")
        ax.plot(it[width - 1:], smooth, color="tab:blue")
        ax.set_xlabel("iteration")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# Training settings that `core.skills.train` takes as flags, by their TrainConfig names.
TRAIN_FLAGS = {"batch": "--batch", "window": "--window", "truncate_every": "--truncate-every",
               "learning_rate": "--learning-rate", "warmup": "--warmup",
               "final_learning_rate": "--final-learning-rate",
               "balance_weight": "--balance-weight",
               "pos_weight": "--pos-weight", "pose_weight": "--pose-weight",
               "replay_threshold_m": "--replay-threshold", "lead_in": "--lead-in",
               "slow_start_share": "--slow-start-share",
               "slow_start_ramp": "--slow-start-ramp",
               "pin_feet": "--pin-feet", "plans": "--plans", "plan_share": "--plan-share",
               "push_share": "--push-share", "push_every": "--push-every",
               "push_at": "--push-at", "push_lead_in": "--push-lead-in",
               "push_scale": "--push-scale", "push_from_front": "--push-from-front",
               "push_grace": "--push-grace", "push_strike_share": "--push-strike-share",
               "push_after_strike": "--push-after-strike", "seed": "--seed"}
SKILL_FLAGS = {"action_scale": "--action-scale", "balance_feedback": "--balance-feedback",
               "feedback_on_current": "--feedback-on-current",
               "residual_on_feedforward": "--residual-on-feedforward",
               "target_reach_m": "--target-reach"}
SIM_FLAGS = {"substeps": "--substeps", "solver_iterations": "--solver-iterations",
             "limit_total_torque": "--limit-total-torque"}


def command_flags(progress: dict) -> str:
    """The flags that reproduce a run's settings where they differ from the defaults, and the
    checkpoint it was started from (" --init-from DIR"), for the card's command line."""
    def flag_text(flag: str, value: float | bool | str) -> str:
        if isinstance(value, bool):
            return f" {flag}"
        return f" {flag} {value}" if isinstance(value, str) else f" {flag} {value:g}"

    flags = [flag_text(flag, progress[group][name])
             for group, table, defaults in (("train", TRAIN_FLAGS, TrainConfig()),
                                            ("skill", SKILL_FLAGS, SkillConfig()),
                                            ("sim", SIM_FLAGS, SimConfig()))
             for name, flag in table.items()
             if name in progress[group] and progress[group][name] != getattr(defaults, name)]
    if progress["train"].get("clips"):
        flags.append(" --clips " + " ".join(progress["train"]["clips"]))
    if progress["train"].get("clip_weights"):
        flags.append(" --clip-weights " + " ".join(f"{w:g}" for w in
                                                   progress["train"]["clip_weights"]))
    if progress.get("init_from"):
        flags.append(f" --init-from {progress['init_from']}")
    return "".join(flags)


def export_checkpoint(run_dir: Path, out_dir: Path = DEFAULT_DIR,
                      curve_png: Path | None = None) -> None:
    """Write params.safetensors, config.json and card.md for the run's latest state, and the
    training curve: into docs/ for the server's checkpoint, beside any other export (so that
    exporting an experiment leaves the server tracker's curve alone)."""
    if curve_png is None:
        servers = out_dir.resolve() == DEFAULT_DIR.resolve()
        curve_png = CURVE_PNG if servers else out_dir / "training.png"
    from flax import serialization

    progress = load_json(run_dir / "progress.json")
    state = serialization.msgpack_restore((run_dir / "state.msgpack").read_bytes())
    normalizer = {k: np.asarray(v, np.float32)
                  for k, v in load_json(run_dir / "normalizer.json").items()}
    save_tensors(out_dir / "params.safetensors",
                 {"params": state["params"], "normalizer": normalizer},
                 metadata={"iteration": str(progress["iteration"])})
    # Logs resumed before session 38 (when resuming began to drop them, drop_log_after) hold
    # iterations a run killed between checkpoints redid: the last record of each is the one
    # the saved state continues.
    latest = {r["iteration"]: r for r in read_log(run_dir)}
    log = [latest[i] for i in sorted(latest) if i <= progress["iteration"]]
    tail = log[-50:]
    final = {k: float(np.mean([r[k] for r in tail]))
             for k in ("loss", "pos", "rot", "vel", "ang", "kl", "balance", "pose",
                       "body_error_m", "replay_rate") if all(k in r for r in tail)}
    # A run continued from an exported checkpoint carries the wall time spent before it.
    wall = (float(sum(r["seconds"] for r in log)) + progress.get("earlier_wall_seconds", 0.0)
            + (progress.get("warm_start_seconds") or 0.0))
    info = {**progress, "wall_seconds": wall, "final_metrics_last_50": final}
    save_json(out_dir / "config.json", info)
    plot_curve(log, curve_png)
    card = [
        "# Skill tracker checkpoint",
        "",
        "Skill CVAE (core/skills/model.py) trained through Brax by core/skills/train.py.",
        "",
        f"- Command: `.venv/bin/python -m core.skills.train --iterations "
        f"{progress['iteration']} --run-dir {run_dir}{command_flags(progress)} "
        f"--export {out_dir}`",
        f"- Iterations: {progress['iteration']}; optimiser time {wall / 3600:.2f} h on the "
        "2-core development CPU (sum of per-iteration wall times, plus the warm start)",
        _start_line(progress),
        _data_line(progress),
        f"- Simulation: {progress['sim']['pipeline']}, {progress['sim']['substeps']} substeps "
        f"per {progress['sim']['control_hz']:g} Hz control step, "
        f"{progress['sim'].get('solver_iterations', SimConfig.solver_iterations)} "
        "contact-solver iterations, torque limit on "
        + ("the whole PD torque" if progress["sim"].get("limit_total_torque")
           else "the stiffness term only"),
        _network_line(progress["skill"]),
        "- Training metrics, mean of the last 50 iterations: "
        + ", ".join(f"{k} {v:.4f}" for k, v in final.items()),
        "- Evaluation: see docs/tracker.md (`.venv/bin/python -m bench.tracker`).",
        "",
        f"![training curve]({os.path.relpath(curve_png.resolve(), out_dir.resolve())})",
    ]
    (out_dir / "card.md").write_text("\n".join(card) + "\n")


def _start_line(progress: dict) -> str:
    """The card's line on what the physics training started from."""
    if progress.get("init_from"):
        # The command that made the starting checkpoint, so that the card names every stage.
        base = Path(progress["init_from"]) / "config.json"
        made = ""
        if base.exists():
            made = _made_by(load_json(base), progress["init_from"])
        return f"- Started from the checkpoint {progress['init_from']}{made}"
    if progress["skill"].get("residual_on_feedforward"):
        return ("- No warm start: with offsets on the PD feed-forward, the fresh network is "
                "the hand-written controller")
    return (f"- Warm start (core/skills/warm_start.py): "
            f"{progress['train'].get('warm_start_steps', 0)} supervised steps, final RMS "
            f"offset error {progress.get('warm_start_error_rad')} rad")


def _made_by(info: dict, directory: str) -> str:
    """", itself made by ..." for the checkpoint in `directory` whose config.json is `info`:
    a training run, a governed copy (core/skills/governor.py) or a mean (core/skills/
    average.py), each of which writes its own record."""
    if "governed_from" in info:
        command = governor_command(info["skill"]["target_reach_m"], directory,
                                   info["governed_from"])
        return f", itself made by `{command}`"
    if "averaged_from" in info:
        sources = [entry["checkpoint"] for entry in info["averaged_from"]]
        return f", itself made by `{average_command(directory, sources)}`"
    return (f", itself made by `.venv/bin/python -m core.skills.train --iterations "
            f"{info['iteration']}{command_flags(info)} --export {directory}`")


def _data_line(progress: dict) -> str:
    """The card's line on the motion the windows were drawn from."""
    train = progress["train"]
    parts = [f"clips {', '.join(train['clips'])}" if train.get("clips")
             else "all 40 clips, mirrored included",
             f"loops extended to {train['loop_seconds']:g} s"]
    if train.get("clip_weights"):
        parts.append("windows drawn by clip in the ratio "
                     + ":".join(f"{w:g}" for w in train["clip_weights"]))
    if train.get("pin_feet"):
        parts.append("stance feet pinned by core/data/foot_contact.py")
    if train.get("plans"):
        about = progress.get("plans") or {}
        # Plans sampled from standing (collect_plans --from-standing) had no flags to reach.
        reached = ("" if "flags_reached" not in about else
                   f"; that tracker reached {about['flags_reached']} of "
                   f"{about.get('episodes', '?')} flags")
        parts.append(f"{train['plan_share']:.0%} of the windows from {about.get('plans', '?')} "
                     f"planner plans in {train['plans']} (made by `{about.get('command', '?')}`"
                     f"{reached})")
    if train.get("push_share"):
        every = train.get("push_every", 0)
        where = ("a link drawn as often as the boxes hit it"
                 if train.get("push_at") == "box_hits" else "the pelvis")
        pushes = (f"pushes of {where} every {every} control steps" if every
                  else f"one push of {where}")
        scale = train.get("push_scale", 1.0)
        scaled = f" scaled by {scale:g}" if scale != 1.0 else ""
        front = train.get("push_from_front", 0.0)
        fronted = f", {front:.0%} of them from the front" if front else ""
        from_lead_in = ", from the lead-in on," if train.get("push_lead_in") else ""
        strike = train.get("push_strike_share", 0.0)
        timed = (f", {strike:.0%} of the first ones 1-{train.get('push_after_strike', 4)} "
                 "control steps after a foot of the reference strikes" if strike else "")
        grace = train.get("push_grace", 0)
        graced = (f", the tracking terms ramped back up over {grace} control steps after each"
                  if grace else "")
        parts.append(f"{train['push_share']:.0%} of the windows with {pushes}{from_lead_in} "
                     f"like a hit of the evaluation's box{scaled}{fronted}{timed} "
                     f"(core.sim.perturbation.push){graced}")
    return f"- Data: motion library hash {progress['library_hash']} ({'; '.join(parts)})"


def _network_line(skill: dict) -> str:
    """The card's line on the network and what its offsets are added to."""
    base = ("the target's PD feed-forward" if skill.get("residual_on_feedforward")
            else "the current joint angles")
    instant = "t" if skill.get("feedback_on_current") else "t + 1, the target"
    return (f"- Network: hidden {skill['hidden']}, latent {skill['latent']}, KL weight "
            f"{skill['kl_weight']}, PD target offsets up to {skill['action_scale']:g} rad on "
            f"{base}" + (", plus the hip and ankle balance feedback of core/skills/balance.py"
                         f" (against the reference of frame {instant})"
                         if skill.get("balance_feedback") else "")
            + (f"; the target governed to within {skill['target_reach_m']:g} m of the body "
               "(core/skills/governor.py)" if skill.get("target_reach_m") is not None else ""))
