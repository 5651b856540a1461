"""Trackers on the planner's first plans from standing: `python -m bench.tracker_plans`

    .venv/bin/python -m bench.tracker_plans [--plans 50] [--seed 0] [--tracker DIR ...]
        [--seam-blend N ...] [--path-ease N ...] [--start-ramp N ...] [--smooth S ...]
        [--pin-feet]
        [--start-speed 0 ...] [--start-frame K] [--no-waypoint] [--json]

In the waypoint task (`bench.actor`) every episode and every reset starts the character
standing, and the planner's plan starts a gait from there. The task's falls come about every
1.7 s whatever the tracker, and one run of 50 flags cannot rank trackers (docs/tracker.md,
session 14: the binomial standard deviation is about 3 flags). This bench isolates that
moment without replanning: for each of N flags (drawn as `bench.actor` draws them, from
`--seed`) the planner plans once from the standing pose at the origin, exactly the first
plan of `bench.actor`'s episode with that flag and seed (`Session`'s sampling, tested), and
each tracker follows every plan from the standing state to its end. The planner never sees
the tracker here, so every tracker is judged on the same references.

Per tracker: mean time up (the first fall against the plan, `core.sim.falls`, or the plan's
length), plans followed to the end without a fall, plans up for their first 2 s (what a
session executes of a plan before the next one takes over, `ActorConfig.execute_frames`),
the mean body-position error over those first 2 s (frames before a fall), and flags reached
(the pelvis within 0.5 m of it on the ground before any fall). Per plan set, how fast the
plans' planted ankles slide (the captured clips slide theirs, docs/tracker.md session 12);
`--pin-feet` adds each set with its stance feet pinned (`core.data.foot_contact.pin_feet_many`).
`--start-speed F ...` starts the character with F times the plan's own velocity at its frame
0 instead of at rest (0, the product's reset), one row per factor; `--start-frame K` cuts
each plan's first K frames, so the character starts in the plan's pose at frame K (with
`--start-speed 1`: its pose and velocity there, the plan's own state, as the clips are
started in `bench.tracker`). Flags are then judged from there. `--no-waypoint` plans each
from the instruction alone (`ActorConfig.plan_frames`, no flag inpainted; flags reached
are then not counted).
Prints a table; with --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from core.actor.actor import Actor, ActorConfig
from core.actor.plan_choice import candidate_key
from core.actor.session import first_plan_key, sample_plan
from core.actor.targets import plan_targets
from core.data.foot_contact import pin_feet_many, planted_sliding
from core.data.library import load_library
from core.data.motion import Motion
from core.eval.benchmark_tasks import WAYPOINT_TEXT, waypoint_targets
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.planner.planner import Planner
from core.sim.simulator import humanoid_q
from core.skills.checkpoint import DEFAULT_DIR, LoadedTracker, load_tracker
from core.skills.evaluate import frames_up, make_rollout, time_up, tracking_summary


def standing_plans(actor: Actor, flags: np.ndarray, seed: int, instruction: str = WAYPOINT_TEXT,
                   progress: bool = True, waypoints: bool = True, candidate: int = 0
                   ) -> list[np.ndarray]:
    """For each flag of flags (N, 2) [m], the plan q (T_k, 35) world [m, rad] that
    `generate(actor, instruction, ..., [flag], seed=seed + k)` starts with: from standing at
    the origin (its frame 0, the one-frame history), towards the flag (without
    `waypoints`: the plan sampled with the same key and no flag). `candidate` j > 0: the
    j-th other plan a session choosing among standing plans samples there
    (`core.actor.plan_choice`)."""
    history = np.asarray(humanoid_q(actor.standing()))[None]
    return [sample_plan(actor, instruction, history, flag if waypoints else None,
                        candidate_key(first_plan_key(seed + k), candidate))[0]
            for k, flag in enumerate(tqdm(flags, desc="plans", disable=not progress))]


def hold_last(q: np.ndarray, frames: int) -> np.ndarray:
    """The plan q (T, 35) lengthened to `frames` by holding its last frame."""
    return np.concatenate([q, np.repeat(q[-1:], frames - len(q), axis=0)])


def track_plans(tracker: LoadedTracker, plans: list[np.ndarray], flags: np.ndarray,
                execute_frames: int = ActorConfig.execute_frames,
                reach_m: float = ActorConfig.waypoint_reach_m, progress: bool = True,
                start_speed: float = 0.0, rollout: Callable | None = None,
                padded_frames: int | None = None) -> list[dict[str, float | bool | None]]:
    """Each plan followed by the tracker from its frame 0, at rest or with `start_speed`
    times the plan's velocity there (one compiled rollout: the plans are padded by holding
    their last frame to `padded_frames`, by default the longest). Pass the same
    `make_rollout(tracker, None)` and `padded_frames` for several plan sets to compile it
    once. Per plan: `time_up_s`
    [s], `fell`, `up_at_execute` (up for min(execute_frames, plan) frames),
    `execute_error_m` (mean body error [m] over the frames before both execute_frames and
    any fall), `reached` (pelvis within reach_m [m] of the flag before any fall)."""
    rollout = rollout or make_rollout(tracker, None)
    key = jax.random.PRNGKey(0)  # unused without perturbation
    plan_longest = max(len(q) for q in plans)
    longest = padded_frames or plan_longest
    if longest < plan_longest:
        raise ValueError(f"padded_frames {longest} is shorter than the longest plan")
    rows = []
    for q, flag in zip(tqdm(plans, desc="tracking", disable=not progress), flags, strict=True):
        padded = hold_last(q, longest)
        ref = plan_targets(padded)
        qd0 = start_speed * Motion("plan", np.asarray(q[:2], np.float64)).qd[0]
        pos = np.asarray(rollout(jnp.asarray(padded[0], jnp.float32),
                                 jnp.asarray(qd0, jnp.float32), ref, key))[: len(q) - 1]
        ref_pos = np.asarray(ref.links.pos[1: len(q)])
        summary = tracking_summary(pos, ref_pos)
        up_frames = frames_up(summary, len(pos))
        execute = min(execute_frames, len(pos))
        shown = max(min(execute, up_frames), 1)
        error = np.linalg.norm(pos[:shown] - ref_pos[:shown], axis=-1).mean()
        pelvis_gap = np.linalg.norm(pos[:up_frames, 0, :2] - flag, axis=-1)
        rows.append({"time_up_s": time_up({**summary, "seconds": len(pos) / 30.0}),
                     "fell": summary["fell"],
                     "up_at_execute": up_frames >= execute, "execute_error_m": float(error),
                     "reached": bool(up_frames > 0 and pelvis_gap.min() <= reach_m),
                     "plan_s": (len(q) - 1) / 30.0})
    return rows


def summarise(rows: list[dict[str, float | bool | None]]) -> dict[str, float | int]:
    """Means and counts over `track_plans` rows."""
    return {"mean_time_up_s": float(np.mean([r["time_up_s"] for r in rows])),
            "followed_to_end": int(sum(not r["fell"] for r in rows)),
            "up_at_execute": int(sum(r["up_at_execute"] for r in rows)),
            "execute_error_m": float(np.mean([r["execute_error_m"] for r in rows])),
            "flags_reached": int(sum(r["reached"] for r in rows))}


def seam_jump(plans: list[np.ndarray]) -> dict[str, float]:
    """How abruptly plans leave their start (frame 0, the history's last frame): the median
    over plans of the mean hinge change [rad] from frame 0 to 1 and over later frame steps,
    and of the root's speed [m/s] over that first step."""
    first = [np.abs(q[1, 7:] - q[0, 7:]).mean() for q in plans]
    later = [np.abs(np.diff(q[1:, 7:], axis=0)).mean() for q in plans]
    speed = [np.linalg.norm(q[1, :2] - q[0, :2]) * 30.0 for q in plans]
    return {"first_step_hinge_rad": float(np.median(first)),
            "later_step_hinge_rad": float(np.median(later)),
            "first_step_root_m_s": float(np.median(speed))}


def jitter(plans: list[np.ndarray]) -> dict[str, float]:
    """How much the plans' frames jitter: the median over plans of the mean absolute second
    difference of the hinges [rad] and of the pelvis position [m] per frame (`main` prints
    the captured walk's beside them)."""
    return {"hinge_second_difference_rad": float(np.median(
                [np.abs(np.diff(q[:, 7:], 2, axis=0)).mean() for q in plans])),
            "root_second_difference_m": float(np.median(
                [np.linalg.norm(np.diff(q[:, :3], 2, axis=0), axis=-1).mean() for q in plans]))}


def with_pinned_feet(plans: list[np.ndarray], progress: bool = True) -> list[np.ndarray]:
    """The plans with every stance foot's ankle held in place (legs re-solved by IK,
    `core.data.foot_contact.pin_feet_many`: each plan's own stances, one compiled solve)."""
    pinned = pin_feet_many([Motion("plan", np.asarray(q, np.float64)) for q in plans],
                           progress=progress)
    return [q.astype(plan.dtype) for q, plan in zip(pinned, plans, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=50, help="flags, one plan each")
    parser.add_argument("--seed", type=int, default=0,
                        help="flags and sampling keys (0: bench.actor's)")
    parser.add_argument("--path-ease", type=int, nargs="+",
                        default=[ActorConfig().path_ease_frames],
                        help="ActorConfig.path_ease_frames to plan with [frames]")
    parser.add_argument("--seam-blend", type=int, nargs="+",
                        default=[ActorConfig().seam_blend_frames],
                        help="ActorConfig.seam_blend_frames to plan with [frames]; one set "
                             "of plans per combination of the four lists")
    parser.add_argument("--start-ramp", type=int, nargs="+",
                        default=[ActorConfig().start_ramp_frames],
                        help="ActorConfig.start_ramp_frames to plan with [frames]")
    parser.add_argument("--smooth", type=float, nargs="+",
                        default=[ActorConfig().plan_smoothing_frames],
                        help="ActorConfig.plan_smoothing_frames to plan with [frames]")
    parser.add_argument("--tracker", type=Path, nargs="+", default=[DEFAULT_DIR])
    parser.add_argument("--planner", type=Path, nargs="+", default=[PLANNER_DIR],
                        help="planner checkpoint directories, one plan set each")
    parser.add_argument("--pin-feet", action="store_true",
                        help="also track every plan set with its stance feet pinned")
    parser.add_argument("--start-speed", type=float, nargs="+", default=[0.0],
                        help="start with these factors on the plan's own frame-0 velocity "
                             "(0: at rest, the product's reset)")
    parser.add_argument("--start-frame", type=int, default=0,
                        help="start each plan at this frame (its first ones cut)")
    parser.add_argument("--no-waypoint", action="store_true",
                        help="plan from the instruction alone, no flag inpainted")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    begin = time.perf_counter()
    trackers = [load_tracker(directory) for directory in args.tracker]
    flags = waypoint_targets(args.plans, np.random.default_rng(args.seed))
    planners = {directory: Planner.load(directory) for directory in args.planner}
    walk_jitter = jitter([load_library().motion("walk").q])
    print(f"the captured walk's second differences: "
          f"{walk_jitter['hinge_second_difference_rad']:.4f} rad (hinges), "
          f"{walk_jitter['root_second_difference_m']:.4f} m (pelvis)")
    plan_sets = {}
    for (directory, planner), ease, blend, ramp, smooth in itertools.product(
            planners.items(), args.path_ease, args.seam_blend, args.start_ramp, args.smooth):
        name = ((f"planner {directory}, " if len(planners) > 1 else "")
                + f"ease {ease}, blend {blend}, ramp {ramp}"
                + (f", smooth {smooth:g}" if smooth > 0 else ""))
        config = ActorConfig(path_ease_frames=ease, seam_blend_frames=blend,
                             start_ramp_frames=ramp, plan_smoothing_frames=smooth)
        sampled = [q[args.start_frame:] for q in
                   standing_plans(Actor(planner, trackers[0], config), flags, args.seed,
                                  waypoints=not args.no_waypoint)]
        variants = [(name, sampled)]
        if args.pin_feet:
            variants.append((f"{name}, pinned feet", with_pinned_feet(sampled)))
        for label, plans in variants:
            lengths = [(len(q) - 1) / 30.0 for q in plans]
            about = {"planner": str(directory), "path_ease_frames": ease,
                     "seam_blend_frames": blend, "start_ramp_frames": ramp,
                     "plan_smoothing_frames": smooth,
                     "start_frame": args.start_frame,
                     "waypoints": not args.no_waypoint,
                     "pinned_feet": plans is not sampled, "mean_plan_s": float(np.mean(lengths)),
                     **seam_jump(plans), **planted_sliding(plans), **jitter(plans)}
            plan_sets[label] = (plans, about)
            print(f"{label}: {len(plans)} plans from standing, "
                  f"{about['mean_plan_s']:.2f} s on average; first step: hinges "
                  f"{about['first_step_hinge_rad']:.3f} rad (later steps "
                  f"{about['later_step_hinge_rad']:.3f}), root "
                  f"{about['first_step_root_m_s']:.2f} m/s; planted ankles slide "
                  f"{about['right_foot_planted_m_s']:.3f} (right), "
                  f"{about['left_foot_planted_m_s']:.3f} (left) m/s; second differences "
                  f"{about['hinge_second_difference_rad']:.4f} rad (hinges), "
                  f"{about['root_second_difference_m']:.4f} m (pelvis)", flush=True)
    results = {}
    # One length for every plan set, so each tracker's rollout compiles once.
    longest = max(len(q) for plans, _ in plan_sets.values() for q in plans)
    for directory, tracker in zip(args.tracker, trackers, strict=True):
        rollout = make_rollout(tracker, None)
        for (set_name, (plans, _)), speed in itertools.product(plan_sets.items(),
                                                               args.start_speed):
            name = set_name if speed == 0.0 else f"{set_name}, start x{speed:g}"
            start = time.perf_counter()
            rows = track_plans(tracker, plans, flags, start_speed=speed, rollout=rollout,
                               padded_frames=longest)
            s = {**summarise(rows), "seconds": time.perf_counter() - start,
                 "time_up_s": [r["time_up_s"] for r in rows]}
            if args.no_waypoint:
                s["flags_reached"] = None  # no flag was planned for
            results.setdefault(str(directory), {})[name] = s
            print(f"{directory}, {name}: up {s['mean_time_up_s']:.2f} s on average, "
                  f"{s['followed_to_end']} of {len(rows)} followed to the end, "
                  f"{s['up_at_execute']} up for 2 s (error {s['execute_error_m']:.3f} m), "
                  f"{s['flags_reached']} flags reached", flush=True)
    result = {"plans": args.plans, "seed": args.seed, "instruction": WAYPOINT_TEXT,
              "captured_walk": walk_jitter,
              "plan_sets": {name: about for name, (_, about) in plan_sets.items()},
              "trackers": results, "bench_seconds": time.perf_counter() - begin}
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
