"""Would choosing among sampled plans by the tracker help? `python -m bench.plan_choice`

    .venv/bin/python -m bench.plan_choice [--plans 30] [--candidates 4] [--seed 0]
        [--tracker DIR] [--json]

The planner samples a different plan for every key, and trackers fall on some plans later
than on others. A session could sample K plans, simulate the tracker on each and execute
the one it stays up on longest. This bench measures what that choice is worth at the
moment the waypoint task's falls come from, the start from standing (every episode and
every reset): for each of N flags (drawn as `bench.actor` draws them) the planner plans K
times from the standing pose, with the keys a session choosing among K plans samples
there (`core.actor.plan_choice`; candidate 0 is `bench.tracker_plans`' plan, the one a
session samples without a choice), and the tracker follows each from rest to its end as
`bench.tracker_plans` does. Reported: each candidate set's summary, and the summary of the
best candidate per flag (longest time up; ties to the lower error over the first 2 s). The
choice is made with hindsight on the very rollout it scores: an upper bound on the time
up a session that simulates K candidates before executing one would gain from standing,
for K plans and K rollouts per choice instead of one. (A session heading for a flag ranks
its candidates by progress towards the flag instead, `core.actor.plan_choice.choice_key`,
which `bench.actor --standing-candidates K` measures.)
Prints a table; with --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.tracker_plans import standing_plans, summarise, track_plans
from core.actor.actor import Actor, ActorConfig
from core.actor.plan_choice import best_candidate
from core.eval.benchmark_tasks import waypoint_targets
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.planner.planner import Planner
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import make_rollout

Row = dict[str, float | bool | None]


def best_of(candidates: list[list[Row]]) -> list[Row]:
    """Per flag, the row (of `track_plans`) of the candidate the tracker stayed up on
    longest, ties to the lower `execute_error_m`; candidates[j][k] is candidate j's row for
    flag k."""
    return [rows[best_candidate([(r["time_up_s"], r["execute_error_m"]) for r in rows])]
            for rows in zip(*candidates, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=30, help="flags")
    parser.add_argument("--candidates", type=int, default=4, help="plans sampled per flag")
    parser.add_argument("--seed", type=int, default=0,
                        help="flags and sampling keys (0: bench.actor's)")
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--planner", type=Path, default=PLANNER_DIR)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    begin = time.perf_counter()
    tracker = load_tracker(args.tracker)
    actor = Actor(Planner.load(args.planner), tracker, ActorConfig())
    flags = waypoint_targets(args.plans, np.random.default_rng(args.seed))
    candidates = [standing_plans(actor, flags, args.seed, progress=False, candidate=j)
                  for j in tqdm(range(args.candidates), desc="candidate plan sets")]
    longest = max(len(q) for plans in candidates for q in plans)
    rollout = make_rollout(tracker, None)  # one compile for every candidate set
    rows = [track_plans(tracker, plans, flags, rollout=rollout, padded_frames=longest)
            for plans in candidates]
    each = [summarise(r) for r in rows]
    best = summarise(best_of(rows))
    for j, s in enumerate(each):
        print(f"candidate {j}: up {s['mean_time_up_s']:.2f} s on average, "
              f"{s['up_at_execute']} of {args.plans} up for 2 s, "
              f"{s['flags_reached']} flags reached")
    print(f"best of {args.candidates}: up {best['mean_time_up_s']:.2f} s on average, "
          f"{best['up_at_execute']} of {args.plans} up for 2 s, "
          f"{best['flags_reached']} flags reached")
    if args.json:
        print(json.dumps({"plans": args.plans, "candidates": args.candidates,
                          "seed": args.seed, "tracker": str(args.tracker),
                          "planner": str(args.planner), "each": each, "best_of": best,
                          "bench_seconds": time.perf_counter() - begin}))


if __name__ == "__main__":
    main()
