"""Choosing among sampled plans by simulating the tracker on them (not in the paper).

Every tracker here falls about 1.3 s into most plans that start a gait from standing, and
on some plans later than on others (docs/tracker.md, sessions 17-21). Offline (no commands
arrive, no box is thrown) the simulation is deterministic, so a session can know the state
a plan will take over from: the present one for a plan from standing, and for a plan that
continues the current one, the state the current plan's remaining frames lead to
(`state_at_join`, simulated ahead in the planner thread). It samples several plans, lets
the tracker follow each over the frames it would execute, and keeps the best
(`choice_key`): towards a flag, a plan the tracker follows to its switch before one it
falls on, then the one that brings the pelvis closest to the flag; without a flag, the one
it stays up on longest. `bench.plan_choice` measures what the choice is worth on first
plans; `ActorConfig.standing_plan_candidates` and `continuation_plan_candidates` turn it on
for offline generation (`core.actor.offline.generate`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from core.actor.actor import Actor
from core.actor.targets import plan_targets
from core.sim.simulator import humanoid_q
from core.skills.evaluate import tracking_summary
from core.skills.tracker import TrackTarget

# sample(key) -> (plan q (T, 35) world [m, rad], anything returned with it)
Sampler = Callable[[jax.Array], tuple[np.ndarray, Any]]
# chooser(actor, state, history_frames, sample, key, count, elapsed, flag_xy)
#   -> (q, what sample returned with it, index): `choose_plan` or one with its signature
Chooser = Callable[..., tuple[np.ndarray, Any, int]]


def candidate_key(key: jax.Array, index: int) -> jax.Array:
    """The sampling key of candidate `index` for a plan whose key is `key`: candidate 0 is
    `key` itself, so it is the plan a session samples without a choice."""
    return key if index == 0 else jax.random.fold_in(key, index)


def executed_rows(actor: Actor, plan_frames: int, history_frames: int, elapsed: int
                  ) -> np.ndarray:
    """The rows of a plan of `plan_frames` frames with `history_frames` history frames that a
    session executes when it takes the plan over `elapsed` frames after its history ended:
    from row history_frames + elapsed up to its switch frame (`execute_frames` after the
    history), at most `chunk_frames` of them."""
    first = history_frames + elapsed
    end = min(history_frames + actor.config.execute_frames, plan_frames,
              first + actor.chunk_frames)
    return np.arange(first, max(end, first))


class Score(NamedTuple):
    """How the tracker followed a plan over the rows a session executes of it."""

    frames_up: int  # frames stepped before a fall ended the rollout (all rows if none did)
    frames: int  # rows executed (`executed_rows`)
    error_m: float  # mean body-position error over the frames stepped [m]
    progress_m: float  # how much nearer the flag the pelvis ended (0 without a flag) [m]

    @property
    def followed(self) -> bool:
        """Whether the tracker stayed up to the plan's switch frame (a fall that completes
        on the last row also stops the rollout there, and counts as followed)."""
        return self.frames_up == self.frames


def simulated_score(actor: Actor, state: Any, q: np.ndarray, history_frames: int,
                    elapsed: int = 0, flag_xy: np.ndarray | None = None) -> Score:
    """The tracker following plan q (T, 35) world from `state` over the rows a session
    executes of it (`executed_rows`); the rollout stops at a fall, not at the flag (2,) [m].
    A plan with no rows left to execute scores Score(0, 0, 0.0, 0.0)."""
    rows = executed_rows(actor, len(q), history_frames, elapsed)
    if len(rows) == 0:
        return Score(0, 0, 0.0, 0.0)
    targets = jax.tree.map(lambda x: x[rows], plan_targets(q))
    _, stepped, pos, _ = actor.rollout(state, targets, 0, None)
    summary = tracking_summary(pos, np.asarray(targets.links.pos[: len(pos)]))
    progress = 0.0 if flag_xy is None else progress_towards(state, stepped[-1, :2], flag_xy)
    return Score(len(pos), len(rows), summary["mean_error_m"], progress)


def progress_towards(state: Any, end_xy: np.ndarray, flag_xy: np.ndarray) -> float:
    """How much nearer the flag (2,) [m] the ground point end_xy (2,) [m] is than the
    pelvis of `state` [m]."""
    start_xy = np.asarray(humanoid_q(state))[:2]
    return float(np.linalg.norm(start_xy - flag_xy) - np.linalg.norm(end_xy - flag_xy))


def choice_key(score: Score, toward_flag: bool) -> tuple[float, float]:
    """Sort key of a candidate's score, lowest best. Towards a flag: followed to its switch
    first, then the most progress. A fallen character is stood up where it fell, so
    progress counts whether it fell or not; without the first term the pelvis would be
    sent ahead by plans the tracker falls on. Without a flag: the longest up, ties to the
    lowest error."""
    if toward_flag:
        return (0.0 if score.followed else 1.0, -score.progress_m)
    return (-score.frames_up, score.error_m)


def best_scored(scores: list[Score], toward_flag: bool) -> int:
    """Index of the best of `scores` by `choice_key`, ties to the lowest index."""
    return min(range(len(scores)), key=lambda j: choice_key(scores[j], toward_flag))


def best_candidate(scores: list[tuple[float, float]]) -> int:
    """Index of the (time up, error) score with the longest time up (frames stepped, or
    seconds), ties to the lowest error (`bench.plan_choice`'s choice with hindsight)."""
    return min(range(len(scores)), key=lambda j: (-scores[j][0], scores[j][1]))


def state_at_join(actor: Actor, state: Any, ahead: TrackTarget | None, fallen: int,
                  flag_xy: np.ndarray | None) -> Any | None:
    """The state a continuation plan takes over from: the tracker following the current
    plan's targets `ahead` (n, ...) time-major, the frames still to run before the switch
    (None: none), from `state` with `fallen` fallen frames, towards flag_xy (2,) [m] if any,
    as `Session.advance` will step them. None when the rollout stops before the switch (a
    fall, the flag reached, a non-finite state): the session will not join this plan."""
    if ahead is None:
        return state
    joined, q, _, _ = actor.rollout(state, ahead, fallen, flag_xy)
    return joined if len(q) == len(ahead.joints) else None


def choose_plan(actor: Actor, state: Any, history_frames: int, sample: Sampler,
                key: jax.Array, count: int, elapsed: int = 0,
                flag_xy: np.ndarray | None = None) -> tuple[np.ndarray, Any, int]:
    """Sample `count` plans (keys `candidate_key(key, j)`), simulate each from `state`, the
    state at the join, `elapsed` frames after the history ended, and return the best by
    `choice_key` (towards flag_xy (2,) [m] if given; ties to the lowest index):
    (its q, what `sample` returned with it, its index)."""
    plans = [sample(candidate_key(key, j)) for j in range(count)]
    if count == 1:
        return (*plans[0], 0)
    scores = [simulated_score(actor, state, q, history_frames, elapsed, flag_xy)
              for q, _ in plans]
    chosen = best_scored(scores, flag_xy is not None)
    return (*plans[chosen], chosen)
