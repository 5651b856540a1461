"""The planner benchmark's tasks: plans for many texts in fixed-size batches, the paper's
text-motion scores of one set of motions, the waypoint-reaching task and planning speed.

- `batched_plans`: one plan per text, each with its own frame count (and waypoint), in
  batches of exactly `batch` texts (the last batch padded by repeating its first entry and
  the padding dropped again), so `Planner.plan` compiles once per (DDIM steps, batch).
- `text_motion_scores`: R-precision top-1/2/3 (pool of 32), FID against the real motions,
  multimodal distance and diversity of one set of evaluator embeddings, one draw of the
  random pools / pairs; `summarise` turns repetitions into 95% intervals.
- Waypoint task: targets uniform in a square around the start (the canonical frame: start at
  the origin facing +x), success = the plan's root (x, y) at a frame within a radius of the
  target. At the final frame this holds by construction (waypoint inpainting pins the last
  25% of the frames to the target and restores them exactly), so the informative frame is
  the last one the planner chose freely (`last_free_frame`): it is near the target only if
  the plan walks there rather than jumping onto the pinned frames. `peak_root_speed` shows
  such jumps too.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from core.data.retarget import FPS
from core.eval.metrics import (
    Interval,
    diversity,
    fid,
    interval,
    multimodal_distance,
    pairwise_distances,
    r_precision,
)
from core.planner.planner import Planner, waypoint_pinned_frames
from core.rotations import heading_angle

WAYPOINT_TEXT = "a person walks forward"
WAYPOINT_HALF_SIDE = 3.0  # [m] targets lie in [-3, 3]^2 around the start: a 6 m x 6 m square
WAYPOINT_RADIUS = 0.5  # [m] success radius around the target
# The planner checkpoint's travel checks (issue 4's tests, scored over many seeds in the bench):
# walking moves the root more than TRAVEL_WALK_MIN in TRAVEL_FRAMES, standing less than
# TRAVEL_STAND_MAX from where it started.
TRAVEL_FRAMES = 180  # 6 s at 30 fps
TRAVEL_WALK_MIN = 1.0  # [m]
TRAVEL_STAND_MAX = 0.3  # [m]
SCORE_NAMES = ("top1", "top2", "top3", "fid", "mm_dist", "diversity")


def batched_plans(planner: Planner, texts: Sequence[str], lengths: Sequence[int],
                  key: jax.Array, *, batch: int, ddim_steps: int, guidance: float,
                  waypoints: np.ndarray | None = None, desc: str = "plan",
                  progress: bool = True, **plan_options: Any) -> list[np.ndarray]:
    """Plans q (lengths[i], 35) for every texts[i], in the canonical frame.

    Batch j of `batch` consecutive texts is planned with key fold_in(key, j); waypoints
    (N, 2) [m], if given, are each text's target; plan_options go to `Planner.plan`. A
    tqdm bar counts texts.
    """
    count = len(texts)
    if len(lengths) != count or (waypoints is not None and len(waypoints) != count):
        raise ValueError("texts, lengths and waypoints must have one entry per text")
    out: list[np.ndarray] = []
    with tqdm(total=count, desc=desc, disable=not progress, dynamic_ncols=True) as bar:
        for j, start in enumerate(range(0, count, batch)):
            rows = list(range(start, min(start + batch, count)))
            rows += [start] * (batch - len(rows))  # pad with the batch's first entry
            plan = planner.plan([texts[i] for i in rows], [int(lengths[i]) for i in rows],
                                jax.random.fold_in(key, j), ddim_steps=ddim_steps,
                                guidance=guidance,
                                waypoint=None if waypoints is None else waypoints[rows],
                                **plan_options)
            real = min(batch, count - start)
            out.extend(np.asarray(plan.q[r, :lengths[start + r]]) for r in range(real))
            bar.update(real)
    return out


def text_motion_scores(text_emb: np.ndarray, motion_emb: np.ndarray, real_emb: np.ndarray,
                       rng: np.random.Generator, diversity_pairs: int = 300) -> dict[str, float]:
    """One repetition of the paper's metrics of motions whose evaluator embeddings are
    motion_emb (N, D), row i for the caption text_emb[i]; real_emb (M, D) is the reference
    set of FID (the real test motions). Keys: `SCORE_NAMES`."""
    precision = r_precision(text_emb, motion_emb, rng)
    return {"top1": precision[1], "top2": precision[2], "top3": precision[3],
            "fid": fid(real_emb, motion_emb),
            "mm_dist": multimodal_distance(text_emb, motion_emb),
            "diversity": diversity(motion_emb, rng, diversity_pairs)}


def summarise(repetitions: Sequence[dict[str, float]]) -> dict[str, Interval]:
    """Each score's mean and 95% interval over repetitions (dicts with the same keys)."""
    return {name: interval([r[name] for r in repetitions]) for name in repetitions[0]}


def waypoint_targets(count: int, rng: np.random.Generator,
                     half_side: float = WAYPOINT_HALF_SIDE) -> np.ndarray:
    """Targets (count, 2) [m] uniform in the square [-half_side, half_side]^2."""
    return rng.uniform(-half_side, half_side, (count, 2)).astype(np.float32)


def last_free_frame(num_frames: int) -> int:
    """The last frame of a waypoint plan of `num_frames` that inpainting does not pin."""
    return num_frames - waypoint_pinned_frames(num_frames) - 1


def waypoint_success(q: np.ndarray, targets: np.ndarray, frame: int = -1,
                     radius: float = WAYPOINT_RADIUS) -> np.ndarray:
    """Per plan q (N, T, 35): whether its root (x, y) at `frame` (default the last) is within
    `radius` [m] of targets (N, 2). Returns (N,) bool."""
    return np.linalg.norm(q[:, frame, :2] - targets, axis=-1) <= radius


def peak_root_speed(q: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Per plan q (N, T, 35), T >= 2: the largest planar root speed between frames [m/s]."""
    step = np.linalg.norm(np.diff(q[:, :, :2], axis=1), axis=-1)
    return step.max(axis=1) * fps


def root_travel(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per plan q (N, T, 35): (net, farthest) planar distance [m] of the root from its first
    frame, at the last frame and at the farthest one; each (N,)."""
    offset = np.linalg.norm(q[:, :, :2] - q[:, :1, :2], axis=-1)
    return offset[:, -1], offset.max(axis=1)


def heading_alignment(q: np.ndarray, first: int, last: int) -> np.ndarray:
    """Per plan q (N, T, 35): cos of the angle between the root's direction of travel and
    its facing (heading), per frame in [first, last) where it moves (> 1 mm per frame).
    1 walks forward, 0 sideways, -1 backwards. Returns the values of all plans, flat."""
    step = np.diff(q[:, first:last + 1, :2], axis=1)
    yaw = np.asarray(heading_angle(q[:, first:last, 3:7]))
    facing = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    length = np.linalg.norm(step, axis=-1)
    moving = length > 1e-3
    return ((step * facing).sum(-1)[moving] / length[moving]).ravel()


def caption_top_k(motion_emb: np.ndarray, caption_emb: np.ndarray,
                  distractor_emb: np.ndarray, rng: np.random.Generator, k: int = 3,
                  pool: int = 32) -> float:
    """R-precision of motions that share one caption: the fraction of motions (N, D) for
    which the caption (D,) ranks in the top k against `pool - 1` distractor captions drawn
    per motion from distractor_emb (M, D), M >= pool - 1 (captions other than this one)."""
    hits = 0
    for i in range(len(motion_emb)):
        others = distractor_emb[rng.choice(len(distractor_emb), pool - 1, replace=False)]
        dist = pairwise_distances(motion_emb[i:i + 1], np.concatenate([caption_emb[None],
                                                                       others]))[0]
        hits += int((dist[1:] < dist[0]).sum()) < k
    return hits / len(motion_emb)


def plan_seconds(planner: Planner, ddim_steps: int, num_frames: int, guidance: float,
                 repeats: int = 3, text: str = WAYPOINT_TEXT) -> dict[str, float]:
    """Wall time of one plan (batch 1) at `ddim_steps`: "seconds", the median of `repeats`
    runs after compilation, and "compile_s", the first call's time less that median."""

    def once(seed: int) -> float:
        start = time.perf_counter()
        planner.plan(text, num_frames, jax.random.PRNGKey(seed), ddim_steps=ddim_steps,
                     guidance=guidance)  # returns NumPy arrays: the work is done
        return time.perf_counter() - start

    first = once(0)
    median = statistics.median(once(1 + k) for k in range(repeats))
    return {"seconds": median, "compile_s": max(first - median, 0.0)}
