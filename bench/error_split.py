"""Where a tracker's error is: the body as a whole, or its pose. `python -m bench.error_split`

    .venv/bin/python -m bench.error_split [--tracker DIR] [--clips walk walker_forward ...]
        [--seconds 10] [--json]

Each clip (default: the 6 walking clips, as captured) is tracked for 10 s (`--seconds`) from
its first frame, as in bench.tracker (`--seconds 2 --clips walk`: the fast test of
tests/test_tracker_checkpoint.py), and the mean body-position error is split into the pelvis's
offset from the reference across the floor (and its mean to the side, y) and the error of
the pose about the pelvis (every link relative to its pelvis, sim against reference). Prints
a table; with --json the last line is {"tracker": DIR, "clips": {name: {...}}}. Results:
docs/tracker.md, sessions 37-39.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from core.data.library import load_library
from core.sim.falls import body_error
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import LOCOMOTION, make_rollout, reference


def split(pos: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Error terms [m] of simulated link positions `pos` against `ref`, both (T, 13, 3)."""
    pelvis = pos[:, 0] - ref[:, 0]  # (T, 3)
    pose = np.linalg.norm((pos - pos[:, :1]) - (ref - ref[:, :1]), axis=-1).mean(-1)
    error = body_error(pos, ref)
    return {"mean_error_m": float(error.mean()),
            "pelvis_offset_xy_m": float(np.linalg.norm(pelvis[:, :2], axis=-1).mean()),
            "pelvis_offset_y_mean_m": float(pelvis[:, 1].mean()),
            "pose_error_m": float(pose.mean()),
            "per_second_m": [float(error[i:i + 30].mean()) for i in range(0, len(error), 30)]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--clips", nargs="+", default=[c for c in LOCOMOTION if c != "run"])
    parser.add_argument("--seconds", type=float, default=10.0, help="tracked time [s]")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    tracker, library = load_tracker(args.tracker), load_library()
    rollout = make_rollout(tracker, None)
    frames = round(args.seconds * 30) + 1  # at 30 fps, after the first frame
    results = {}
    for name in tqdm(args.clips, desc="clips"):
        (q, qd, target), _ = reference(library, name, frames)
        pos = np.asarray(rollout(q[0], qd[0], target, jax.random.PRNGKey(0)))
        results[name] = split(pos, np.asarray(target.links.pos[1:]))
    print(f"{'clip':<22}{'error':>8}{'pelvis xy':>11}{'pelvis y':>10}{'pose':>8}  [m]")
    for name, r in results.items():
        print(f"{name:<22}{r['mean_error_m']:8.3f}{r['pelvis_offset_xy_m']:11.3f}"
              f"{r['pelvis_offset_y_mean_m']:10.3f}{r['pose_error_m']:8.3f}")
    if args.json:
        print(json.dumps({"tracker": str(args.tracker), "clips": results}))


if __name__ == "__main__":
    main()
