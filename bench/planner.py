"""Planner evaluation: `python -m bench.planner [--json] [--quick] [--planner DIR]
[--evaluator DIR]`.

The paper's text-to-motion metrics under the contrastive evaluator (core/eval/): R-precision
top-1/2/3 (each motion against its caption and 31 others), FID against the real motions,
multimodal distance and diversity (300 pairs), for the real test motions and for planner
samples of the test captions (each with its real motion's frame count), at 50 DDIM steps
(the main table) and at 20 and 10; 3 repetitions with 95% intervals, each drawing fresh
planner samples and fresh random pools / pairs. Then the waypoint task (200 targets uniform
in a 6 m x 6 m square around the start, "a person walks forward", 196-frame plans): the
final root within 0.5 m of the target (by construction: the path and the end frames are
inpainted), the peak root speed (jumps), how well the facing follows the direction of
travel, and the evaluator's top-3 R-precision of the plans for their text (against 31 other
test captions) beside that of plans without a waypoint; the paper's sparse inpainting
(start and end frames only) is scored as an ablation at the last frame it leaves free. The
travel checks of the planner's tests over many seeds: 6 s plans of "a person stands still"
(the root's farthest distance from its start) and of "a person walks forward" (net), and
the first planned step after a standing history (a jump there is a teleported target for
the tracker). And
the time of one 196-frame plan (batch 1, with guidance) at 50, 10 and 20 steps. `--quick`
shrinks the counts (stated in the output). Prints tables; with --json the last line is one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from core.checkpoint import load_json
from core.data.corpus import load_corpus
from core.data.library import load_library
from core.eval.benchmark_tasks import (
    SCORE_NAMES,
    TRAVEL_FRAMES,
    TRAVEL_STAND_MAX,
    TRAVEL_WALK_MIN,
    WAYPOINT_HALF_SIDE,
    WAYPOINT_RADIUS,
    WAYPOINT_TEXT,
    batched_plans,
    caption_top_k,
    heading_alignment,
    last_free_frame,
    peak_root_speed,
    plan_seconds,
    root_travel,
    summarise,
    text_motion_scores,
    waypoint_success,
    waypoint_targets,
)
from core.eval.evaluator import Evaluator
from core.eval.metrics import Interval
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.planner.planner import Planner, waypoint_pinned_frames

EVALUATOR_DIR = PLANNER_DIR.parent / "evaluator"
STEPS = (50, 20, 10)  # DDIM step counts scored; the first is the main table's
GUIDANCE = 2.5  # classifier-free guidance scale (Planner.plan's default)
BATCH = 16  # texts per planner call (fixed: one compilation per step count)
PLAN_FRAMES = 196  # frames (6.5 s) of the timed plans and of the waypoint plans
SEED = 0
STAND_TEXT = "a person stands still"
HISTORY_FRAMES = 10  # frames of history before the seam-step plans


def interval_json(value: Interval) -> dict[str, float | list[float]]:
    return {"mean": value.mean, "half_width": value.half_width, "values": list(value.values)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="end with a JSON line")
    parser.add_argument("--quick", action="store_true",
                        help="64 test pairs, 1 repetition, 32 waypoint targets (stated)")
    parser.add_argument("--pairs", type=int, default=None,
                        help="a fixed random subset of this many test pairs (default: all)")
    parser.add_argument("--planner", type=Path, default=PLANNER_DIR)
    parser.add_argument("--evaluator", type=Path, default=EVALUATOR_DIR)
    args = parser.parse_args()
    start = time.perf_counter()
    repetitions, waypoint_count = (1, 32) if args.quick else (3, 200)
    planner = Planner.load(args.planner)
    evaluator = Evaluator.load(args.evaluator, planner.encoder)
    evaluator_info = load_json(args.evaluator / "config.json")
    pairs = load_corpus().split("test")
    subset = 64 if args.quick else args.pairs
    if subset is not None and subset < len(pairs):
        pick = np.random.default_rng(SEED).choice(len(pairs), subset, replace=False)
        pairs = [pairs[i] for i in sorted(pick)]
    captions = [p.caption for p in pairs]
    lengths = [p.num_frames for p in pairs]
    diversity_pairs = min(300, len(pairs))
    print(f"{'QUICK run: ' if args.quick else ''}{len(pairs)} test pairs, {repetitions} "
          f"repetition(s), {waypoint_count} waypoint targets, diversity over "
          f"{diversity_pairs} pairs; planner iteration {planner.info.get('iterations')}, "
          f"evaluator iteration {evaluator_info.get('iterations')}", flush=True)

    speed = {steps: plan_seconds(planner, steps, PLAN_FRAMES, GUIDANCE)
             for steps in (50, 10, 20)}

    text_emb = evaluator.embed_texts(captions)
    real_emb = evaluator.embed_motions([p.q for p in pairs])
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(SEED).spawn(repetitions)]
    real = summarise([text_motion_scores(text_emb, real_emb, real_emb, rng, diversity_pairs)
                      for rng in rngs])
    del real["fid"]  # the real motions against themselves: 0 by construction
    key = jax.random.PRNGKey(SEED)
    planned: dict[int, dict[str, Interval]] = {}
    for steps in STEPS:
        scores = []
        for rep, rng in enumerate(rngs):
            plans = batched_plans(planner, captions, lengths,
                                  jax.random.fold_in(jax.random.fold_in(key, steps), rep),
                                  batch=BATCH, ddim_steps=steps, guidance=GUIDANCE,
                                  desc=f"DDIM {steps}, repetition {rep + 1}/{repetitions}")
            scores.append(text_motion_scores(text_emb, evaluator.embed_motions(plans),
                                             real_emb, rng, diversity_pairs))
        planned[steps] = summarise(scores)

    targets = waypoint_targets(waypoint_count, np.random.default_rng(SEED + 1))
    waypoint_plans, sparse_plans = (np.stack(batched_plans(
        planner, [WAYPOINT_TEXT] * waypoint_count, [PLAN_FRAMES] * waypoint_count,
        jax.random.fold_in(key, 1), batch=BATCH, ddim_steps=STEPS[0], guidance=GUIDANCE,
        waypoints=targets, desc=desc, waypoint_path=path))
        for desc, path in (("waypoints", True), ("waypoints, sparse", False)))
    free_walks = batched_plans(planner, [WAYPOINT_TEXT] * waypoint_count,
                               [PLAN_FRAMES] * waypoint_count, jax.random.fold_in(key, 2),
                               batch=BATCH, ddim_steps=STEPS[0], guidance=GUIDANCE,
                               desc="walks, no waypoint")
    free_frame = last_free_frame(PLAN_FRAMES)
    pinned = waypoint_pinned_frames(PLAN_FRAMES)
    walk_emb = evaluator.embed_texts([WAYPOINT_TEXT])[0]
    distractors = text_emb[[c.strip(". ").lower() != WAYPOINT_TEXT for c in captions]]
    rank_rng = np.random.default_rng(SEED + 2)
    waypoint = {
        "success": waypoint_success(waypoint_plans, targets).mean(),
        "peak_speed": peak_root_speed(waypoint_plans),
        "alignment": heading_alignment(waypoint_plans, pinned, PLAN_FRAMES - pinned),
        "top3": caption_top_k(evaluator.embed_motions(list(waypoint_plans)), walk_emb,
                              distractors, rank_rng),
        "free_top3": caption_top_k(evaluator.embed_motions(free_walks), walk_emb,
                                   distractors, rank_rng),
        "sparse_success": waypoint_success(sparse_plans, targets, free_frame).mean(),
        "sparse_peak_speed": peak_root_speed(sparse_plans),
    }

    travel, seam = {}, {}
    # As the live loop plans: after frames the character has already played (here standing).
    history = np.repeat(load_library().motion("getup_facedown").q[-1:], HISTORY_FRAMES, axis=0)
    for name, text in (("stand", STAND_TEXT), ("walk", WAYPOINT_TEXT)):
        plans = np.stack(batched_plans(
            planner, [text] * waypoint_count, [TRAVEL_FRAMES] * waypoint_count,
            jax.random.fold_in(key, 3), batch=BATCH, ddim_steps=STEPS[0], guidance=GUIDANCE,
            desc=f"{name}, {TRAVEL_FRAMES} frames"))
        travel[name] = dict(zip(("net", "farthest"), root_travel(plans), strict=True))
        continued = np.stack(batched_plans(
            planner, [text] * waypoint_count, [TRAVEL_FRAMES] * waypoint_count,
            jax.random.fold_in(key, 4), batch=BATCH, ddim_steps=STEPS[0], guidance=GUIDANCE,
            desc=f"{name} after a history", history=history))
        seam[name] = np.linalg.norm(continued[:, HISTORY_FRAMES, :2]
                                    - continued[:, HISTORY_FRAMES - 1, :2], axis=-1)
    stand_far, walk_net = travel["stand"]["farthest"], travel["walk"]["net"]

    main_scores = planned[STEPS[0]]
    print(f"\ntext-motion metrics, test split ({len(pairs)} pairs), mean ± 95% over "
          f"{repetitions} repetition(s); planner: DDIM {STEPS[0]} steps, guidance {GUIDANCE}")
    print(f"{'':16s}" + "".join(f"{name:>17s}" for name in SCORE_NAMES))
    for name, scores in [("real", real)] + [(f"planner DDIM {s}", planned[s]) for s in STEPS]:
        print(f"{name:16s}" + "".join(f"{scores.get(n, '-')!s:>17s}" for n in SCORE_NAMES))
    timed = f"plan s ({PLAN_FRAMES} f, batch 1)"
    print(f"\n{'DDIM steps':>10s} {timed:>24s} {'compile s':>10s}")
    for steps in sorted(speed):
        print(f"{steps:10d} {speed[steps]['seconds']:24.3f} {speed[steps]['compile_s']:10.1f}")
    print(f"\nwaypoint task ({waypoint_count} targets in a {2 * WAYPOINT_HALF_SIDE:g} m square, "
          f"'{WAYPOINT_TEXT}', {PLAN_FRAMES} frames, DDIM {STEPS[0]}):\n"
          f"  final root within {WAYPOINT_RADIUS} m of the target: {waypoint['success']:.3f} "
          "(the end frames are pinned to it)\n"
          f"  peak root speed: median {np.median(waypoint['peak_speed']):.2f} m/s, max "
          f"{waypoint['peak_speed'].max():.2f} m/s\n"
          f"  travel vs facing (cos): median {np.median(waypoint['alignment']):.2f}, 10th "
          f"percentile {np.percentile(waypoint['alignment'], 10):.2f}\n"
          f"  evaluator top-3 for '{WAYPOINT_TEXT}': {waypoint['top3']:.3f} (plans without a "
          f"waypoint: {waypoint['free_top3']:.3f})\n"
          f"  sparse inpainting (the paper's start and end frames only): within "
          f"{WAYPOINT_RADIUS} m at frame {free_frame}, the last one not pinned: "
          f"{waypoint['sparse_success']:.3f}; peak root speed median "
          f"{np.median(waypoint['sparse_peak_speed']):.2f} m/s")
    print(f"\ntravel in {TRAVEL_FRAMES} frames ({waypoint_count} plans each, DDIM {STEPS[0]}):\n"
          f"  '{STAND_TEXT}': farthest from the start median {np.median(stand_far):.2f} m, "
          f"max {stand_far.max():.2f} m; under {TRAVEL_STAND_MAX} m: "
          f"{(stand_far < TRAVEL_STAND_MAX).mean():.3f}\n"
          f"  '{WAYPOINT_TEXT}': net median {np.median(walk_net):.2f} m, min "
          f"{walk_net.min():.2f} m; over {TRAVEL_WALK_MIN} m: "
          f"{(walk_net > TRAVEL_WALK_MIN).mean():.3f}\n"
          f"  first planned step after a {HISTORY_FRAMES}-frame standing history: "
          + ", ".join(f"'{text}' median {np.median(seam[name]):.3f} m, max "
                      f"{seam[name].max():.3f} m"
                      for name, text in (("stand", STAND_TEXT), ("walk", WAYPOINT_TEXT))))

    result = {
        "r_precision_real": {k: real[k].mean for k in ("top1", "top2", "top3")},
        "r_precision_planner": {k: main_scores[k].mean for k in ("top1", "top2", "top3")},
        "fid_planner": main_scores["fid"].mean,
        "mm_dist_real": real["mm_dist"].mean,
        "mm_dist_planner": main_scores["mm_dist"].mean,
        "diversity_real": real["diversity"].mean,
        "diversity_planner": main_scores["diversity"].mean,
        # Final planned root within 0.5 m: it holds by construction (the path and the end
        # frames are pinned); the other waypoint figures say whether the plan gets there
        # as a walk (no jumps, facing the way it goes, still matching the text).
        "waypoint_plan_success": float(waypoint["success"]),
        "waypoint_peak_root_speed_median_mps": float(np.median(waypoint["peak_speed"])),
        "waypoint_peak_root_speed_max_mps": float(waypoint["peak_speed"].max()),
        "waypoint_heading_alignment_median": float(np.median(waypoint["alignment"])),
        "waypoint_text_top3": waypoint["top3"],
        "free_walk_text_top3": waypoint["free_top3"],
        "waypoint_sparse_success_last_free_frame": float(waypoint["sparse_success"]),
        "waypoint_sparse_peak_root_speed_median_mps": float(
            np.median(waypoint["sparse_peak_speed"])),
        "waypoint_last_free_frame": free_frame,
        "waypoint_frames": PLAN_FRAMES,
        "stand_farthest_median_m": float(np.median(stand_far)),
        "stand_farthest_max_m": float(stand_far.max()),
        "stand_within_0_3_m": float((stand_far < TRAVEL_STAND_MAX).mean()),
        "walk_net_median_m": float(np.median(walk_net)),
        "walk_over_1_m": float((walk_net > TRAVEL_WALK_MIN).mean()),
        "history_seam_step_m": {name: {"median": float(np.median(v)), "max": float(v.max())}
                                for name, v in seam.items()},
        **{f"plan_seconds_{s}_steps": speed[s]["seconds"] for s in sorted(speed)},
        "compile_s": {str(s): speed[s]["compile_s"] for s in sorted(speed)},
        "ddim_steps": STEPS[0],
        "guidance_scale": GUIDANCE,
        "planner_by_steps": {str(s): {"r_precision_top3": planned[s]["top3"].mean,
                                      "fid": planned[s]["fid"].mean} for s in STEPS},
        "intervals": {"real": {n: interval_json(v) for n, v in real.items()},
                      **{f"planner_{s}_steps": {n: interval_json(v)
                                                for n, v in planned[s].items()}
                         for s in STEPS}},
        "counts": {"test_pairs": len(pairs), "repetitions": repetitions,
                   "r_precision_pool": 32, "diversity_pairs": diversity_pairs,
                   "waypoint_targets": waypoint_count, "batch": BATCH},
        "planner_iterations": planner.info.get("iterations"),
        "evaluator_iterations": evaluator_info.get("iterations"),
        "quick": args.quick,
        "bench_seconds": time.perf_counter() - start,
    }
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
