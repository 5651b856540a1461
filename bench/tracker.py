"""Tracker evaluation on the server's checkpoint: `python -m bench.tracker [--json]`.

Every library clip from its first frame (cyclic clips looped to 10 s), without and with the
paper's perturbation (a 2 kg box every second) on the locomotion clips; the standing pose
held for 10 s (`core.skills.evaluate.standing_reference`: what "a person stands still" asks at
its simplest), from `--starts` starts and with boxes; 5 s of random skills from standing;
tracking cost. Fall times of single rollouts are chaotic in the start state
(docs/tracker.md, session 7): `--starts N` also tracks each locomotion clip from N - 1
first frames with 0.01 rad of joint noise and reports the mean first fall over all starts
(a run that stays up counts its length). `--pin-feet` tracks every clip with its stance feet
pinned (`core.data.foot_contact.pin_feet`) instead of as captured. `--tracker` may name an
arbitrated tracker (`core.skills.arbiter`): every rollout then runs the arbiter, and the
random skills are its first candidate's. Prints a table; with --json the last line is one
JSON object. Results are recorded in docs/tracker.md.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from core.cpu_cores import add_cpu_cores_option, available_cores, parse_cores, pin_to_cores
from core.data.foot_contact import pin_feet
from core.data.library import load_library
from core.sim.perturbation import PerturbationConfig
from core.skills.arbiter import is_arbiter, load_arbiter, make_arbitrated_rollout
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import (
    LOCOMOTION,
    ClipEvaluator,
    random_skills,
    standing_reference,
    time_up,
    tracking_speed,
)

START_NOISE = 0.01  # [rad] joint noise of the extra starts (--starts)


def perturbed_summary(runs: list[dict]) -> dict:
    """One clip's `ClipEvaluator.run`s with boxes thrown: how many, how many fell, how long
    each stayed up [s] and the mean of that. The time up is finer than the count: with a box
    thrown every second from 1 s, a run that falls at 9 s took about eight hits, one that
    falls at 1.5 s one."""
    up = [time_up(run) for run in runs]
    return {"runs": len(runs), "falls": int(sum(run["fell"] for run in runs)),
            "time_up_s": up, "mean_time_up_s": float(np.mean(up))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--perturbed-runs", type=int, default=10,
                        help="perturbed runs per locomotion clip")
    parser.add_argument("--quick", action="store_true",
                        help="base clips only, 2 perturbed runs (stated in the output)")
    parser.add_argument("--starts", type=int, default=1,
                        help="starts per locomotion clip for the mean first fall (the first "
                             "exact, the others with 0.01 rad of joint noise)")
    parser.add_argument("--clips", nargs="+", default=None,
                        help="evaluate only these clips (e.g. a specialist's: core.skills.train "
                             "--clips); the means then cover only them")
    parser.add_argument("--pin-feet", action="store_true",
                        help="track the clips with their stance feet pinned (as trained with "
                             "core.skills.train --pin-feet)")
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR,
                        help="checkpoint directory (default: the server's)")
    add_cpu_cores_option(parser)
    args = parser.parse_args()
    pin_to_cores(parse_cores(args.cpu_cores))
    start = time.perf_counter()
    arbiter = None
    if is_arbiter(args.tracker):
        trackers, candidates, arbiter = load_arbiter(args.tracker)
        tracker = trackers[0]
    else:
        tracker = load_tracker(args.tracker)

    def rollout(perturbation: PerturbationConfig | None):
        """The arbiter's rollout, or None for the tracker's own (`ClipEvaluator`'s)."""
        if arbiter is None:
            return None
        return make_arbitrated_rollout(candidates, arbiter, perturbation)

    library = load_library()
    names = library.base_names if args.quick else library.names
    if args.clips:
        unknown = set(args.clips) - set(library.names)
        if unknown:
            parser.error(f"unknown clips: {sorted(unknown)}")
        names = tuple(args.clips)
    runs = 2 if args.quick else args.perturbed_runs
    transform = pin_feet if args.pin_feet else None

    def show(name, r):
        fall = f"fell at {r['first_fall_s']:.2f} s" if r["fell"] else "no fall"
        print(f"{name:28s} mean {r['mean_error_m']:.3f} m  max {r['max_error_m']:.3f} m  "
              f"{fall}", flush=True)

    plain = ClipEvaluator(tracker, rollout=rollout(None))
    per_clip = {}
    for name in names:
        per_clip[name] = plain.run(library, name, transform=transform)
        show(name, per_clip[name])
    loco_names = [n for n in names if n.removesuffix("_mirror") in LOCOMOTION]
    first_falls = {}  # [s] per locomotion clip, one per start
    for name in loco_names:
        noisy = [plain.run(library, name, seed=k, joint_noise=START_NOISE, transform=transform)
                 for k in range(1, args.starts)]
        first_falls[name] = [time_up(r) for r in (per_clip[name], *noisy)]
        if args.starts > 1:
            print(f"{name:28s} first falls {np.round(first_falls[name], 2).tolist()} s",
                  flush=True)
    perturbed_eval = ClipEvaluator(tracker, PerturbationConfig(),
                                   rollout=rollout(PerturbationConfig()))
    perturbed = {}
    for clip in (c for c in LOCOMOTION if args.clips is None or c in names):
        perturbed[clip] = perturbed_summary(
            [perturbed_eval.run(library, clip, seed=1000 + k, transform=transform)
             for k in range(runs)])
        print(f"perturbed {clip:18s} falls {perturbed[clip]['falls']}/{runs}, up "
              f"{perturbed[clip]['mean_time_up_s']:.2f} s on average", flush=True)
    standing_clip = standing_reference(plain.frames)
    standing = [plain.track(standing_clip, plain.frames, seed=k,
                            joint_noise=START_NOISE if k else 0.0) for k in range(args.starts)]
    perturbed_standing = perturbed_summary(
        [perturbed_eval.track(standing_clip, plain.frames, seed=1000 + k) for k in range(runs)])
    print(f"{'standing pose held':28s} mean {np.mean([r['mean_error_m'] for r in standing]):.3f} m"
          f"  falls {sum(r['fell'] for r in standing)}/{len(standing)}, with boxes falls "
          f"{perturbed_standing['falls']}/{runs}", flush=True)
    loco = [per_clip[n] for n in loco_names]
    result = {
        "mean_error_m": float(np.mean([r["mean_error_m"] for r in per_clip.values()])),
        "locomotion_mean_error_m": (float(np.mean([r["mean_error_m"] for r in loco]))
                                    if loco else None),
        "locomotion_falls": int(sum(r["fell"] for r in loco)),
        "locomotion_first_fall_mean_s": (float(np.mean(list(first_falls.values())))
                                         if first_falls else None),
        "starts": args.starts,
        "perturbed_locomotion_falls": sum(c["falls"] for c in perturbed.values()),
        "perturbed_runs": runs * len(perturbed),
        "perturbed_mean_time_up_s": (
            float(np.mean([t for c in perturbed.values() for t in c["time_up_s"]]))
            if perturbed else None),
        "perturbed": perturbed,
        "standing": {"mean_error_m": float(np.mean([r["mean_error_m"] for r in standing])),
                     "falls": int(sum(r["fell"] for r in standing)), "starts": len(standing),
                     "time_up_s": [time_up(r) for r in standing]},
        "perturbed_standing": perturbed_standing,
        "random_skills": random_skills(tracker),
        **tracking_speed(tracker, library, rollout(None)),
        "per_clip": per_clip,
        "iterations": tracker.info.get("iteration"),
        "arbiter": None if arbiter is None else asdict(arbiter),
        "quick": args.quick,
        "clips": list(names),
        "pinned_feet": args.pin_feet,
        "cpu_cores": sorted(available_cores()),
        "bench_seconds": time.perf_counter() - start,
    }
    print({k: v for k, v in result.items() if k != "per_clip"})
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
