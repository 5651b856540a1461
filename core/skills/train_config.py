"""The skill CVAE's training settings and the command line that sets them.

`TrainConfig` holds the optimisation settings (one comment per field); `argument_parser` and
`configs_from_args` map `python -m core.skills.train`'s options onto it, `SkillConfig` and
`SimConfig`; `configs_from_progress` reads back the settings a run saved, to resume it.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from core.cpu_cores import add_cpu_cores_option
from core.sim.simulator import SimConfig
from core.skills.model import SkillConfig

DESCRIPTION = "Train the skill CVAE by back-propagating through Brax (DiffMimic-style, no RL)."


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper values where it gives them)."""

    iterations: int = 2000  # optimiser steps (4-9 s each alone on 2 cores: docs/tracker.md)
    batch: int = 4  # rollout windows per step (paper: 300 on an A100; 2 CPU cores here)
    window: int = 24  # control steps per rollout window (0.8 s at 30 Hz)
    truncate_every: int = 8  # cut the gradient through the sim state this often [steps]
    learning_rate: float = 3e-4  # Adam (paper: 3e-4)
    # Iterations over which the learning rate ramps up from 0 (0 = none). A run continued
    # --init-from a checkpoint starts with fresh Adam moments, whose first steps move every
    # weight by about the full rate; on the walk specialist that undid the run it continued
    # (docs/tracker.md, session 16).
    warmup: int = 0
    # Cosine decay of the learning rate, after the warm-up, to this at the run's last
    # iteration (None = constant), over the run's own steps (a run --init-from a checkpoint
    # at iteration k takes iterations - k): a chain of runs at falling constant rates took
    # 16 h (docs/tracker.md, session 42).
    final_learning_rate: float | None = None
    grad_clip: float = 0.4  # global-norm clipping per window (public code: 0.4, per batch)
    replay_threshold_m: float = 0.2  # demo replay: reset when mean body error exceeds this
    # Up to this many control steps (uniform per window) of the policy's own tracking, with
    # no gradient, before each window: windows then start from the drifted states the
    # policy reaches on its own, not only from the reference (0 = off).
    lead_in: int = 0
    init_angle_noise: float = 0.02  # [rad] std of the initial joint-angle noise
    init_rate_noise: float = 0.1  # [rad/s] std of the initial joint-rate noise
    # Fraction of windows that start slowed: every velocity of the state a window starts
    # from (after the lead-in) scaled by a factor uniform in [0, 1). In the product each plan
    # after a reset starts the character at rest under a reference already walking; a
    # tracker that only ever started on the reference's own velocities falls about 1.3 s
    # into such a plan, and into the walk itself started at rest (docs/tracker.md,
    # session 17). 0 = off.
    slow_start_share: float = 0.0
    # Re-time the reference of each slowed window: its clock starts at the window's slowing
    # factor and speeds up to 1 by a smoothstep over this many control steps, as the actor's
    # `start_ramp_frames` re-times a plan from standing (core.actor.targets.ramp_clock), so a
    # window started at rest is asked to accelerate with its reference instead of being
    # left behind by it (and reset by demo replay before it could fall). 0 = the reference
    # as it is.
    slow_start_ramp: int = 0
    loop_seconds: float = 10.0  # looping clips are extended to this for sampling
    # Library clips the windows are drawn from; empty = every clip, mirrored included. One
    # clip makes a specialist, DiffMimic's setting (one policy per motion).
    clips: tuple[str, ...] = ()
    # Sampling weight of each of `clips`' windows, in their order (empty = all equal): a
    # clip weighted 2 gets twice the windows of one weighted 1, e.g. to keep the turns
    # that a run with pushes traded away (docs/tracker.md, session 26).
    clip_weights: tuple[float, ...] = ()
    # Hold each stance foot's ankle where it settles (core.data.foot_contact.pin_feet): the
    # captured stance feet slide, which a simulated foot cannot follow (docs/tracker.md).
    pin_feet: bool = False
    # Plans the planner made in the waypoint task (core/actor/collect_plans.py, .npz), added
    # to the windows: in the product the tracker follows plans, started from standing after
    # every reset, not the clips (docs/tracker.md, session 14). "" = none.
    plans: str = ""
    plan_share: float = 0.5  # fraction of windows drawn from the plans (when there are plans)
    # Fraction of windows in which the pelvis is pushed once by an impulse like a hit of
    # the evaluation's box (core.sim.perturbation.push, PushConfig), so that the gradient
    # sees the recovery from a hit; trackers trained without it fall in most of the
    # evaluation's runs with boxes thrown (docs/tracker.md). 0 = off.
    push_share: float = 0.0
    # The push comes at a control step uniform in [0, this) of its window, where a box
    # thrown at the window's start would arrive (it flies 9-11 steps).
    push_before: int = 24
    # Push a pushed window again every this many control steps after its first push, as
    # the evaluation throws a box every second (30 steps): a tracker trained on one push
    # per window plateaued at 44-46 of 70 runs with boxes falling (docs/tracker.md,
    # session 31). 0 = one push per window.
    push_every: int = 0
    # Where pushes land: "pelvis" (its origin, every run before session 32) or "box_hits"
    # (a link drawn as often as the evaluation's boxes hit it, core.sim.perturbation
    # BOX_HIT_LINKS: arms and legs more than the pelvis).
    push_at: str = "pelvis"
    # Start the pushes in the lead-in, on the same rhythm of one every `push_every` steps,
    # so that windows begin part-way through the recovery from a hit, as the evaluation's
    # runs go on after their first box; otherwise the lead-in follows the reference
    # unpushed and every window starts on track. Needs push_every > 0.
    push_lead_in: bool = False
    # Impulses this many times the evaluation's box hits (PushConfig's magnitudes): > 1
    # trains on harder hits than the ones the tracker is judged by.
    push_scale: float = 1.0
    # Share of the pushes from the front, against the body's heading (PushConfig's
    # from_front_share): the walk falls after boxes that hit it from the front, but a last
    # stage trained so fell more often, not less (docs/tracker.md, session 45).
    push_from_front: float = 0.0
    # For this many control steps after each push the tracking terms (all but the balance
    # term) count less, from 1 / (push_grace + 1) just after it back up to all of it, so
    # that the gradient lets a hit body step away from the reference and come back, where
    # the full terms hold it to the reference however it falls. 0 = none.
    push_grace: int = 0
    # Share of the pushed windows whose first push is timed 1..`push_after_strike` control
    # steps after a foot of the reference strikes the floor (references.after_foot_strikes),
    # where the walk is toppled by light hits (docs/tracker.md, session 46); the rest stay
    # uniform. Measured: closer tracking of the walking clips, the falls as before (session
    # 47). 0 = off.
    push_strike_share: float = 0.0
    push_after_strike: int = 4  # [control steps] the latest timed push after a strike
    pos_weight: float = 1.0  # body position term (public code: 1)
    rot_weight: float = 0.25  # body 6D rotation term (0.25)
    vel_weight: float = 0.08  # body linear velocity term (0.08)
    ang_weight: float = 0.02  # body angular velocity term (0.02)
    balance_weight: float = 0.0  # root and head height + root up-axis term (balance_error)
    # Body positions relative to the pelvis, each in its own heading frame (pose_error): the
    # pose without where the body is, so that lagging the reference is not undone by leaning
    # towards it (docs/tracker.md, session 9).
    pose_weight: float = 0.0
    checkpoint_every: int = 25  # save resumable state this often [iterations]
    warm_start_steps: int = 3000  # supervised PD feed-forward fit before physics (warm_start)
    seed: int = 0  # PRNG seed of the initial weights, the warm start and the windows



def argument_parser() -> argparse.ArgumentParser:
    """The command line of `core.skills.train`; each setting a card reproduces
    (core.skills.checkpoint's TRAIN_FLAGS, SKILL_FLAGS, SIM_FLAGS) is one of its options."""
    parser = argparse.ArgumentParser(description=DESCRIPTION)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/tracker"))
    parser.add_argument("--iterations", type=int, default=TrainConfig.iterations)
    parser.add_argument("--batch", type=int, default=TrainConfig.batch)
    parser.add_argument("--window", type=int, default=TrainConfig.window)
    parser.add_argument("--truncate-every", type=int, default=TrainConfig.truncate_every)
    parser.add_argument("--learning-rate", type=float, default=TrainConfig.learning_rate)
    parser.add_argument("--final-learning-rate", type=float,
                        default=TrainConfig.final_learning_rate,
                        help="cosine-decay the learning rate to this by the last iteration "
                             "(a run from scratch; default: constant)")
    parser.add_argument("--warmup", type=int, default=TrainConfig.warmup,
                        help="iterations of linear learning-rate warm-up (for --init-from)")
    parser.add_argument("--balance-weight", type=float, default=TrainConfig.balance_weight)
    parser.add_argument("--pos-weight", type=float, default=TrainConfig.pos_weight,
                        help="weight of the world-frame body position term")
    parser.add_argument("--pose-weight", type=float, default=TrainConfig.pose_weight,
                        help="weight of the pelvis-relative, heading-frame position term")
    parser.add_argument("--replay-threshold", type=float,
                        default=TrainConfig.replay_threshold_m,
                        help="demo replay resets a window past this mean body error [m]")
    parser.add_argument("--lead-in", type=int, default=TrainConfig.lead_in,
                        help="up to this many steps of the policy's own tracking (no "
                             "gradient) before each window")
    parser.add_argument("--slow-start-share", type=float, default=TrainConfig.slow_start_share,
                        help="fraction of windows started with their velocities scaled by a "
                             "factor uniform in [0, 1)")
    parser.add_argument("--slow-start-ramp", type=int, default=TrainConfig.slow_start_ramp,
                        help="re-time a slowed window's reference to start at its factor and "
                             "reach full speed over this many steps (0: as it is)")
    parser.add_argument("--clips", nargs="+", default=[],
                        help="train on these library clips only (default: all of them)")
    parser.add_argument("--clip-weights", type=float, nargs="+", default=[],
                        help="sampling weight of each of --clips' windows, in their order "
                             "(default: all equal)")
    parser.add_argument("--pin-feet", action="store_true",
                        help="train on the clips with their stance feet pinned "
                             "(core.data.foot_contact)")
    parser.add_argument("--plans", default=TrainConfig.plans,
                        help="also draw windows from these planner plans (an .npz of "
                             "core.actor.collect_plans)")
    parser.add_argument("--plan-share", type=float, default=TrainConfig.plan_share,
                        help="fraction of the windows drawn from --plans")
    parser.add_argument("--push-share", type=float, default=TrainConfig.push_share,
                        help="fraction of windows in which the pelvis is pushed once by an "
                             "impulse like a hit of the evaluation's box")
    parser.add_argument("--push-every", type=int, default=TrainConfig.push_every,
                        help="push a pushed window again every N control steps (0: once)")
    parser.add_argument("--push-at", choices=("pelvis", "box_hits"), default=TrainConfig.push_at,
                        help="where pushes land: the pelvis, or links as often as boxes hit them")
    parser.add_argument("--push-lead-in", action="store_true",
                        help="push in the lead-in too, on the --push-every rhythm, so that "
                             "windows start part-way through a recovery")
    parser.add_argument("--push-scale", type=float, default=TrainConfig.push_scale,
                        help="impulses this many times the evaluation's box hits")
    parser.add_argument("--push-from-front", type=float, default=TrainConfig.push_from_front,
                        help="share of the pushes from the front, against the body's heading")
    parser.add_argument("--push-grace", type=int, default=TrainConfig.push_grace,
                        help="control steps after each push over which the tracking terms "
                             "ramp back up from 1 / (N + 1) (0: none)")
    parser.add_argument("--push-strike-share", type=float,
                        default=TrainConfig.push_strike_share,
                        help="share of the pushed windows whose first push comes 1..N control "
                             "steps after a foot of the reference strikes the floor")
    parser.add_argument("--push-after-strike", type=int, default=TrainConfig.push_after_strike,
                        help="N of --push-strike-share [control steps]")
    parser.add_argument("--seed", type=int, default=TrainConfig.seed,
                        help="PRNG seed of the initial weights, the warm start and the windows "
                             "(another seed reruns a recipe to see how much runs differ)")
    parser.add_argument("--substeps", type=int, default=SimConfig.substeps)
    parser.add_argument("--solver-iterations", type=int, default=SimConfig.solver_iterations,
                        help="contact-solver iterations per physics step (cost of gradients)")
    parser.add_argument("--limit-total-torque", action="store_true",
                        help="clip the whole PD torque to the limit (DeepMimic), not only the "
                             "stiffness term (SimConfig.limit_total_torque)")
    parser.add_argument("--hidden", type=int, nargs="+", default=list(SkillConfig.hidden))
    parser.add_argument("--action-scale", type=float, default=SkillConfig.action_scale,
                        help="[rad] largest PD target offset from the current joint angles")
    parser.add_argument("--balance-feedback", action="store_true",
                        help="add core/skills/balance.py's hip feedback to the PD targets")
    parser.add_argument("--feedback-on-current", action="store_true",
                        help="the balance feedback compares with the reference of the present "
                             "frame t instead of the target frame t + 1")
    parser.add_argument("--residual-on-feedforward", action="store_true",
                        help="decoder offsets on the target's PD feed-forward instead of on "
                             "the current angles (no warm start then: a zero decoder is it)")
    parser.add_argument("--target-reach", type=float, default=SkillConfig.target_reach_m,
                        help="[m] govern the target to within this of the body, horizontally "
                             "(core/skills/governor.py; default: off)")
    parser.add_argument("--init-from", type=Path, default=None,
                        help="start a new run from this exported checkpoint (e.g. to continue "
                             "the committed one)")
    parser.add_argument("--export", type=Path, default=None,
                        help="after training, write the checkpoint directory here")
    add_cpu_cores_option(parser)
    return parser


def configs_from_args(args: argparse.Namespace) -> tuple[TrainConfig, SkillConfig, SimConfig]:
    """The settings `argument_parser`'s parsed options ask for."""
    config = replace(TrainConfig(), iterations=args.iterations, batch=args.batch,
                     window=args.window, truncate_every=args.truncate_every,
                     learning_rate=args.learning_rate, warmup=args.warmup,
                     final_learning_rate=args.final_learning_rate,
                     balance_weight=args.balance_weight,
                     pos_weight=args.pos_weight, pose_weight=args.pose_weight,
                     replay_threshold_m=args.replay_threshold, lead_in=args.lead_in,
                     slow_start_share=args.slow_start_share,
                     slow_start_ramp=args.slow_start_ramp,
                     clips=tuple(args.clips), clip_weights=tuple(args.clip_weights),
                     pin_feet=args.pin_feet, plans=args.plans,
                     plan_share=args.plan_share, push_share=args.push_share,
                     push_every=args.push_every, push_at=args.push_at,
                     push_lead_in=args.push_lead_in, push_scale=args.push_scale,
                     push_from_front=args.push_from_front, push_grace=args.push_grace,
                     push_strike_share=args.push_strike_share,
                     push_after_strike=args.push_after_strike, seed=args.seed)
    skill = replace(SkillConfig(), hidden=tuple(args.hidden), action_scale=args.action_scale,
                    balance_feedback=args.balance_feedback,
                    feedback_on_current=args.feedback_on_current,
                    residual_on_feedforward=args.residual_on_feedforward,
                    target_reach_m=args.target_reach)
    sim_config = replace(SimConfig(), substeps=args.substeps,
                         solver_iterations=args.solver_iterations,
                         limit_total_torque=args.limit_total_torque)
    return config, skill, sim_config


def configs_from_progress(progress: dict[str, Any], iterations: int
                          ) -> tuple[TrainConfig, SkillConfig, SimConfig]:
    """The settings a run saved in its progress.json, to resume it to `iterations`: a
    run's own settings win over the command line's."""
    # Runs saved before the balance term and the lead-in existed trained without them.
    saved_train = {"balance_weight": 0.0, "lead_in": 0, **progress["train"]}
    saved_train["clips"] = tuple(saved_train.get("clips", ()))
    saved_train["clip_weights"] = tuple(saved_train.get("clip_weights", ()))
    skill = SkillConfig(**{**progress["skill"], "hidden": tuple(progress["skill"]["hidden"])})
    return (replace(TrainConfig(**saved_train), iterations=iterations), skill,
            SimConfig(**progress["sim"]))
