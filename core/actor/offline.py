"""Generate a whole simulated motion at once (what `POST /generate` returns).

The same `Session` loop as the live stream, as fast as the CPU allows: the frames between
two replanning points run as one compiled rollout and the next plan is sampled in a
planner thread meanwhile, joined exactly where it is due (`Session.advance`), so a seed
always gives the same motion.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from core.actor.actor import Actor
from core.actor.plan_choice import Chooser, choose_plan
from core.actor.session import PlanResult, Session


@dataclass
class Rollout:
    """A generated motion and how it was made."""

    q: np.ndarray  # (T, 35) simulated [m, rad], 30 fps, frame 0 = the start
    link_pos: np.ndarray  # (T, 13, 3) [m]
    link_rot: np.ndarray  # (T, 13, 4) wxyz
    # each: start_frame (the simulated frame its history ends at), q (N, 35) world,
    # history_frames (k: q[k - 1] is that simulated frame), seconds, candidates (plans
    # sampled to choose it, core.actor.plan_choice), candidate (its index among them)
    plans: list[dict[str, Any]]
    waypoints_reached: list[int | None]  # per flag: the frame it was reached, or None
    events: list[dict[str, Any]]
    # [s] total_s; planning_s, the plans' sampling (partly while frames simulate);
    # simulation_s, total_s less the time spent waiting for plans
    timings: dict[str, float] = field(default_factory=dict)


def generate(actor: Actor, instruction: str, seconds: float,
             waypoints: list[tuple[float, float]] | None = None, seed: int = 0,
             chooser: Chooser = choose_plan, standing_candidates: int | None = None
             ) -> Rollout:
    """Simulate `seconds` of the instruction (and flags, in order) from standing at the
    origin. chooser: how plans are chosen among candidates (`Session`'s);
    standing_candidates: plans sampled from standing (None: the actor's
    `standing_plan_candidates`)."""
    start = time.perf_counter()
    plans: list[dict[str, Any]] = []

    def record(plan: PlanResult) -> None:
        plans.append({"start_frame": plan.requested_at, "q": plan.q,
                      "history_frames": plan.history_frames, "seconds": plan.seconds,
                      "candidates": plan.candidates, "candidate": plan.candidate})

    # One planner thread: the next plan is sampled while the frames before it simulate.
    with ThreadPoolExecutor(1, thread_name_prefix="generate-planner") as pool:
        session = Session(actor, seed=seed, instruction=instruction, planner_pool=pool,
                          on_plan=record,
                          standing_candidates=(actor.config.standing_plan_candidates
                                               if standing_candidates is None
                                               else standing_candidates),
                          continuation_candidates=actor.config.continuation_plan_candidates,
                          chooser=chooser)
        return _generate(session, plans, seconds, waypoints, start)


def waypoint_episodes(actor: Actor, instruction: str, seconds: float, targets: np.ndarray,
                      first_seed: int, progress: bool = True,
                      chooser: Chooser = choose_plan) -> Iterator[Rollout]:
    """One `generate` episode per flag of targets (N, 2) [m], episode k sampled with seed
    first_seed + k (the waypoint task of bench.actor, bench.choice_rules and
    core.actor.collect_plans)."""
    for k, target in enumerate(tqdm(targets, desc="waypoints", disable=not progress)):
        yield generate(actor, instruction, seconds, [tuple(map(float, target))],
                       seed=first_seed + k, chooser=chooser)


def _generate(session: Session, plans: list[dict[str, Any]], seconds: float,
              waypoints: list[tuple[float, float]] | None, start: float) -> Rollout:
    if waypoints:
        session.set_waypoints(list(waypoints))
    frames = [(session.q, session.pos, session.rot)]
    reached: list[int | None] = [None] * len(waypoints or [])
    events: list[dict[str, Any]] = []
    total_frames = round(seconds * 30)
    while len(frames) <= total_frames:
        for frame in session.advance(total_frames + 1 - len(frames)):
            frames.append((frame.q, frame.link_pos, frame.link_rot))
            for event in frame.events:
                events.append(event)
                if event["type"] == "flag_reached":
                    reached[event["index"]] = event["frame"]
    q, pos, rot = (np.stack(x) for x in zip(*frames, strict=True))
    total = time.perf_counter() - start
    return Rollout(q, pos, rot, plans, reached, events,
                   {"total_s": total, "planning_s": sum(plan["seconds"] for plan in plans),
                    "simulation_s": total - session.waited_s})
