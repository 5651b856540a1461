"""Instructions without flags, in physics: `python -m bench.instructions [--json]`

    .venv/bin/python -m bench.instructions [--instructions TEXT ...] [--episodes 10]
        [--seconds 10] [--seed 0] [--tracker DIR ...] [--cpu-cores N] [--json]

What a user who types an instruction and watches sees: for each instruction, `--episodes`
offline sessions (`core.actor.offline.generate`, as `POST /generate` runs it, with the
actor's defaults) of `--seconds` each from standing at the origin, episode k sampled with
seed `--seed` + k; per tracker and instruction, the falls (each resets the character
standing where it lay, `core.sim.falls`), the episodes without one, and the time to the
first fall (an episode without one counts its length). Every tracker is given the same
seeds, so their plans from standing are the same; later plans continue what each tracker
simulated, so they differ.

"a person stands still", the session's default instruction, is the simplest thing a
character can be asked; in session 50 the server's tracker fell in it within 3 s
(docs/tracker.md). Prints a table; with --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.actor.actor import Actor
from core.actor.offline import generate
from core.cpu_cores import add_cpu_cores_option, parse_cores, pin_to_cores
from core.planner.planner import Planner
from core.skills.checkpoint import DEFAULT_DIR, load_tracker

INSTRUCTIONS = ("a person stands still", "a person walks forward")


def first_fall_s(events: list[dict], seconds: float) -> float:
    """[s] the first `fell` event's time in an episode's events, or `seconds` without one."""
    falls = [e["frame"] for e in events if e["type"] == "fell"]
    return falls[0] / 30.0 if falls else seconds


def summarise(episodes: list[list[dict]], seconds: float) -> dict[str, float | int]:
    """Falls of a set of episodes (each its events): in all, episodes without one, and the
    mean time to the first [s]."""
    falls = [sum(e["type"] == "fell" for e in events) for events in episodes]
    return {"episodes": len(episodes), "falls": int(sum(falls)),
            "episodes_without_fall": int(sum(f == 0 for f in falls)),
            "mean_first_fall_s": float(np.mean([first_fall_s(e, seconds) for e in episodes]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--instructions", nargs="+", default=list(INSTRUCTIONS))
    parser.add_argument("--episodes", type=int, default=10, help="per instruction")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of an episode")
    parser.add_argument("--seed", type=int, default=0, help="episode k samples with seed + k")
    parser.add_argument("--tracker", type=Path, nargs="+", default=[DEFAULT_DIR],
                        help="tracker checkpoint directories (default: the server's)")
    add_cpu_cores_option(parser)
    args = parser.parse_args()
    pin_to_cores(parse_cores(args.cpu_cores))
    start = time.perf_counter()
    planner = Planner.load()
    result: dict[str, dict] = {}
    for directory in args.tracker:
        actor = Actor(planner, load_tracker(directory))
        actor.warm_up()
        per_instruction = {}
        for text in args.instructions:
            episodes = [generate(actor, text, args.seconds, seed=args.seed + k).events
                        for k in tqdm(range(args.episodes), desc=f"{directory.name}: {text}")]
            per_instruction[text] = summarise(episodes, args.seconds)
            s = per_instruction[text]
            print(f"{directory!s:40s} {text!r:28s} falls {s['falls']:3d}, "
                  f"{s['episodes_without_fall']}/{s['episodes']} without one, first at "
                  f"{s['mean_first_fall_s']:.2f} s on average", flush=True)
        result[str(directory)] = per_instruction
    if args.json:
        print(json.dumps({"trackers": result, "episodes": args.episodes,
                          "seconds": args.seconds, "seed": args.seed,
                          "bench_seconds": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
