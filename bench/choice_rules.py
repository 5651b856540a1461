"""Which rule should choose among sampled plans? `python -m bench.choice_rules`

    .venv/bin/python -m bench.choice_rules [--episodes 20] [--candidates 4] [--seed 0]
        [--tracker DIR] [--json]

`bench.actor`'s waypoint episodes, generated as without a choice (candidate 0, the plan a
session samples without one, is executed), but at every plan a choosing session would
choose (from standing, and where a plan continues the last at its switch) the K
candidates are sampled and simulated from the state the plan takes over from, as
`core.actor.plan_choice` does. For each rule, the mean over these decisions of what the
tracker did on the candidate the rule picks: frames up, whether it followed the plan to
its switch, how much nearer the flag the pelvis ended (and where the plan itself put it),
body error. Decisions towards a flag only. One decision at a time
on the unchosen motion: what a choice changes later (the states it leads to) is not in
these figures; `bench.actor --standing-candidates K` measures that.
Prints a table; with --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core.actor.actor import Actor, ActorConfig
from core.actor.offline import waypoint_episodes
from core.actor.plan_choice import (
    Chooser,
    Sampler,
    Score,
    best_scored,
    candidate_key,
    executed_rows,
    progress_towards,
    simulated_score,
)
from core.eval.benchmark_tasks import WAYPOINT_TEXT, waypoint_targets
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.planner.planner import Planner
from core.skills.checkpoint import DEFAULT_DIR, load_tracker

# rule(scores of one decision's candidates) -> the index it picks
RULES: dict[str, Callable[[list[Score]], int]] = {
    "candidate 0 (no choice)": lambda scores: 0,
    "up longest, then error (session 20)": lambda scores: best_scored(scores, False),
    "followed, then progress (the session's)": lambda scores: best_scored(scores, True),
    "progress only": lambda scores: max(range(len(scores)),
                                        key=lambda j: scores[j].progress_m),
}


def recording_chooser(decisions: list[dict[str, Any]]) -> Chooser:
    """A `core.actor.plan_choice.Chooser` that samples and scores every candidate, appends
    {"standing": bool, "scores": [Score, ...]} to `decisions`, and returns candidate 0."""

    def chooser(actor: Actor, state: Any, history_frames: int, sample: Sampler, key: Any,
                count: int, elapsed: int = 0, flag_xy: np.ndarray | None = None):
        plans = [sample(candidate_key(key, j)) for j in range(count)]
        if count > 1:
            scores = [simulated_score(actor, state, q, history_frames, elapsed, flag_xy)
                      for q, _ in plans]
            if flag_xy is not None and all(score.frames > 0 for score in scores):
                decisions.append({"standing": history_frames == 1, "scores": scores,
                                  "plan_progress": [plan_progress(actor, state, q,
                                                                  history_frames, elapsed,
                                                                  flag_xy)
                                                    for q, _ in plans]})
        return (*plans[0], 0)

    return chooser


def plan_progress(actor: Actor, state: Any, q: np.ndarray, history_frames: int,
                  elapsed: int, flag_xy: np.ndarray) -> float:
    """How much nearer the flag (2,) [m] the plan q (T, 35) itself puts the pelvis at its
    last executed row than the simulated pelvis is at the join [m]."""
    last = executed_rows(actor, len(q), history_frames, elapsed)[-1]
    return progress_towards(state, q[last, :2], flag_xy)


def summarise(decisions: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per rule, the means over `decisions` of the picked candidate's score."""
    summary = {}
    for name, rule in RULES.items():
        chosen = [rule(d["scores"]) for d in decisions]
        picked = [d["scores"][j] for d, j in zip(decisions, chosen, strict=True)]
        planned = [d["plan_progress"][j] for d, j in zip(decisions, chosen, strict=True)]
        summary[name] = {
            "plan_progress_m_mean": float(np.mean(planned)),
            "frames_up_mean": float(np.mean([s.frames_up for s in picked])),
            "followed_fraction": float(np.mean([s.followed for s in picked])),
            "progress_m_mean": float(np.mean([s.progress_m for s in picked])),
            "error_m_mean": float(np.mean([s.error_m for s in picked])),
        }
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="bench.actor's first N flags")
    parser.add_argument("--candidates", type=int, default=4, help="plans sampled per decision")
    parser.add_argument("--seed", type=int, default=0, help="flags and keys (bench.actor's)")
    parser.add_argument("--seconds", type=float, default=10.0, help="time allowed per flag")
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--planner", type=Path, default=PLANNER_DIR)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    begin = time.perf_counter()
    config = ActorConfig(standing_plan_candidates=args.candidates,
                         continuation_plan_candidates=args.candidates)
    actor = Actor(Planner.load(args.planner), load_tracker(args.tracker), config)
    actor.warm_up()
    # bench.actor's flags: its first `episodes` of 50 (the draw is the same for any count).
    flags = waypoint_targets(50, np.random.default_rng(args.seed))[: args.episodes]
    decisions: list[dict[str, Any]] = []
    chooser = recording_chooser(decisions)
    reached = sum(rollout.waypoints_reached[0] is not None for rollout in waypoint_episodes(
        actor, WAYPOINT_TEXT, args.seconds, flags, args.seed, chooser=chooser))
    result: dict[str, Any] = {"episodes": args.episodes, "candidates": args.candidates,
                              "seed": args.seed, "flags_reached_unchosen": int(reached)}
    for kind, standing in (("standing", True), ("continuing", False)):
        chosen = [d for d in decisions if d["standing"] == standing]
        result[kind] = {"decisions": len(chosen), **({"rules": summarise(chosen)}
                                                     if chosen else {})}
        print(f"{kind}: {len(chosen)} decisions")
        for name, s in result[kind].get("rules", {}).items():
            print(f"  {name:42s} up {s['frames_up_mean']:5.1f} frames, followed "
                  f"{s['followed_fraction']:.2f}, progress {s['progress_m_mean']:+.3f} m, "
                  f"error {s['error_m_mean']:.3f} m (the plan: {s['plan_progress_m_mean']:+.3f} m)")
    result.update(tracker=str(args.tracker), planner=str(args.planner),
                  bench_seconds=time.perf_counter() - begin)
    print(f"flags reached without a choice: {reached} of {args.episodes}")
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
