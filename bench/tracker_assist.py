"""How much help the tracker needs to stay up: the locomotion clips under root-assist caps.

    .venv/bin/python -m bench.tracker_assist [--tracker DIR] [--caps 0:0,0:50,...] [--json]

Each cap is FORCE:TORQUE [N, N m] of core/sim/assist.py's wrench on the pelvis (0:0 is
the unassisted tracker). For every cap the 7 locomotion clips are tracked for 10 s from
their first frames, as in bench.tracker. Prints a table (mean body error, falls, mean first
fall, a run that stays up counting its 10 s); with --json the last line is
{"caps": [{max_force, max_torque, mean_error_m, falls, first_fall_mean_s, per_clip}]}.
Results are recorded in docs/tracker.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.data.library import load_library
from core.sim.assist import AssistConfig
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import LOCOMOTION, ClipEvaluator

DEFAULT_CAPS = "0:0,0:25,0:50,0:100,50:50,100:100,200:200,1e9:1e9"


def parse_caps(text: str) -> list[AssistConfig]:
    """'F:T,F:T,...' -> assist configs with those caps [N, N m]."""
    caps = []
    for item in text.split(","):
        force, torque = (float(v) for v in item.split(":"))
        caps.append(AssistConfig(max_force=force, max_torque=torque))
    return caps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--caps", default=DEFAULT_CAPS,
                        help="FORCE:TORQUE [N, N m], comma-separated")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    start = time.perf_counter()
    tracker = load_tracker(args.tracker)
    library = load_library()
    rows = []
    for assist in parse_caps(args.caps):
        evaluator = ClipEvaluator(tracker, assist=assist)
        per_clip = {name: evaluator.run(library, name)
                    for name in tqdm(LOCOMOTION, desc=f"{assist.max_force:g} N, "
                                     f"{assist.max_torque:g} N m", leave=False)}
        ups = [r["first_fall_s"] if r["fell"] else r["seconds"] for r in per_clip.values()]
        row = {"max_force": assist.max_force, "max_torque": assist.max_torque,
               "mean_error_m": float(np.mean([r["mean_error_m"] for r in per_clip.values()])),
               "falls": int(sum(r["fell"] for r in per_clip.values())),
               "first_fall_mean_s": float(np.mean(ups)), "per_clip": per_clip}
        rows.append(row)
        print(f"force <= {assist.max_force:8g} N  torque <= {assist.max_torque:8g} N m  "
              f"mean error {row['mean_error_m']:.3f} m  falls {row['falls']}/{len(LOCOMOTION)}  "
              f"mean time up {row['first_fall_mean_s']:.2f} s", flush=True)
    print(f"{time.perf_counter() - start:.0f} s")
    if args.json:
        print(json.dumps({"caps": rows, "bench_seconds": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
