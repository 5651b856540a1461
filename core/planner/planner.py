"""The trained planner: text (+ history, + waypoint) -> kinematic plan q (T, 35) at 30 fps.

    planner = Planner.load()                        # checkpoints/planner, files alone
    plan = planner.plan("a person walks forward", 150, jax.random.PRNGKey(0))
    plan.q                                          # (150, 35) in the canonical frame
    plan.in_world()                                 # placed where the history was (if any)

Sampling is DDIM (eta 0, InsActor's sampler) with classifier-free guidance, over the whole
padded sequence of `max_frames` so that every length shares one compilation: one jit per
(DDIM steps, batch size); lengths, guidance scale, history and waypoint are traced inputs.
Conditioning by inpainting (`core.planner.sampling.Inpainting`, Diffuser-style):
- history: the first k frames of q, every feature, canonicalised by their first frame; the
  plan comes back in that canonical frame and `Plan.frame` maps it back;
- waypoint (x, y) [m] in the canonical frame: the root x, y (features 0:2) of the last 25%
  of the frames is the target and, without a history, that of the first 25% the start (0, 0),
  as in the paper (REFERENCE.md); in between, the root x, y follows the straight line from
  the start (or the history's last frame) to the target at constant speed, and the heading
  is guided to face along it; the body follows the instruction (`inpainting_targets`).
Known entries are restored exactly at the end, in raw feature units, so the waypoint frames'
root x, y equal the target and the history frames equal the history.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from core.checkpoint import load_json, load_tensors
from core.easing import smoothstep
from core.planner.features import (
    FEATURE_SIZE,
    FEATURES_VERSION,
    HEADING,
    ROOT_XY,
    CanonicalFrame,
    FeatureStats,
    align_hinges,
    canonicalize,
    decode_root,
    encode_root,
    encode_root_known,
    features_from_q,
    q_from_features,
)
from core.planner.model import Denoiser, DenoiserConfig
from core.planner.sampling import Inpainting, classifier_free_guidance, ddim_sample
from core.planner.schedule import Schedule, ScheduleConfig
from core.text.encoder import TextEncoder

DEFAULT_DIR = Path(__file__).resolve().parents[2] / "checkpoints" / "planner"
# Fraction of the frames pinned to the start / the target by waypoint inpainting (paper).
WAYPOINT_FRACTION = 0.25
# Waypoint plans guide the heading along the path while the training step t >= this
# fraction of the schedule, then leave it to the network (`inpainting_targets`).
HEADING_GUIDE_RELEASE = 0.05
# Classifier-free guidance scale of the root x, y and heading in waypoint plans
# (`guidance_scales`): 0, the text-free prediction.
WAYPOINT_PATH_GUIDANCE = 0.0


def encode_texts(encoder: TextEncoder, texts: Sequence[str],
                 length: int) -> tuple[np.ndarray, np.ndarray]:
    """Frozen MiniLM token features (B, length, 384) float32 and mask (B, length) bool.

    Texts longer than `length` tokens are encoded whole (so every token sees the full
    sentence) and then cut to `length`, losing their tail: the planner was trained on
    captions of at most `length` tokens. Longer texts are padded to a multiple of 64 tokens
    first, so the encoder compiles few shapes.
    """
    longest = encoder.tokenizer(texts).input_ids.shape[1]
    padded = length if longest <= length else min(256, 64 * math.ceil(longest / 64))
    features, mask = encoder.encode_tokens(texts, length=padded)
    return (np.asarray(features[:, :length], np.float32), np.asarray(mask[:, :length], bool))


@dataclass(frozen=True)
class Plan:
    """A sampled plan. q (T, 35) or (B, T, 35) [m, rad] in the canonical frame."""

    q: np.ndarray
    features: np.ndarray  # (..., T, F) raw (denormalised) planner features of q
    frame: CanonicalFrame  # canonical -> the frame the history was given in (identity: none)
    history: np.ndarray | None  # (..., k, 35) the history as given, or None

    def in_world(self) -> np.ndarray:
        """q in the history's frame, its first k frames exactly the given history."""
        world = np.asarray(self.frame.to_world(self.q))
        if self.history is not None:
            world[..., : self.history.shape[-2], :] = self.history
        return world


def place_in_world(q: np.ndarray, root_pos: np.ndarray, root_quat: np.ndarray) -> np.ndarray:
    """A canonical plan q (..., T, 35) started from the world root pose root_pos (..., 3) [m]
    (z ignored: heights are absolute), root_quat (..., 4) wxyz (only its heading is used)."""
    return np.asarray(CanonicalFrame.from_root(np.asarray(root_pos), np.asarray(root_quat))
                      .to_world(np.asarray(q)))


class Planner:
    """A denoiser with its schedule, feature statistics and text encoder, ready to sample."""

    def __init__(self, config: DenoiserConfig, schedule_config: ScheduleConfig, params: Any,
                 stats: FeatureStats, encoder: TextEncoder | None = None,
                 info: dict[str, Any] | None = None, root_encoding: str = "steps") -> None:
        """root_encoding: how the network carries the root x, y (`encode_root`); `stats`
        are of features in that encoding."""
        self.config = config
        self.root_encoding = root_encoding
        self.schedule = Schedule.from_config(schedule_config)
        self.params = params
        self.stats = stats
        self.encoder = encoder or TextEncoder()
        self.info = info or {}
        self.model = Denoiser(config)

    @classmethod
    def load(cls, directory: Path = DEFAULT_DIR, encoder: TextEncoder | None = None) -> Planner:
        """Rebuild from `directory`/config.json and params.safetensors alone."""
        if not (directory / "params.safetensors").exists():
            raise FileNotFoundError(f"no planner checkpoint in {directory}: train one with "
                                    "`.venv/bin/python -m core.planner.train --export "
                                    "checkpoints/planner`")
        info = load_json(directory / "config.json")
        if info["features"]["version"] != FEATURES_VERSION:
            raise ValueError(f"{directory}: features version {info['features']['version']}, "
                             f"this code reads {FEATURES_VERSION}")
        tensors = load_tensors(directory / "params.safetensors")
        params = jax.tree_util.tree_map(jnp.asarray, {"params": tensors["params"]})
        return cls(DenoiserConfig(**info["model"]), ScheduleConfig(**info["schedule"]), params,
                   FeatureStats.from_tensors(tensors["feature_stats"]), encoder, info,
                   info["features"]["root_encoding"])

    def warm_up(self, ddim_steps: int = 50, batch: int = 1) -> float:
        """Compile `plan` for this step count and batch size; returns the seconds it took."""
        start = time.perf_counter()
        self.plan(["a person stands still"] * batch, self.config.max_frames,
                  jax.random.PRNGKey(0), ddim_steps=ddim_steps)
        return time.perf_counter() - start

    def plan(self, texts: str | Sequence[str], num_frames: int | Sequence[int], key: jax.Array,
             *, ddim_steps: int = 50, guidance: float = 2.5, history: np.ndarray | None = None,
             waypoint: np.ndarray | Sequence[float] | None = None,
             heading_guide: float = HEADING_GUIDE_RELEASE, waypoint_path: bool = True,
             path_ease: int = 0) -> Plan:
        """Sample plans of `num_frames` frames (1..max_frames) for one text or a list (B).

        num_frames: one length, or for a list of texts one per text (B,): each row is then
        sampled with its own frame mask and q comes back padded to the longest, row i valid
        for its first num_frames[i] frames (the rest is the sampler's padding, meaningless).
        history: (k, 35) or (B, k, 35) q in any frame, 1 <= k < num_frames; waypoint: (2,) or
        (B, 2) [m] in the canonical frame (that of the history's first frame, if any);
        heading_guide: with a waypoint, the fraction of the schedule (0: none) during which
        the heading is guided to face along the path to it (`inpainting_targets`);
        waypoint_path: False inpaints only the paper's start and end frames (an ablation:
        our planner then jumps onto the end frames, docs/planner.md);
        path_ease: frames over which the waypoint path eases from the history's pace to its
        cruise and to rest at the target (0: constant pace; `path_steps`).
        Returns a Plan with q (num_frames, 35), or (B, max(num_frames), 35) for a list of texts.
        """
        single = isinstance(texts, str)
        texts = [texts] if single else list(texts)
        batch, frames = len(texts), self.config.max_frames
        if not texts:
            raise ValueError("need at least one text")
        if single and np.ndim(num_frames) != 0:
            raise ValueError("one text takes one num_frames")
        lengths = np.broadcast_to(np.asarray(num_frames, int), (batch,))
        if lengths.min() < 1 or lengths.max() > frames:
            raise ValueError(f"num_frames must be in [1, {frames}], got {num_frames}")
        tokens, token_mask = encode_texts(self.encoder, texts, self.config.text_tokens)
        known, raw, frame, hist, release = inpainting_targets(
            batch, frames, lengths, history, waypoint,
            round(heading_guide * self.schedule.num_steps), waypoint_path, path_ease)
        frame_mask = np.arange(frames)[None] < lengths[:, None]
        q, features = _sample(self.model, self.schedule, self.params, self.stats.mean,
                              self.stats.std, jnp.asarray(tokens), jnp.asarray(token_mask),
                              jnp.asarray(frame_mask), jnp.asarray(known), jnp.asarray(raw),
                              jnp.asarray(release), key,
                              jnp.asarray(guidance_scales(batch, guidance, waypoint)),
                              root_encoding=self.root_encoding, num_steps=ddim_steps)
        q = np.asarray(q)[:, :lengths.max()]
        features = np.asarray(features)[:, :lengths.max()]
        if hist is not None:
            k = hist.shape[1]
            canonical = np.asarray(frame.to_canonical(hist), np.float32)
            # The plan's angles continue the history's branch (no 2 pi jump after frame k).
            rest = align_hinges(q[:, k - 1:], canonical[:, k - 1])
            q = np.concatenate([canonical, rest[:, 1:]], axis=1)
        if single:
            q, features = q[0], features[0]
            if hist is not None:  # the identity frame has no batch axis
                frame = jax.tree_util.tree_map(lambda a: a[0], frame)
                hist = hist[0]
        return Plan(q, features, frame, hist)


def guidance_scales(batch: int, guidance: float, waypoint: Any) -> np.ndarray:
    """(B, 1, F) classifier-free guidance scale per feature: `guidance` everywhere, except
    that with a waypoint the root x, y and heading take the text-free prediction (scale 0).

    Why: the text branch has learnt where its motion goes in the canonical frame ("walks
    forward" heads for +x) and guidance amplifies that pull against the inpainted path: at
    t = 19 the text-free prediction of the root follows it to 0.06 m, the text one is
    0.9 m off, the guided one 2.1 m (measured on a path to (0, 3) m). Body features are
    heading-relative, so the instruction still sets how the body moves along the path.
    """
    scales = np.full((batch, 1, FEATURE_SIZE), guidance, np.float32)
    if waypoint is not None:
        scales[..., ROOT_XY] = WAYPOINT_PATH_GUIDANCE
        scales[..., HEADING] = WAYPOINT_PATH_GUIDANCE
    return scales


def path_steps(intervals: int, distance: float, start_pace: float, ease: int) -> np.ndarray:
    """Distance [m] covered in each of `intervals` frame steps of a waypoint path of
    `distance` [m]: from start_pace [m per frame] (the history's) easing to a cruise pace
    over the first `ease` frames and to rest over the last `ease` (smoothstep ramps, each at
    most half the path), the cruise set so that the steps add up to the distance; ease 0:
    one constant pace. Why: a constant pace starts a plan from standing at full walking
    speed (1.2 m/s) in its first frame. Eased over 15 frames, the committed tracker follows
    plans from standing closer (0.45 m of error over their first 2 s instead of 0.61 m) but
    falls as soon, so the actor leaves it off (docs/tracker.md, session 15)."""
    if ease <= 0 or distance <= 0.0:
        return np.full(intervals, distance / intervals)
    t = np.arange(intervals) + 0.5  # the middle of each step [frames]
    ramp = min(float(ease), intervals / 2.0)
    up, down = smoothstep(t / ramp), smoothstep((intervals - t) / ramp)
    fading = (1.0 - up) * down * start_pace  # the history's pace, handing over to the cruise
    shape = up * down
    cruise = max((distance - fading.sum()) / shape.sum(), 0.0)
    steps = fading + cruise * shape
    return steps * (distance / steps.sum())


def waypoint_pinned_frames(num_frames: int) -> int:
    """Frames of a plan of `num_frames` whose root x, y waypoint inpainting pins, at the end
    to the target (and, without a history, as many at the start to the origin)."""
    return max(1, math.ceil(WAYPOINT_FRACTION * num_frames))


def inpainting_targets(batch: int, frames: int, num_frames: int | np.ndarray,
                       history: np.ndarray | None,
                       waypoint: np.ndarray | Sequence[float] | None, heading_release: int = 0,
                       path: bool = True, path_ease: int = 0):
    """What `Planner.plan` inpaints for plans of num_frames (one, or (B,) one per row):
    known (B, T, F) bool, their raw feature values (B, T, F), the canonical frame (batched
    when there is a history, else the identity), the history (B, k, 35) float64 as given
    (or None) and release (B, T, F) int32, 0 on the hard entries (`Inpainting.release`).

    With a waypoint (and `path`), the root x, y of the frames between the start (the origin,
    or the history's last frame) and the pinned target frames is pinned too, on the straight line
    at constant speed (path_ease 0) or with the pace of `path_steps` (path_ease > 0: from the
    history's pace to a cruise and to rest at the target, easing over path_ease frames), and
    (heading_release > 0) their heading is guided to face along it until step
    heading_release. Why the path: the paper's start and end keyframes alone are
    too sparse a signal for our planner. It largely ignores noisy root entries (their std
    is 1.8 m, so even at t = 50 the noise is 0.3 m) and its text branch has learnt where a
    motion goes ("walks forward" heads for +x), so plans stayed on their own course and
    jumped onto the pinned frames: 0 of 200 within 0.5 m one frame before them, median
    peak root speed 94 m/s (docs/planner.md; GMD, Karunratanakul et al. 2023, reports the
    same of sparse root keyframes). With the path the plan walks to the target.
    """
    lengths = np.broadcast_to(np.asarray(num_frames, int), (batch,))
    known = np.zeros((batch, frames, FEATURE_SIZE), bool)
    raw = np.zeros((batch, frames, FEATURE_SIZE), np.float32)
    release = np.zeros((batch, frames, FEATURE_SIZE), np.int32)
    frame, hist = CanonicalFrame.identity(), None
    if history is not None:
        hist = np.broadcast_to(np.asarray(history, np.float64), (batch, *np.shape(history)[-2:]))
        k = hist.shape[1]
        if not 1 <= k < lengths.min():
            raise ValueError(f"history length must be in [1, {lengths.min()}), got {k}")
        if not np.all(np.isfinite(hist)):
            raise ValueError("history has non-finite values")
        canonical, frame = canonicalize(hist)
        known[:, :k] = True
        raw[:, :k] = features_from_q(canonical)
    if waypoint is not None:
        target = np.broadcast_to(np.asarray(waypoint, np.float32), (batch, 2))
        if not np.all(np.isfinite(target)):
            raise ValueError(f"waypoint must be finite, got {waypoint}")
        for row, length in enumerate(lengths):
            n = waypoint_pinned_frames(length)
            if history is None:  # the start; with a history, the history is the start
                known[row, :n, ROOT_XY] = True
                raw[row, :n, ROOT_XY] = 0.0
                first, start = n, np.zeros(2, np.float32)
            else:
                first, start = hist.shape[1], raw[row, hist.shape[1] - 1, ROOT_XY]
            end = length - n
            known[row, end:length, ROOT_XY] = True
            raw[row, end:length, ROOT_XY] = target[row]
            if path and end > first:
                offset = target[row] - start
                distance = float(np.linalg.norm(offset))
                pace = 0.0  # the history's pace along the path [m per frame]
                if history is not None and hist.shape[1] >= 2 and distance > 1e-6:
                    last_step = raw[row, first - 1, ROOT_XY] - raw[row, first - 2, ROOT_XY]
                    pace = max(float(np.dot(last_step, offset)) / distance, 0.0)
                steps = path_steps(end - (first - 1), distance, pace, path_ease)
                # At the target already, every frame of the path is the start.
                fraction = (np.cumsum(steps)[:-1] / distance if distance > 1e-6
                            else np.zeros(end - first))
                known[row, first:end, ROOT_XY] = True
                raw[row, first:end, ROOT_XY] = start + fraction[:, None] * offset
                if heading_release > 0 and distance > 1e-3:
                    known[row, first:end, HEADING] = True
                    raw[row, first:end, HEADING] = offset / distance
                    release[row, first:end, HEADING] = heading_release
    return known, raw, frame, hist, release


@partial(jax.jit, static_argnames=("model", "root_encoding", "num_steps"))
def _sample(model: Denoiser, schedule: Schedule, params: Any, mean: jax.Array, std: jax.Array,
            tokens: jax.Array, token_mask: jax.Array, frame_mask: jax.Array, known: jax.Array,
            raw: jax.Array, release: jax.Array, key: jax.Array, guidance: jax.Array,
            root_encoding: str, num_steps: int) -> tuple[jax.Array, jax.Array]:
    """Guided DDIM sampling; returns q (B, T, 35) and raw features (B, T, F), padded to T.

    known, raw (absolute root x, y) are re-encoded into the network's `root_encoding` for the
    sampler, and restored in absolute units at the end, so pinned positions come back
    exactly (a cumulative sum of float32 steps would not).

    The text layers run once: the conditional and the null contexts are computed up front
    and the guided batch of 2B selects between them by `drop_cond`.
    """
    batch = tokens.shape[0]
    no_drop, drop = jnp.zeros((batch,), bool), jnp.ones((batch,), bool)
    text = model.apply(params, tokens, token_mask, no_drop, method=Denoiser.encode_text)
    null = model.apply(params, tokens, token_mask, drop, method=Denoiser.encode_text)

    def x0_fn(x_t: jax.Array, t: jax.Array, cond: Any, drop_cond: jax.Array) -> jax.Array:
        text, null, mask = cond
        context = jax.tree_util.tree_map(
            lambda a, b: jnp.where(drop_cond.reshape((-1,) + (1,) * (a.ndim - 1)), b, a),
            text, null)
        return model.apply(params, x_t, t, context, mask, method=Denoiser.denoise)

    inpaint = Inpainting(encode_root_known(known, root_encoding),
                         (encode_root(raw, root_encoding) - mean) / std, release)
    guided = classifier_free_guidance(x0_fn, guidance)
    x = ddim_sample(schedule, guided, key, known.shape, (text, null, frame_mask),
                    num_steps=num_steps, frame_mask=frame_mask, inpaint=inpaint)
    features = decode_root(x * std + mean, root_encoding)
    features = jnp.where(jnp.logical_and(known, release <= 0), raw, features)
    return q_from_features(features), features
