"""How much help the tracker needs to stay up: the locomotion clips under root-assist caps.

    .venv/bin/python -m bench.tracker_assist [--tracker DIR] [--caps 0:0,0:50,...] [--json]
        [--plot docs/images/tracker_assist.png]

Each cap is FORCE:TORQUE [N, N m] of core/sim/assist.py's wrench on the pelvis (0:0 is
the unassisted tracker). For every cap the 7 locomotion clips are tracked for 10 s from
their first frames, as in bench.tracker. Prints a table (mean body error, falls, mean first
fall, a run that stays up counting its 10 s); with --json the last line is
{"caps": [{max_force, max_torque, mean_error_m, falls, first_fall_mean_s, per_clip}]};
--plot draws each clip's time up and the mean error against the cap. Results are recorded
in docs/tracker.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.figures import pyplot, save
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


def plot(rows: list[dict], path: Path) -> None:
    """Time up per clip and mean body error [m] for each cap, side by side."""
    plt = pyplot()
    labels = [f"{r['max_force']:g} N\n{r['max_torque']:g} N m" if r["max_force"] < 1e8
              else "unbounded" for r in rows]
    x = np.arange(len(rows))
    fig, (up, error) = plt.subplots(1, 2, figsize=(12, 4.2))
    for name in LOCOMOTION:
        ups = [r["per_clip"][name]["first_fall_s"] or r["per_clip"][name]["seconds"]
               for r in rows]
        up.plot(x, ups, "o-", alpha=0.6, label=name)
    up.plot(x, [r["first_fall_mean_s"] for r in rows], "k-", lw=3, label="mean")
    up.set(ylabel="time up [s] (10 s: no fall)", title="first fall under each assist cap")
    error.bar(x, [r["mean_error_m"] for r in rows], color="tab:gray")
    error.set(ylabel="mean body-position error [m]", yscale="log",
              title="tracking error over 10 s")
    for axis in (up, error):
        axis.set_xticks(x, labels, fontsize=7)
        axis.grid(alpha=0.3)
    up.legend(fontsize=7)
    save(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--caps", default=DEFAULT_CAPS,
                        help="FORCE:TORQUE [N, N m], comma-separated")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--plot", type=Path, help="write a PNG of the results here")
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
    if args.plot:
        plot(rows, args.plot)
    if args.json:
        print(json.dumps({"caps": rows, "bench_seconds": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
