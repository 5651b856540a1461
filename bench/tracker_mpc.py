"""How far gradient-based control gets without a policy: offline MPC through Brax.

    .venv/bin/python -m bench.tracker_mpc [--clips walk,run,...] [--seconds 10]
        [--limit-total-torque] [--window 30] [--commit 10] [--iterations 12]
        [--position-weight 1] [--pose-weight 0]
        [--json] [--plot docs/images/tracker_mpc.png]

For each clip (default: the 7 locomotion clips), core/skills/mpc.py optimises open-loop
PD-target offsets on the hand-written controller over sliding windows and simulates them,
from the clip's first frame, until `--seconds` or a fall. Prints, per clip, the mean body
error, the first fall and the windows' cost before and after optimisation; with --json the
last line is {"clips": {name: {mean_error_m, max_error_m, fell_at_s, seconds_up, wall_s}},
"config": {...}, "sim": {...}}; --plot draws each clip's body error over time. About a
minute of this CPU per simulated second. Results are recorded in docs/tracker.md.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from bench.figures import pyplot, save
from core.data.library import load_library
from core.sim.simulator import SimConfig, load_system
from core.skills.evaluate import LOCOMOTION, reference
from core.skills.mpc import MPCConfig, MPCResult, optimise_clip


def plot(results: dict[str, MPCResult], control_hz: float, path: Path) -> None:
    """Body error [m] over time per clip; a cross where a clip fell."""
    plt = pyplot()
    fig, axis = plt.subplots(figsize=(8, 4))
    for name, result in results.items():
        t = np.arange(1, len(result.body_error_m) + 1) / control_hz
        line, = axis.plot(t, result.body_error_m, label=name, alpha=0.8)
        if result.fell_at_s is not None:
            axis.plot(t[-1], result.body_error_m[-1], "x", color=line.get_color(), ms=10)
    axis.set(xlabel="time [s]", ylabel="mean body-position error [m]",
             title="offline MPC through Brax (x: fell)")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    save(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", default=",".join(LOCOMOTION))
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--limit-total-torque", action="store_true",
                        help="SimConfig.limit_total_torque (DeepMimic's torque limit)")
    parser.add_argument("--window", type=int, default=MPCConfig.window)
    parser.add_argument("--commit", type=int, default=MPCConfig.commit)
    parser.add_argument("--iterations", type=int, default=MPCConfig.iterations)
    parser.add_argument("--learning-rate", type=float, default=MPCConfig.learning_rate)
    parser.add_argument("--position-weight", type=float, default=MPCConfig.position_weight)
    parser.add_argument("--pose-weight", type=float, default=MPCConfig.pose_weight)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--plot", type=Path, help="write a PNG of the errors here")
    args = parser.parse_args()
    config = MPCConfig(window=args.window, commit=args.commit, iterations=args.iterations,
                       learning_rate=args.learning_rate, position_weight=args.position_weight,
                       pose_weight=args.pose_weight)
    sim_config = SimConfig(limit_total_torque=args.limit_total_torque)
    sys = load_system(sim_config)
    library = load_library()
    steps = round(args.seconds * sim_config.control_hz / config.commit) * config.commit
    start = time.perf_counter()
    results, rows = {}, {}
    for name in args.clips.split(","):
        (q, qd, ref), _ = reference(library, name, steps + config.window + 1)
        result = optimise_clip(config, sim_config, sys, ref, q[0], qd[0], steps)
        results[name] = result
        rows[name] = {"mean_error_m": float(result.body_error_m.mean()),
                      "max_error_m": float(result.body_error_m.max()),
                      "fell_at_s": result.fell_at_s,
                      "seconds_up": len(result.body_error_m) / sim_config.control_hz,
                      "window_cost_before": float(result.window_loss_before.mean()),
                      "window_cost_after": float(result.window_loss_after.mean()),
                      "wall_s": result.seconds}
        r = rows[name]
        print(f"{name:20s} mean error {r['mean_error_m']:.3f} m  max {r['max_error_m']:.3f} m  "
              f"fell at {r['fell_at_s'] if r['fell_at_s'] is not None else '-'} s  "
              f"window cost {r['window_cost_before']:.3f} -> {r['window_cost_after']:.3f}  "
              f"({r['wall_s']:.0f} s)", flush=True)
    print(f"{time.perf_counter() - start:.0f} s")
    if args.plot:
        plot(results, sim_config.control_hz, args.plot)
    if args.json:
        print(json.dumps({"clips": rows, "config": asdict(config), "sim": asdict(sim_config),
                          "bench_seconds": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
