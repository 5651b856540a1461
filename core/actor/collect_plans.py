"""The planner's own plans, as the tracker meets them, saved for tracker training.

    .venv/bin/python -m core.actor.collect_plans --out runs/plans.npz [--episodes 40]
        [--seed 1] [--tracker DIR] [--from-standing INSTRUCTION] [--hold-frames N]

The tracker is trained on the motion library, but in the product it tracks plans: gaits the
planner starts from standing, again after every reset, and continuations inpainted on the
history the simulation left (docs/tracker.md, session 13: more time up on the clips gave
fewer flags). This runs episodes of the waypoint task of `bench.actor` (planner + tracker +
physics, "a person walks forward", a flag uniform in the 6 m square) and keeps every plan
that was joined, from its last history frame (where tracking it starts) to its end.

The benchmark draws its flags with seed 0 and samples episode k with seed k (k < 50); here
the flags come from `--seed` (refused if 0) and episode k samples with 1000 x seed + k, so
the plans never share a flag or a sampling key with the benchmark's episodes.

`--from-standing "a person stands still"` instead samples `--episodes` plans for that
instruction from the standing pose at the origin, each the first plan a session with that
instruction would start (nothing is tracked): a tracker trained on the clips alone never met
a target that keeps still, and locomotion_governed fell within 1.3 s of holding the standing pose
(docs/tracker.md, session 50). `--hold-frames N` adds the standing pose itself, held for N
frames, as one more plan.

File: q (sum of T, 35) float32 world [m, rad], lengths (P,) int, and `about`, a JSON string
of how it was made (`load_plans` in core/skills/references.py reads it).
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.actor.actor import Actor
from core.actor.offline import waypoint_episodes
from core.actor.session import first_plan_key, sample_plan
from core.eval.benchmark_tasks import WAYPOINT_TEXT, waypoint_targets
from core.planner.planner import Planner
from core.sim.simulator import humanoid_q
from core.skills.checkpoint import DEFAULT_DIR, load_tracker


def collect_plans(actor: Actor, episodes: int, seed: int, seconds: float = 10.0,
                  instruction: str = WAYPOINT_TEXT,
                  progress: bool = True) -> tuple[list[np.ndarray], dict]:
    """Plans q (T_i, 35) world [m, rad] of `episodes` waypoint episodes, each from the frame
    tracking it starts at, and a summary (flags reached, falls)."""
    if seed == 0:
        raise ValueError("seed 0 draws bench.actor's flags: pick another")
    targets = waypoint_targets(episodes, np.random.default_rng(seed))
    plans, reached, falls = [], 0, 0
    for rollout in waypoint_episodes(actor, instruction, seconds, targets, 1000 * seed,
                                     progress):
        plans += [plan["q"][plan["history_frames"] - 1:].astype(np.float32)
                  for plan in rollout.plans]
        reached += rollout.waypoints_reached[0] is not None
        falls += sum(event["type"] == "fell" for event in rollout.events)
    return plans, {"flags_reached": int(reached), "falls": int(falls)}


def collect_standing_plans(actor: Actor, instruction: str, count: int, seed: int,
                           progress: bool = True) -> list[np.ndarray]:
    """`count` plans q (T, 35) world [m, rad] for `instruction`, each sampled as a session's
    first plan from the standing pose at the origin (frame 0 is that pose, the one-frame
    history), with the key `Session(actor, seed=1000 x seed + k)` would use."""
    if seed == 0:
        raise ValueError("seed 0 samples bench.actor's keys: pick another")
    history = np.asarray(humanoid_q(actor.standing()))[None]
    return [sample_plan(actor, instruction, history, None,
                        first_plan_key(1000 * seed + k))[0].astype(np.float32)
            for k in tqdm(range(count), desc="plans from standing", disable=not progress)]


def standing_pose_held(actor: Actor, frames: int) -> np.ndarray:
    """The standing pose at the origin, q (frames, 35) [m, rad], every frame the same."""
    return np.repeat(np.asarray(humanoid_q(actor.standing()), np.float32)[None], frames, axis=0)


def save_plans(path: Path, plans: list[np.ndarray], about: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, q=np.concatenate(plans),
                        lengths=np.array([len(p) for p in plans]), about=json.dumps(about))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=1, help="flags and sampling keys (not 0)")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of an episode")
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR,
                        help="tracker that executes the plans (default: the server's)")
    parser.add_argument("--from-standing", metavar="INSTRUCTION", default="",
                        help="sample --episodes plans for INSTRUCTION from standing instead")
    parser.add_argument("--hold-frames", type=int, default=0,
                        help="add the standing pose held for this many frames")
    args = parser.parse_args()
    start = time.perf_counter()
    actor = Actor(Planner.load(), load_tracker(args.tracker))
    if args.from_standing:
        plans = collect_standing_plans(actor, args.from_standing, args.episodes, args.seed)
        summary, instruction = {}, args.from_standing
    else:
        actor.warm_up()
        plans, summary = collect_plans(actor, args.episodes, args.seed, args.seconds)
        instruction = WAYPOINT_TEXT
    if args.hold_frames > 0:
        plans.append(standing_pose_held(actor, args.hold_frames))
    tracker = args.tracker.resolve()  # named from the repository root when inside it
    if tracker.is_relative_to(Path.cwd()):
        tracker = tracker.relative_to(Path.cwd())
    flags = {"episodes": args.episodes, "seed": args.seed, "seconds": args.seconds,
             "tracker": tracker}
    if args.from_standing:
        flags["from-standing"] = shlex.quote(args.from_standing)
    if args.hold_frames > 0:
        flags["hold-frames"] = args.hold_frames
    about = {"command": "python -m core.actor.collect_plans "
                        + " ".join(f"--{k} {v}" for k, v in flags.items()),
             "instruction": instruction, "episodes": args.episodes, **summary,
             "plans": len(plans), "frames": int(sum(map(len, plans))),
             "seconds": time.perf_counter() - start}
    save_plans(args.out, plans, about)
    print(json.dumps(about))


if __name__ == "__main__":
    main()
