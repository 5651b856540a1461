"""Waypoints in physics: `python -m bench.actor [--json] [--targets N] [--seconds S]`.

The paper's waypoint task on the whole system (planner + tracker + simulation, as
`POST /generate` runs it): targets uniform in a 6 m x 6 m square around the start, the
instruction "a person walks forward", and success when the simulated pelvis comes within
0.5 m of the target (on the ground) before the time runs out. Also reports falls (resets)
and how long the motion took to generate. `--tracker DIR` runs another tracker checkpoint;
`--path-ease N`, `--seam-blend N`, `--start-ramp N`, `--smooth S`,
`--standing-candidates K`, `--continuation-candidates K`, `--execute-frames N`,
`--drift-replan M` and `--waypoint-speed V` plan with other `ActorConfig` settings.
`--seed K` draws another set of flags and sampling keys (episode k samples with seed K + k),
for a second look at a difference between trackers.
Prints a table; with --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from core.actor.actor import Actor, ActorConfig
from core.actor.offline import Rollout, waypoint_episodes
from core.eval.benchmark_tasks import WAYPOINT_TEXT, waypoint_targets
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.planner.planner import Planner
from core.sim.assist import AssistConfig
from core.skills.checkpoint import DEFAULT_DIR, load_tracker

INSTRUCTION = WAYPOINT_TEXT


# Flags that set ActorConfig fields: flag -> (field, what it is). The default is the field's.
ACTOR_FLAGS = {
    "--path-ease": ("path_ease_frames", "[frames]"),
    "--seam-blend": ("seam_blend_frames", "[frames]"),
    "--start-ramp": ("start_ramp_frames", "[frames]"),
    "--smooth": ("plan_smoothing_frames", "[frames]"),
    "--standing-candidates": ("standing_plan_candidates", "(core/actor/plan_choice.py)"),
    "--continuation-candidates": ("continuation_plan_candidates", ""),
    "--execute-frames": ("execute_frames", "[frames]: of a plan, before the next"),
    "--drift-replan": ("drift_replan_m", "[m] (0: off)"),
    "--waypoint-speed": ("waypoint_speed_m_s", "[m/s]: the pace of plans to a flag"),
}


def add_actor_flags(parser: argparse.ArgumentParser,
                    flags: tuple[str, ...] = tuple(ACTOR_FLAGS)) -> None:
    """Add `flags` (keys of ACTOR_FLAGS) to parser, each stored under its field's name."""
    defaults = ActorConfig()
    for flag in flags:
        name, what = ACTOR_FLAGS[flag]
        value = getattr(defaults, name)
        parser.add_argument(flag, dest=name, type=type(value), default=value,
                            help=f"ActorConfig.{name} {what}".rstrip())


def actor_flag_values(args: argparse.Namespace, flags: tuple[str, ...] = tuple(ACTOR_FLAGS)
                      ) -> dict[str, Any]:
    """{ActorConfig field: value} of the parsed `flags` (added by `add_actor_flags`)."""
    return {ACTOR_FLAGS[flag][0]: getattr(args, ACTOR_FLAGS[flag][0]) for flag in flags}


def actor_config(args: argparse.Namespace, flags: tuple[str, ...] = tuple(ACTOR_FLAGS),
                 **fields: Any) -> ActorConfig:
    """The ActorConfig the parsed `flags` (added by `add_actor_flags`) and `fields` give."""
    return ActorConfig(**actor_flag_values(args, flags), **fields)


def falls_in_plans(rollout: Rollout) -> list[str]:
    """For each fall of an episode, the kind of plan being tracked when it came: "standing"
    (a plan from standing, history of one frame) or "continuing" (a plan continuing a
    simulated history). A plan is recorded when it takes over, so the plan of a fall is the
    last one recorded before it (a plan requested before a fall and due after it is
    dropped by the reset, never recorded)."""
    kinds = []
    for event in rollout.events:
        if event["type"] == "fell":
            before = [p for p in rollout.plans if p["start_frame"] < event["frame"]]
            standing = not before or before[-1]["history_frames"] == 1
            kinds.append("standing" if standing else "continuing")
    return kinds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--targets", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0,
                        help="draws the targets and the sampling keys (0: the reported set)")
    parser.add_argument("--seconds", type=float, default=10.0, help="time allowed per target")
    parser.add_argument("--assist-force", type=float, default=0.0,
                        help="root assist force cap [N] (default 0: off; core/sim/assist.py)")
    parser.add_argument("--assist-torque", type=float, default=0.0,
                        help="root assist torque cap [N m] (default 0)")
    add_actor_flags(parser)
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR,
                        help="tracker checkpoint directory (default: the server's)")
    parser.add_argument("--planner", type=Path, default=PLANNER_DIR,
                        help="planner checkpoint directory (default: the committed one)")
    args = parser.parse_args()
    start = time.perf_counter()
    assist = AssistConfig(max_force=args.assist_force, max_torque=args.assist_torque)
    config = actor_config(args, assist=assist)
    actor = Actor(Planner.load(args.planner), load_tracker(args.tracker), config)
    actor.warm_up()
    targets = waypoint_targets(args.targets, np.random.default_rng(args.seed))
    reached, frames, falls, wall, sampled, drift_replans = [], [], 0, [], [], 0
    falls_by_plan = {"standing": 0, "continuing": 0}
    for rollout in waypoint_episodes(actor, INSTRUCTION, args.seconds, targets, args.seed):
        hit = rollout.waypoints_reached[0]
        reached.append(hit is not None)
        if hit is not None:
            frames.append(hit)
        falls += sum(e["type"] == "fell" for e in rollout.events)
        wall.append(rollout.timings["total_s"])
        sampled += [plan["candidates"] for plan in rollout.plans]
        drift_replans += sum(e["type"] == "planning" and e.get("reason") == "drift"
                             for e in rollout.events)
        for kind in falls_in_plans(rollout):
            falls_by_plan[kind] += 1
    result = {
        "waypoint_success_sim": float(np.mean(reached)),
        "targets": args.targets,
        "seconds_allowed": args.seconds,
        "seed": args.seed,
        "median_seconds_to_reach": float(np.median(frames) / 30.0) if frames else None,
        "reached": reached,  # per flag, in the order drawn (paired comparisons of settings)
        "falls": int(falls),
        # which plan each fall came in: one from standing, or one continuing a history
        "falls_in_standing_plans": falls_by_plan["standing"],
        "falls_in_continuing_plans": falls_by_plan["continuing"],
        "generate_seconds_per_episode_median": float(np.median(wall)),
        "ddim_steps": actor.config.ddim_steps,
        "assist": {"max_force": assist.max_force, "max_torque": assist.max_torque},
        "path_ease_frames": config.path_ease_frames,
        "seam_blend_frames": config.seam_blend_frames,
        "start_ramp_frames": config.start_ramp_frames,
        "plan_smoothing_frames": config.plan_smoothing_frames,
        "standing_plan_candidates": config.standing_plan_candidates,
        "continuation_plan_candidates": config.continuation_plan_candidates,
        "execute_frames": config.execute_frames,
        "drift_replan_m": config.drift_replan_m,
        "waypoint_speed_m_s": config.waypoint_speed_m_s,
        "drift_replans": drift_replans,
        "plans": len(sampled),
        "plans_sampled_per_plan_mean": float(np.mean(sampled)),
        "tracker": str(args.tracker),
        "planner": str(args.planner),
        "bench_seconds": time.perf_counter() - start,
    }
    print(f"{INSTRUCTION!r}, {args.targets} targets in a 6 m square, {args.seconds:g} s each: "
          f"reached {result['waypoint_success_sim']:.3f}, falls {falls}, generation "
          f"{result['generate_seconds_per_episode_median']:.1f} s per episode (median)")
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
