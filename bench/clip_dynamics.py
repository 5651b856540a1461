"""Which clips could any controller of this body follow exactly? `python -m bench.clip_dynamics`

    .venv/bin/python -m bench.clip_dynamics [--clips walk run ...] [--seconds 10]
        [--tracker DIR | --no-simulation] [--contact-height 0.06]
        [--plot docs/images/clip_dynamics.png] [--json]

For every clip (default: the 7 locomotion clips, as captured) `core.data.dynamics` asks what
the floor would have to do for the body to move as captured: no force in flight, otherwise a
push whose zero-moment point lies under what is on the floor. Beside each clip, the same
analysis of the motion the tracker (default the server's) simulates while following it from
its first frame, up to its first fall: a motion Brax made, so physically consistent, whose
violations are what the 30 fps finite differences and soft contacts alone produce. Prints a
table; with --json the last line is {"config": ..., "clips": {name: {"reference": summary,
"simulated": summary, "simulated_seconds": s}}}. Results: docs/data.md, "Forces the floor
cannot give"; --plot draws the walk's and the run's first 2 s.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from bench.figures import pyplot, save
from core.data.dynamics import ClipDynamics, DynamicsConfig, clip_dynamics, summarize
from core.data.library import MotionLibrary, load_library
from core.data.motion import Motion
from core.sim.falls import has_fallen
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import EVAL_SECONDS, LOCOMOTION, make_rollout, reference


def simulated_motion(rollout, library: MotionLibrary, name: str) -> Motion:
    """The tracker's simulated motion on clip `name` from its first frame, cut at its first
    fall (the frames of a body on the floor say nothing about the clip)."""
    frames = round(EVAL_SECONDS * 30) + 1
    (q, qd, ref), own = reference(library, name, frames)
    pos, sim_q = rollout(q[0], qd[0], ref, jax.random.PRNGKey(0))
    fallen = np.asarray(jax.vmap(has_fallen)(pos, ref.links.pos[1:]))[: own - 1]
    end = int(np.argmax(fallen)) if fallen.any() else own - 1
    q_all = np.concatenate([np.asarray(q[:1]), np.asarray(sim_q)[:end]]).astype(np.float64)
    return Motion(name + " (simulated)", q_all, False, 30.0)


def plot(references: dict[str, ClipDynamics], simulated: dict[str, ClipDynamics],
         names: list[str], path: Path, seconds: float = 2.0) -> None:
    """Per clip, over its first `seconds`: the moment [N m] and force [N] the floor cannot
    give, captured against simulated."""
    plt = pyplot()
    fig, axes = plt.subplots(len(names), 2, figsize=(12, 2.2 * len(names)), squeeze=False)
    for row, name in zip(axes, names, strict=True):
        for label, dyn, style in (("captured", references[name], "-"),
                                  ("simulated by the tracker", simulated.get(name), "--")):
            if dyn is None:
                continue
            frames = min(len(dyn.com), round(seconds * 30))
            t = np.arange(frames) / 30.0
            row[0].plot(t, dyn.residual_moment[:frames], style, label=label)
            row[1].plot(t, dyn.residual_force[:frames], style, label=label)
        row[0].set(ylabel=f"{name}\nmoment [N m]")
        row[1].set(ylabel="force [N]")
        row[0].legend(fontsize=7, loc="upper right")
    for axis in axes[-1]:
        axis.set_xlabel("time from the first frame [s]")
    axes[0, 0].set_title("moment the floor cannot give (F_z x ZMP outside the support)")
    axes[0, 1].set_title("force the floor cannot give (in flight; mg = 441 N)")
    save(fig, path)


def table(results: dict[str, dict]) -> str:
    lines = [f"{'clip':20s} {'':9s} {'violating':>9s} {'force':>7s} {'moment':>9s} "
             f"{'ZMP gap':>8s} {'max':>7s} {'flight':>6s}"]
    for name, r in results.items():
        for kind in ("reference", "simulated"):
            s = r.get(kind)
            if s is None:
                continue
            lines.append(f"{name if kind == 'reference' else '':20s} {kind[:9]:9s} "
                         f"{s['violating_share']:9.0%} {s['residual_force_mean_n']:6.0f}N "
                         f"{s['residual_moment_mean_nm']:6.1f}N m "
                         f"{s['zmp_gap_mean_m']:7.3f}m {s['zmp_gap_max_m']:6.3f}m "
                         f"{s['flight_frames']:6d}")
    lines.append("force, moment: means over all frames of what the floor cannot give; ZMP gap: "
                 "over frames carrying half the weight or more")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", nargs="+", default=list(LOCOMOTION))
    parser.add_argument("--seconds", type=float, default=EVAL_SECONDS,
                        help="looped clips are analysed over this long")
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR,
                        help="whose simulated motion gives the physical baseline")
    parser.add_argument("--no-simulation", action="store_true", help="the references alone")
    parser.add_argument("--contact-height", type=float, default=DynamicsConfig.contact_height_m,
                        help="a collision shape's point this close to the floor is on it [m]")
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    config = DynamicsConfig(contact_height_m=args.contact_height)
    library = load_library()
    rollout = None if args.no_simulation else make_rollout(load_tracker(args.tracker), None,
                                                           record_q=True)
    started = time.time()
    references, simulated, results = {}, {}, {}
    for name in tqdm(args.clips, desc="clips", disable=args.json):
        motion = library.motion(name, args.seconds if library.is_loop(name) else None)
        references[name] = clip_dynamics(motion, config)
        results[name] = {"reference": summarize(references[name], config)}
        if rollout is not None:
            sim = simulated_motion(rollout, library, name)
            results[name]["simulated_seconds"] = (sim.num_frames - 1) / 30.0
            if sim.num_frames > 8:  # enough frames for the differences and the edges
                simulated[name] = clip_dynamics(sim, config)
                results[name]["simulated"] = summarize(simulated[name], config)
    print(table(results))
    print(f"{time.time() - started:.0f} s")
    if args.plot is not None:
        plot(references, simulated, [n for n in args.clips if n in ("walk", "run")]
             or args.clips[:2], args.plot)
    if args.json:
        print(json.dumps({"config": asdict(config), "tracker": str(args.tracker),
                          "clips": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
