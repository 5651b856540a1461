"""Do sliding stance feet in the reference make the tracker fall? `python -m bench.foot_pinning`

    .venv/bin/python -m bench.foot_pinning [--clip walk] [--starts 10] [--tracker DIR ...] [--json]

For one clip: how fast each ankle slides while planted, as captured and after
`core.data.foot_contact.pin_feet`, and how far the leg hinges had to move; then each tracker
follows the clip both ways from the same starts (the first exact, the others with 0.01 rad of
joint noise, as `bench.tracker --starts`), 10 s, and the first falls (and the body error
of the runs that stayed up) are compared. Prints a table; with --json the last line is one
JSON object. Results: docs/tracker.md, sessions 12 and 16.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bench.tracker import START_NOISE
from core.data.foot_contact import FEET, horizontal_speed, leg_of, pin_feet, stance_phases
from core.data.library import load_library
from core.data.motion import Motion
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import EVAL_SECONDS, ClipEvaluator, time_up


def planted_sliding(captured: Motion, pinned: Motion) -> dict[str, dict[str, float]]:
    """Per foot, the median horizontal ankle speed [m/s] over the captured clip's stance
    frames, in both motions, and the largest change of that leg's hinges [rad]."""
    out = {}
    for name in FEET:
        foot, leg = leg_of(name)

        captured_speed = horizontal_speed(captured.link_pos[:, foot], captured.fps)
        pinned_speed = horizontal_speed(pinned.link_pos[:, foot], pinned.fps)
        frames = np.concatenate([np.arange(s, e) for s, e in
                                 stance_phases(captured.link_pos[:, foot, 2], captured_speed)])
        out[name] = {"captured_m_s": float(np.median(captured_speed[frames])),
                     "pinned_m_s": float(np.median(pinned_speed[frames])),
                     "largest_hinge_change_rad": float(np.abs(pinned.q[:, leg]
                                                              - captured.q[:, leg]).max())}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="walk")
    parser.add_argument("--starts", type=int, default=10)
    parser.add_argument("--tracker", type=Path, nargs="+", default=[DEFAULT_DIR])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    begin = time.perf_counter()
    library = load_library()
    captured = library.motion(args.clip, EVAL_SECONDS)
    sliding = planted_sliding(captured, pin_feet(captured))
    for name, row in sliding.items():
        print(f"{name}: planted ankle slides {row['captured_m_s']:.3f} m/s captured, "
              f"{row['pinned_m_s']:.3f} m/s pinned; hinges moved up to "
              f"{row['largest_hinge_change_rad']:.3f} rad", flush=True)
    trackers = {}
    for directory in args.tracker:
        evaluator = ClipEvaluator(load_tracker(directory))
        rows = {}
        for label, transform in (("captured", None), ("pinned", pin_feet)):
            runs = [evaluator.run(library, args.clip, seed=k,
                                  joint_noise=0.0 if k == 0 else START_NOISE,
                                  transform=transform) for k in range(args.starts)]
            falls = [time_up(r) for r in runs]
            up_errors = [r["mean_error_m"] for r in runs if not r["fell"]]
            rows[label] = {"first_falls_s": falls, "mean_first_fall_s": float(np.mean(falls)),
                           "stayed_up": len(up_errors),
                           # the tracking target, on the runs that stayed up 10 s
                           "mean_error_up_m": float(np.mean(up_errors)) if up_errors else None}
            error = f", {np.mean(up_errors):.3f} m mean error while up" if up_errors else ""
            print(f"{directory} {label:8s} first falls {np.round(falls, 2).tolist()} s, mean "
                  f"{np.mean(falls):.2f} s, {len(up_errors)} of {args.starts} up{error}",
                  flush=True)
        trackers[str(directory)] = rows
    result = {"clip": args.clip, "starts": args.starts, "sliding": sliding,
              "trackers": trackers, "bench_seconds": time.perf_counter() - begin}
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
