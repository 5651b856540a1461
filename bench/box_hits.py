"""Where the evaluation's boxes hit the character, and which hits it falls after.

    .venv/bin/python -m bench.box_hits [--tracker DIR] [--clips walk ...] [--runs 10]
        [--cpu-cores 0] [--json]

Tracks each clip with boxes thrown, as `bench.tracker` does (seeds 1000, 1001, ...), and
records the box. A hit is the first step after a throw at which the box's velocity jumps
while its centre is near the humanoid and off the floor (`core.sim.perturbation.box_hits_body`);
it is put on the link whose origin is nearest the box's centre (a box at the pelvis's height
is nearer a hip, the thigh's origin, than the pelvis's origin), with the box's change of momentum in
that step and its height above the pelvis (hits on a fallen character are counted too).
Prints, per link with both sides pooled, how many hits, how many were followed by a fall
within `FALL_WINDOW_S`, the median impulse and height; how many runs fall after their first
hit came from the front (bearing under 90 degrees, `bearing`), from behind, or with no hit;
then, per run that fell, how the fall came (`fall_story`: when the body went astray of the
reference for good, the last hit before that, the lowest a foot's origin went, and the steps
at which the floor threw the pelvis up). With --json the last line is {"hits": [...],
"per_link": {...}, "weights": {link: share}, "falls": [...], "by_first_hit": {"front" |
"behind" | "none": {"runs", "falls"}}} (the weights are what
`core.sim.perturbation.BOX_HIT_LINKS` was set from, docs/tracker.md session 32; the falls'
stories are session 41's, the bearings session 45's).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from core.character.mjcf import PROJECTILE_MASS
from core.character.skeleton import SKELETON
from core.cpu_cores import add_cpu_cores_option, parse_cores, pin_to_cores
from core.data.library import load_library
from core.sim.falls import body_error, has_fallen
from core.sim.perturbation import PerturbationConfig, box_hits_body
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import EVAL_SECONDS, make_rollout, reference

FALL_WINDOW_S = 1.5  # [s] a fall this soon after a hit is counted as following it
BASE_CLIPS = ("walk", "walker_forward", "walker_turn_left0", "walker_turn_right1")
ASTRAY_M = 0.1  # [m] a body error above this, held until the fall, is astray for good
# [m/s] the pelvis's upward velocity rising this much in one control step is a throw by the
# floor: a foot sunk into the floor pushed out hard (docs/physics.md, session 41)
LAUNCH_M_S = 2.0
FEET = (SKELETON.index("left_foot"), SKELETON.index("right_foot"))
THIGHS = (SKELETON.index("left_thigh"), SKELETON.index("right_thigh"))


def bearing(pos: np.ndarray, box_vel: np.ndarray) -> float:
    """[deg] where a box moving at `box_vel` (3,) [m/s] comes from, seen by a body with link
    positions (13, 3) [m]: 0 straight ahead, 90 from a side, 180 from straight behind. The
    body faces the horizontal perpendicular of its hips (left thigh minus right), turned
    to the front."""
    left = pos[THIGHS[0], :2] - pos[THIGHS[1], :2]
    facing = np.array([left[1], -left[0]])
    source = -box_vel[:2]
    cosine = facing @ source / (np.linalg.norm(facing) * np.linalg.norm(source) + 1e-12)
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def first_hits(pos: np.ndarray, box: np.ndarray, box_vel: np.ndarray, period: int
               ) -> list[tuple[int, int, float, float, float]]:
    """(step, link, impulse [N s], height above the pelvis [m], bearing [deg]) of the first
    hit after each throw, from one rollout's link positions (T, 13, 3), box positions (T, 3)
    and box velocities (T, 3); throws come every `period` steps. The bearing is the box's
    (`bearing`) in the step before the hit."""
    jump = np.linalg.norm(np.diff(box_vel, axis=0), axis=1)  # jump[t - 1]: into step t
    hits, seen = [], set()
    for t in range(1, len(box)):
        if t // period in seen or not box_hits_body(box[t], box_vel[t], box_vel[t - 1], pos[t]):
            continue
        distance = np.linalg.norm(pos[t] - box[t], axis=1)
        seen.add(t // period)
        hits.append((t, int(np.argmin(distance)), float(PROJECTILE_MASS * jump[t - 1]),
                     float(box[t, 2] - pos[t, 0, 2]), bearing(pos[t - 1], box_vel[t - 1])))
    return hits


def fall_story(pos: np.ndarray, error: np.ndarray, fall: int, hit_steps: list[int],
               control_hz: float) -> dict[str, float | list[float] | None]:
    """How a run fell at step `fall`, from its link positions (T, 13, 3) [m], body errors
    (T,) [m] and hit steps: `astray_s` the start of the stretch of errors above `ASTRAY_M`
    that ends in the fall, `last_hit_s` the latest hit by then (None if none),
    `lowest_foot_m` the lowest a foot's origin went before the fall (it stands at 0.05 m),
    `launches_s` the steps before the fall at which the pelvis was thrown up (all [s])."""
    below = np.flatnonzero(error[:fall] <= ASTRAY_M)
    astray = int(below[-1]) + 1 if len(below) else 0
    hits = [t for t in hit_steps if t <= astray]
    vertical = np.diff(pos[: fall + 1, 0, 2]) * control_hz  # into step t + 1 [m/s]
    launches = np.flatnonzero(np.diff(vertical) > LAUNCH_M_S) + 2
    return {"fall_s": fall / control_hz, "astray_s": astray / control_hz,
            "last_hit_s": hits[-1] / control_hz if hits else None,
            "lowest_foot_m": float(pos[: fall + 1, list(FEET), 2].min()),
            "launches_s": [float(t / control_hz) for t in launches]}


def side_pooled(link: int) -> str:
    return SKELETON.names[link].removeprefix("left_").removeprefix("right_")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--clips", nargs="+", default=list(BASE_CLIPS))
    parser.add_argument("--runs", type=int, default=10, help="runs with boxes per clip")
    parser.add_argument("--json", action="store_true")
    add_cpu_cores_option(parser)
    args = parser.parse_args()
    pin_to_cores(parse_cores(args.cpu_cores))
    start = time.perf_counter()
    tracker = load_tracker(args.tracker)
    perturbation = PerturbationConfig()
    rollout = make_rollout(tracker, perturbation, record_box=True)
    period = round(perturbation.interval_s * tracker.sim_config.control_hz)
    fall_window = round(FALL_WINDOW_S * tracker.sim_config.control_hz)
    library = load_library()
    frames = round(EVAL_SECONDS * tracker.sim_config.control_hz) + 1
    hits, falls = [], []
    by_first_hit = {side: {"runs": 0, "falls": 0} for side in ("front", "behind", "none")}
    for clip, seed in tqdm([(c, 1000 + k) for c in args.clips for k in range(args.runs)],
                           desc="runs with boxes"):
        (q, qd, ref), _ = reference(library, clip, frames)
        pos, box, box_vel = map(np.asarray, rollout(q[0], qd[0], ref, jax.random.PRNGKey(seed)))
        ref_pos = np.asarray(ref.links.pos[1:])
        fallen = np.asarray(has_fallen(pos, ref_pos))
        fall = int(np.argmax(fallen)) if fallen.any() else None
        run_hits = first_hits(pos, box, box_vel, period)
        for t, link, impulse, height, angle in run_hits:
            hits.append({"clip": clip, "seed": seed, "step": t, "link": SKELETON.names[link],
                         "impulse_n_s": impulse, "height_m": height, "bearing_deg": angle,
                         "fall_follows": fall is not None and t <= fall < t + fall_window})
        first = ("none" if not run_hits else "front" if run_hits[0][4] < 90 else "behind")
        by_first_hit[first]["runs"] += 1
        by_first_hit[first]["falls"] += fall is not None
        if fall is not None:
            story = fall_story(pos, body_error(pos, ref_pos), fall,
                               [t for t, *_ in run_hits], tracker.sim_config.control_hz)
            falls.append({"clip": clip, "seed": seed, **story})
    groups = defaultdict(list)
    for hit in hits:
        groups[side_pooled(SKELETON.names.index(hit["link"]))].append(hit)
    per_link = {name: {"hits": len(group),
                       "falls_following": sum(h["fall_follows"] for h in group),
                       "median_impulse_n_s": float(np.median([h["impulse_n_s"] for h in group])),
                       "median_height_m": float(np.median([h["height_m"] for h in group]))}
                for name, group in sorted(groups.items(), key=lambda kv: -len(kv[1]))}
    print(f"{len(hits)} hits over {len(args.clips) * args.runs} runs "
          f"({time.perf_counter() - start:.0f} s)")
    for name, row in per_link.items():
        print(f"{name:10s} hits {row['hits']:3d}  falls within {FALL_WINDOW_S:g} s "
              f"{row['falls_following']:3d}  impulse {row['median_impulse_n_s']:.1f} N s  "
              f"height above the pelvis {row['median_height_m']:+.2f} m")
    print("the run's first hit from " + "; ".join(
        f"{side}: {row['falls']} of {row['runs']} runs fall" for side, row in by_first_hit.items()))
    for run in falls:
        hit = "none" if run["last_hit_s"] is None else f"{run['last_hit_s']:.2f} s"
        throws = ", ".join(f"{t:.2f}" for t in run["launches_s"])
        print(f"{run['clip']:20s} seed {run['seed']}: fell at {run['fall_s']:.2f} s, astray "
              f"from {run['astray_s']:.2f} s (last hit {hit}), lowest foot "
              f"{run['lowest_foot_m']:+.3f} m, "
              + (f"thrown up at {throws} s" if throws else "never thrown up"))
    if args.json:
        weights = {name: len(group) / len(hits) for name, group in groups.items()}
        print(json.dumps({"hits": hits, "per_link": per_link, "weights": weights,
                          "tracker": str(args.tracker), "clips": args.clips,
                          "runs": args.runs, "falls": falls, "by_first_hit": by_first_hit,
                          "bench_seconds": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
