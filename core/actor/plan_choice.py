"""Choosing among sampled plans by simulating the tracker on them (not in the paper).

Every tracker here falls about 1.3 s into most plans that start a gait from standing, and
on some plans later than on others (docs/tracker.md, sessions 17-20). From standing (the
first plan of an episode, and the plan after every reset) the state a plan will start from
is the present one, so a session can sample several plans, let the tracker follow each for
the frames it would execute, and keep the one it stays up on longest. `bench.plan_choice`
measures what the choice is worth on first plans; `ActorConfig.standing_plan_candidates`
turns it on for offline generation (`core.actor.offline.generate`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from core.actor.actor import Actor
from core.actor.targets import plan_targets
from core.skills.evaluate import tracking_summary

# sample(key) -> (plan q (T, 35) world [m, rad], anything returned with it)
Sampler = Callable[[jax.Array], tuple[np.ndarray, Any]]


def candidate_key(key: jax.Array, index: int) -> jax.Array:
    """The sampling key of candidate `index` for a plan whose key is `key`: candidate 0 is
    `key` itself, so it is the plan a session samples without a choice."""
    return key if index == 0 else jax.random.fold_in(key, index)


def simulated_score(actor: Actor, state: Any, q: np.ndarray, history_frames: int
                    ) -> tuple[int, float]:
    """The tracker following plan q (T, 35) world from `state` over the frames a session
    executes of it (from frame `history_frames`, at most `execute_frames`), without a flag:
    (frames stepped before a fall ended the rollout (all of them if none did), mean
    body-position error over those frames [m])."""
    rows = np.arange(history_frames,
                     min(history_frames + actor.config.execute_frames, len(q),
                         history_frames + actor.chunk_frames))
    targets = jax.tree.map(lambda x: x[rows], plan_targets(q))
    _, _, pos, _ = actor.rollout(state, targets, 0, None)
    summary = tracking_summary(pos, np.asarray(targets.links.pos[: len(pos)]))
    return len(pos), summary["mean_error_m"]


def best_candidate(scores: list[tuple[float, float]]) -> int:
    """Index of the (time up, error) score with the longest time up (frames stepped, or
    seconds), ties to the lowest error."""
    return min(range(len(scores)), key=lambda j: (-scores[j][0], scores[j][1]))


def choose_plan(actor: Actor, state: Any, history_frames: int, sample: Sampler,
                key: jax.Array, count: int) -> tuple[np.ndarray, Any, int]:
    """Sample `count` plans (keys `candidate_key(key, j)`) and return the one the tracker
    stays up on longest from `state`: (its q, what `sample` returned with it, its index)."""
    plans = [sample(candidate_key(key, j)) for j in range(count)]
    if count == 1:
        return (*plans[0], 0)
    scores = [simulated_score(actor, state, q, history_frames) for q, _ in plans]
    chosen = best_candidate(scores)
    return (*plans[chosen], chosen)
