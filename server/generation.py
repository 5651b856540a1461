"""POST /generate's work: a whole simulated motion, made in a worker thread, one at a time.

Requests run in order on one thread (a rollout already keeps the CPU busy, and two at once
would each take twice as long); at most `queue_size` may be running or waiting, the next
one is refused (503) rather than left to wait for minutes.
"""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from core.actor.actor import Actor
from core.actor.offline import Rollout, generate
from core.character.skeleton import SKELETON
from server.schemas import (
    GenerateRequest,
    GenerateResponse,
    Motion,
    PlanInfo,
    RootTrack,
    Timings,
    WaypointOutcome,
)
from server.settings import FPS

DECIMALS = 5  # rounding of streamed numbers: 10 um, 1e-5 of a quaternion component


def rounded(x: np.ndarray) -> list:
    """A float array as nested lists, rounded to DECIMALS."""
    return np.round(np.asarray(x, np.float64), DECIMALS).tolist()


class GeneratorBusyError(RuntimeError):
    """The /generate queue is full."""


class Generator:
    """Runs `core.actor.offline.generate` for requests, off the event loop."""

    def __init__(self, actor: Actor, queue_size: int) -> None:
        self.actor = actor
        self.queue_size = queue_size
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="generate")
        self._lock = threading.Lock()
        self._waiting = 0

    async def run(self, request: GenerateRequest) -> GenerateResponse:
        """The response for a checked request; raises GeneratorBusyError when the queue is full."""
        with self._lock:
            if self._waiting >= self.queue_size:
                raise GeneratorBusyError(f"{self._waiting} /generate requests are running or "
                                    "waiting; try again shortly")
            self._waiting += 1
        try:
            future = self._executor.submit(self._generate, request, time.perf_counter())
            return await asyncio.wrap_future(future)
        finally:
            with self._lock:
                self._waiting -= 1

    def shutdown(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)

    def _generate(self, request: GenerateRequest, submitted: float) -> GenerateResponse:
        queued = time.perf_counter() - submitted
        rollout = generate(self.actor, request.instruction, request.seconds,
                           request.waypoints, request.seed,
                           standing_candidates=request.plan_candidates)
        return response(request, rollout, self.actor.config.waypoint_reach_m, queued)


def response(request: GenerateRequest, rollout: Rollout, reach_m: float,
             queued_s: float) -> GenerateResponse:
    """The JSON-ready response for a finished rollout."""
    frames = len(rollout.q)
    motion = Motion(
        fps=FPS, link_names=[link.name for link in SKELETON.links],
        t=np.round(np.arange(frames) / FPS, DECIMALS).tolist(),
        root=RootTrack(pos=rounded(rollout.q[:, :3]), rot=rounded(rollout.q[:, 3:7])),
        link_pos=rounded(rollout.link_pos), link_rot=rounded(rollout.link_rot))
    plans = [PlanInfo(start_frame=p["start_frame"], seconds=p["seconds"], q=rounded(p["q"]),
                      candidates=p["candidates"], candidate=p["candidate"])
             for p in rollout.plans]
    outcomes = []
    for i, point in enumerate(request.waypoints or []):
        distance = np.linalg.norm(rollout.q[:, :2] - np.asarray(point), axis=1)
        frame = rollout.waypoints_reached[i]
        outcomes.append(WaypointOutcome(index=i, point=point, reached=frame is not None,
                                        frame=frame, closest_m=round(float(distance.min()), 4)))
    t = rollout.timings
    return GenerateResponse(
        instruction=request.instruction, seconds=request.seconds, seed=request.seed,
        motion=motion, plans=plans, waypoints=outcomes, reach_m=reach_m, events=rollout.events,
        timings=Timings(total_s=t["total_s"], planning_s=t["planning_s"],
                        simulation_s=t["simulation_s"], queued_s=queued_s))
