"""Tracking evaluation: every library clip from its first frame, with and without boxes.

Cyclic clips are looped to 10 s, one-shot clips run their own length (every rollout is padded
to the same number of frames, so one compiled function serves all clips). The skill is the
encoder's posterior mean (no sampling) at evaluation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from core.character.mjcf import STANDING_ROOT_HEIGHT
from core.character.skeleton import SKELETON
from core.data.library import MotionLibrary
from core.data.motion import Motion
from core.sim.assist import NO_ASSIST, AssistConfig
from core.sim.falls import body_error, has_fallen
from core.sim.perturbation import PerturbationConfig, box_motion, throw_on_schedule
from core.sim.simulator import control_step, humanoid_state, load_system, standing_state
from core.skills.checkpoint import LoadedTracker
from core.skills.observation import LinkState
from core.skills.tracker import (
    TrackTarget,
    decode_skill,
    reference_target,
    sim_link_state,
    track,
)

EVAL_SECONDS = 10.0
LOCOMOTION = ("walk", "run", "walker_forward", "walker_turn_left0", "walker_turn_left1",
              "walker_turn_right0", "walker_turn_right1")


def make_rollout(tracker: LoadedTracker, perturbation: PerturbationConfig | None,
                 assist: AssistConfig = NO_ASSIST, record_box: bool = False,
                 record_q: bool = False):
    """jit-compiled rollout(q0 (35,), qd0 (34,), ref TrackTarget (T+1, ...), key)
    -> simulated link positions (T, 13, 3), with the optional root assist; with
    `record_box` (boxes thrown) also the box's position (T, 3) [m] and velocity (T, 3)
    [m/s] after each step, and with `record_q` (last) the humanoid's q (T, 35)."""
    sim_config = replace(tracker.sim_config, projectile=perturbation is not None)
    sys = load_system(sim_config)

    @jax.jit
    def rollout(q0: jax.Array, qd0: jax.Array, ref: TrackTarget, key: jax.Array) -> jax.Array:
        state = humanoid_state(sim_config, sys, q0, qd0)

        def step(carry, t):
            state, key = carry
            if perturbation is not None:
                key, throw_key = jax.random.split(key)
                state = throw_on_schedule(perturbation, sim_config, sys, state, t, throw_key)
            target = jax.tree.map(lambda x: x[t + 1], ref)
            state, _ = track(sim_config, sys, tracker.model, tracker.params, tracker.norm,
                             state, target, None, assist)
            out = (sim_link_state(state).pos,)
            if record_box:
                out += box_motion(state)
            if record_q:
                out += (state.q[: SKELETON.q_size],)
            return (state, key), out if len(out) > 1 else out[0]

        steps = ref.joints.shape[0] - 1
        _, out = jax.lax.scan(step, (state, key), jnp.arange(steps))
        return out

    return rollout


def reference(library: MotionLibrary, name: str, frames: int,
              transform: Callable[[Motion], Motion] | None = None) -> tuple[Any, int]:
    """(q, qd, TrackTarget) of `frames` frames for clip `name`, and its own frame count;
    `transform` (e.g. `core.data.foot_contact.pin_feet`) edits the motion first."""
    motion = library.motion(name, EVAL_SECONDS if library.is_loop(name) else None)
    own = motion.num_frames
    padded = library.motion(name, (frames - 1) / motion.fps)  # one-shots hold the last frame
    if transform is not None:
        padded = transform(padded)
    f32 = lambda x: jnp.asarray(x[:frames], jnp.float32)  # noqa: E731
    links = LinkState(f32(padded.link_pos), f32(padded.link_rot), f32(padded.link_vel),
                      f32(padded.link_ang_vel))
    q = f32(padded.q)
    return (q, f32(padded.qd), reference_target(links, q, f32(padded.qd))), min(own, frames)


def standing_reference(frames: int) -> tuple[jax.Array, jax.Array, TrackTarget]:
    """(q, qd, TrackTarget) of `frames` frames that all hold the standing pose (all angles
    zero, soles on the floor, at rest): what "a person stands still" asks of the tracker at
    its simplest. No library clip keeps still, and trackers trained on the clips alone fell
    within 2 s of it (docs/tracker.md, session 50)."""
    q = jnp.zeros((frames, SKELETON.q_size)).at[:, 2].set(STANDING_ROOT_HEIGHT).at[:, 3].set(1.0)
    motion = Motion("standing", np.asarray(q, np.float64))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    links = LinkState(f32(motion.link_pos), f32(motion.link_rot), f32(motion.link_vel),
                      f32(motion.link_ang_vel))
    qd = jnp.zeros((frames, SKELETON.qd_size))
    return q, qd, reference_target(links, q, qd)


class ClipEvaluator:
    """Tracks library clips with one compiled rollout (with or without thrown boxes)."""

    def __init__(self, tracker: LoadedTracker, perturbation: PerturbationConfig | None = None,
                 assist: AssistConfig = NO_ASSIST, rollout: Callable[..., jax.Array] | None = None):
        """`rollout`: one with `make_rollout`'s signature to use instead of the tracker's
        own (e.g. `core.skills.arbiter.make_arbitrated_rollout`'s)."""
        self.frames = round(EVAL_SECONDS * 30) + 1
        self.rollout = rollout or make_rollout(tracker, perturbation, assist)
        # Each clip's reference is built once, whatever the starts and seeds: a pinned one
        # (leg IK over every frame) takes 0.6 s, a third of the 10 s rollout it feeds.
        self._references: dict[tuple[int, str, Any], tuple[Any, int]] = {}

    def run(self, library: MotionLibrary, name: str, seed: int = 0, joint_noise: float = 0.0,
            transform: Callable[[Motion], Motion] | None = None) -> dict[str, float]:
        """Mean and max body-position error [m] over the clip, whether it fell and when
        (first_fall_s [s] from the start, None when it did not). `joint_noise` [rad]: the
        standard deviation of noise on the first frame's hinge angles, drawn from `seed`
        (which also seeds the boxes' throws). `transform`: see `reference`."""
        cache_key = (id(library), name, transform)
        if cache_key not in self._references:
            self._references[cache_key] = reference(library, name, self.frames, transform)
        return self.track(*self._references[cache_key], seed, joint_noise)

    def track(self, clip: tuple[jax.Array, jax.Array, TrackTarget], own: int, seed: int = 0,
              joint_noise: float = 0.0) -> dict[str, float]:
        """`run` on a reference (q, qd, TrackTarget) of `self.frames` frames of which the
        first `own` are judged (`reference`'s or `standing_reference`'s)."""
        q, qd, ref = clip
        key = jax.random.PRNGKey(seed)
        noise = jax.random.normal(jax.random.fold_in(key, 1), (q.shape[1] - 7,))
        q0 = q[0].at[7:].add(joint_noise * noise)
        pos = np.asarray(self.rollout(q0, qd[0], ref, key))[: own - 1]
        return {**tracking_summary(pos, np.asarray(ref.links.pos[1:own])),
                "seconds": (own - 1) / 30.0}


def tracking_summary(pos: np.ndarray, ref_pos: np.ndarray, control_hz: float = 30.0
                     ) -> dict[str, float | bool | None]:
    """Errors and falls of a rollout: simulated and reference link positions (T, 13, 3) [m],
    frame k being the state after k + 1 control steps. A non-finite frame counts as a fall."""
    error = body_error(pos, ref_pos)
    finite = bool(np.isfinite(pos).all())
    fallen = np.asarray(has_fallen(pos, ref_pos)) | ~np.isfinite(pos).all(axis=(-1, -2))
    fell = bool(fallen.any())
    return {"mean_error_m": float(np.mean(error)) if finite else float("nan"),
            "max_error_m": float(np.max(error)) if finite else float("nan"),
            "fell": fell,
            "first_fall_s": float((np.argmax(fallen) + 1) / control_hz) if fell else None}


def frames_up(summary: dict[str, float | bool | None], frames: int,
              control_hz: float = 30.0) -> int:
    """Frames of a `tracking_summary` of `frames` frames before its first fall (all of them
    without one): frame i is the state after i + 1 control steps, so a fall there leaves i."""
    return round(summary["first_fall_s"] * control_hz) - 1 if summary["fell"] else frames


def time_up(run: dict[str, float]) -> float:
    """[s] how long a `ClipEvaluator.run` stayed up: its first fall, or its whole length."""
    return run["first_fall_s"] if run["fell"] else run["seconds"]


def random_skills(tracker: LoadedTracker, runs: int = 10, seconds: float = 5.0,
                  seed: int = 0) -> dict[str, float]:
    """Roll out skills z ~ N(0, I) (a new z every control step) from standing."""
    sim_config = tracker.sim_config
    sys = load_system(sim_config)
    steps = round(seconds * sim_config.control_hz)

    @jax.jit
    def rollout(key):
        def step(state, k):
            z = jax.random.normal(k, (tracker.skill_config.latent,))
            targets = decode_skill(tracker.model, tracker.params, tracker.norm, state, z)
            state = control_step(sim_config, sys, state, targets)
            return state, sim_link_state(state).pos

        _, pos = jax.lax.scan(step, standing_state(sim_config, sys), jax.random.split(key, steps))
        return pos

    falls, finite = 0, True
    for r in range(runs):
        pos = np.asarray(rollout(jax.random.PRNGKey(seed + r)))
        finite &= bool(np.isfinite(pos).all())
        falls += int(bool(np.any(np.asarray(has_fallen(pos)))))
    return {"runs": runs, "seconds": seconds, "fall_rate": falls / runs, "finite": finite}


def tracking_speed(tracker: LoadedTracker, library: MotionLibrary,
                   rollout: Callable[..., jax.Array] | None = None) -> dict[str, float]:
    """Compile time and wall time to track 1 s (30 control steps) of walk, one character,
    by the tracker's own rollout or by `rollout` (with `make_rollout`'s signature)."""
    rollout = rollout or make_rollout(tracker, None)
    (q, qd, ref), _ = reference(library, "walk", 31)  # 30 control steps
    key = jax.random.PRNGKey(0)
    start = time.perf_counter()
    jax.block_until_ready(rollout(q[0], qd[0], ref, key))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(3):
        start = time.perf_counter()
        jax.block_until_ready(rollout(q[0], qd[0], ref, key))
        times.append(time.perf_counter() - start)
    return {"compile_s": compile_s, "seconds_per_sim_second": float(np.median(times))}
