"""Waypoints in physics: `python -m bench.actor [--json] [--targets N] [--seconds S]`.

The paper's waypoint task on the whole system (planner + tracker + simulation, as
`POST /generate` runs it): targets uniform in a 6 m x 6 m square around the start, the
instruction "a person walks forward", and success when the simulated pelvis comes within
0.5 m of the target (on the ground) before the time runs out. Also reports falls (resets)
and how long the motion took to generate. `--tracker DIR` runs another tracker checkpoint;
`--path-ease N`, `--seam-blend N`, `--start-ramp N`, `--smooth S`,
`--standing-candidates K` and `--continuation-candidates K` plan with other `ActorConfig`
settings. `--seed K` draws another
set of flags and sampling keys (episode k samples with seed K + k), for a second look at a
difference between trackers.
Prints a table; with --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from core.actor.actor import Actor, ActorConfig
from core.actor.offline import Rollout, waypoint_episodes
from core.eval.benchmark_tasks import WAYPOINT_TEXT, waypoint_targets
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.planner.planner import Planner
from core.sim.assist import AssistConfig
from core.skills.checkpoint import DEFAULT_DIR, load_tracker

INSTRUCTION = WAYPOINT_TEXT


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
    parser.add_argument("--path-ease", type=int, default=ActorConfig().path_ease_frames,
                        help="ActorConfig.path_ease_frames [frames]")
    parser.add_argument("--seam-blend", type=int, default=ActorConfig().seam_blend_frames,
                        help="ActorConfig.seam_blend_frames [frames]")
    parser.add_argument("--start-ramp", type=int, default=ActorConfig().start_ramp_frames,
                        help="ActorConfig.start_ramp_frames [frames]")
    parser.add_argument("--smooth", type=float, default=ActorConfig().plan_smoothing_frames,
                        help="ActorConfig.plan_smoothing_frames [frames]")
    parser.add_argument("--standing-candidates", type=int,
                        default=ActorConfig().standing_plan_candidates,
                        help="ActorConfig.standing_plan_candidates (core/actor/plan_choice.py)")
    parser.add_argument("--continuation-candidates", type=int,
                        default=ActorConfig().continuation_plan_candidates,
                        help="ActorConfig.continuation_plan_candidates")
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR,
                        help="tracker checkpoint directory (default: the committed one)")
    parser.add_argument("--planner", type=Path, default=PLANNER_DIR,
                        help="planner checkpoint directory (default: the committed one)")
    args = parser.parse_args()
    start = time.perf_counter()
    assist = AssistConfig(max_force=args.assist_force, max_torque=args.assist_torque)
    config = ActorConfig(assist=assist, path_ease_frames=args.path_ease,
                         seam_blend_frames=args.seam_blend, start_ramp_frames=args.start_ramp,
                         plan_smoothing_frames=args.smooth,
                         standing_plan_candidates=args.standing_candidates,
                         continuation_plan_candidates=args.continuation_candidates)
    actor = Actor(Planner.load(args.planner), load_tracker(args.tracker), config)
    actor.warm_up()
    targets = waypoint_targets(args.targets, np.random.default_rng(args.seed))
    reached, frames, falls, wall, sampled = [], [], 0, [], []
    falls_by_plan = {"standing": 0, "continuing": 0}
    for rollout in waypoint_episodes(actor, INSTRUCTION, args.seconds, targets, args.seed):
        hit = rollout.waypoints_reached[0]
        reached.append(hit is not None)
        if hit is not None:
            frames.append(hit)
        falls += sum(e["type"] == "fell" for e in rollout.events)
        wall.append(rollout.timings["total_s"])
        sampled += [plan["candidates"] for plan in rollout.plans]
        for kind in falls_in_plans(rollout):
            falls_by_plan[kind] += 1
    result = {
        "waypoint_success_sim": float(np.mean(reached)),
        "targets": args.targets,
        "seconds_allowed": args.seconds,
        "seed": args.seed,
        "median_seconds_to_reach": float(np.median(frames) / 30.0) if frames else None,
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
