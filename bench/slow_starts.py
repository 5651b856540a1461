"""Trackers started slower than their reference: `python -m bench.slow_starts`

    .venv/bin/python -m bench.slow_starts [--clip walk] [--pin-feet] [--phases 8]
        [--seconds 5] [--speeds 1 0.5 0] [--ramp N] [--tracker DIR ...] [--json]

In the product every plan after a reset starts the character at rest while the plan walks
off at full pace (`bench.tracker_plans`); every tracker so far falls about 1.3 s into such a
plan. This bench asks the same of the clips themselves, with the planner out of the way: the
clip (looped, optionally with pinned stance feet) is started at `--phases` evenly spaced
phases of its first cycle, in the clip's own pose but with every velocity (root and joints)
scaled by each of `--speeds` (1: the clip's own state, 0: at rest), and tracked for
`--seconds`. With `--ramp N` the reference is slowed with its start too: its clock starts at
the speed and reaches the clip's own by a smoothstep over N frames
(`core.actor.targets.retime_from`, what the actor's `start_ramp_frames` does to a plan from
standing, and `--slow-start-ramp` to a training window). Per tracker and speed: the time up
(first fall, `core.sim.falls`) at each phase, its mean, the runs up to the end, and the
mean body error over the first second (frames before a fall). Deterministic. Prints a
table; with --json the last line is one JSON object. Results: docs/tracker.md, sessions 17-18.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from core.actor.targets import plan_targets, retime_from
from core.data.foot_contact import pin_feet
from core.data.library import load_library
from core.data.motion import Motion
from core.skills.checkpoint import DEFAULT_DIR, LoadedTracker, load_tracker
from core.skills.evaluate import frames_up, make_rollout, time_up, tracking_summary
from core.skills.tracker import TrackTarget


def phase_starts(clip: Motion, cycle_frames: int, phases: int, frames: int
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """For `phases` start frames evenly spaced over the first `cycle_frames` of clip, the
    clip's q (frames, 35) from there and its velocity qd (34,) at that frame."""
    starts = np.linspace(0, cycle_frames, phases, endpoint=False).astype(int)
    if starts[-1] + frames > clip.num_frames:
        raise ValueError(f"{clip.name} has {clip.num_frames} frames, fewer than the "
                         f"{starts[-1] + frames} the last phase needs")
    return [(clip.q[s: s + frames], clip.qd[s]) for s in starts]


def slowed_references(segments: list[tuple[np.ndarray, np.ndarray]], speeds: list[float],
                      frames: int, ramp_frames: int = 0
                      ) -> dict[float, list[tuple[np.ndarray, np.ndarray, TrackTarget]]]:
    """Per speed, each segment (q (T, 35), qd (34,)) as (first pose q (35,), start velocity
    qd x speed (34,), TrackTarget of `frames` frames): with `ramp_frames` > 0 the reference
    re-timed to start at the speed (`retime_from`), else as it is (built once for all
    speeds)."""
    if ramp_frames <= 0:
        plain = [plan_targets(q[:frames]) for q, _ in segments]
        return {speed: [(q[0], qd * speed, ref)
                        for (q, qd), ref in zip(segments, plain, strict=True)]
                for speed in speeds}
    return {speed: [(q[0], qd * speed,
                     plan_targets(retime_from(q, 1, ramp_frames, speed)[:frames]))
                    for q, qd in segments]
            for speed in speeds}


def track_slowed(tracker: LoadedTracker,
                 references: dict[float, list[tuple[np.ndarray, np.ndarray, TrackTarget]]]
                 ) -> dict[float, list[dict[str, float | bool]]]:
    """Each reference of `slowed_references` tracked from its start (one compiled rollout):
    per speed and run `time_up_s` [s], `fell` and `first_second_error_m` (mean body error
    [m] over the first 30 frames, those before a fall)."""
    rollout = make_rollout(tracker, None)
    key = jax.random.PRNGKey(0)  # unused without perturbation
    rows: dict[float, list[dict[str, float | bool]]] = {speed: [] for speed in references}
    for speed, runs in references.items():
        for q0, qd0, ref in runs:
            pos = np.asarray(rollout(jnp.asarray(q0, jnp.float32),
                                     jnp.asarray(qd0, jnp.float32), ref, key))
            ref_pos = np.asarray(ref.links.pos[1:])
            summary = tracking_summary(pos, ref_pos)
            shown = max(min(30, frames_up(summary, len(pos))), 1)
            rows[speed].append({"time_up_s": time_up({**summary, "seconds": len(pos) / 30.0}),
                                "fell": summary["fell"],
                                "first_second_error_m": float(np.linalg.norm(
                                    pos[:shown] - ref_pos[:shown], axis=-1).mean())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="walk")
    parser.add_argument("--pin-feet", action="store_true",
                        help="the clip with its stance feet pinned (core.data.foot_contact)")
    parser.add_argument("--phases", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--speeds", type=float, nargs="+", default=[1.0, 0.5, 0.0],
                        help="factors on the start frame's velocities")
    parser.add_argument("--ramp", type=int, default=0,
                        help="re-time the reference from each speed to the clip's own over "
                             "this many frames (0: the reference as it is)")
    parser.add_argument("--tracker", type=Path, nargs="+", default=[DEFAULT_DIR])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    begin = time.perf_counter()
    library = load_library()
    if not library.is_loop(args.clip):
        parser.error(f"{args.clip} is not a looping clip")
    frames = round(args.seconds * 30) + 1
    cycle = library.motion(args.clip).num_frames
    # A re-timed reference covers fewer of the clip's frames: frames + ramp is enough.
    clip = library.motion(args.clip, (cycle + frames + args.ramp) / 30.0)
    if args.pin_feet:
        clip = pin_feet(clip)
    references = slowed_references(phase_starts(clip, cycle, args.phases, frames + args.ramp),
                                   args.speeds, frames, args.ramp)
    results = {}
    for directory in args.tracker:
        tracker = load_tracker(directory)
        for speed, rows in track_slowed(tracker, references).items():
            ups = [r["time_up_s"] for r in rows]
            row = {"time_up_s": ups, "mean_time_up_s": float(np.mean(ups)),
                   "up_to_end": int(sum(not r["fell"] for r in rows)),
                   "first_second_error_m": float(np.mean([r["first_second_error_m"]
                                                          for r in rows]))}
            results.setdefault(str(directory), {})[str(speed)] = row
            print(f"{directory}, speed x{speed}: up {np.round(ups, 2).tolist()} s, mean "
                  f"{row['mean_time_up_s']:.2f} s, {row['up_to_end']} of {len(rows)} up "
                  f"{args.seconds:g} s, first-second error {row['first_second_error_m']:.3f} m",
                  flush=True)
    result = {"clip": args.clip, "pinned_feet": args.pin_feet, "phases": args.phases,
              "ramp_frames": args.ramp,
              "seconds": args.seconds, "trackers": results,
              "bench_seconds": time.perf_counter() - begin}
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
