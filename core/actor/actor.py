"""The shared half of InsActor: loaded checkpoints and warm, compiled functions.

One `Actor` serves every session (browser tab, websocket, `POST /generate`): the planner's
sampler and the tracker's closed-loop step are compiled once, at start-up, and are pure
functions of their inputs, so sessions in different threads can call them at once.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from core.actor.targets import frame_at, plan_targets
from core.character.mjcf import STANDING_ROOT_HEIGHT
from core.character.skeleton import SKELETON
from core.planner.planner import Planner
from core.rotations import yaw_quat
from core.sim.perturbation import PerturbationConfig, launch
from core.sim.simulator import PARKED_PROJECTILE_Q, humanoid_q, init, link_frames, load_system
from core.skills.checkpoint import LoadedTracker
from core.skills.tracker import TrackTarget, track


@dataclass(frozen=True)
class ActorConfig:
    """How plans are made and executed (the paper's loop, sized for a 2-core CPU)."""

    plan_frames: int = 120  # frames per plan without a flag (4 s at 30 fps)
    execute_frames: int = 60  # frames of a plan executed before the next plan takes over
    history_frames: int = 10  # latest simulated frames inpainted as the next plan's history
    lookahead_frames: int = 15  # start the next plan this many frames before it is needed
    ddim_steps: int = 20  # DDIM steps per plan (see docs/planner.md for quality vs steps)
    guidance: float = 2.5  # classifier-free guidance scale
    waypoint_reach_m: float = 0.5  # a flag counts as reached within this [m] (pelvis, ground)
    waypoint_speed_m_s: float = 1.2  # assumed travel speed when sizing a plan to a flag
    min_plan_frames: int = 45  # shortest plan (1.5 s)
    max_waypoints: int = 16  # flags a session may hold
    fall_frames: int = 15  # consecutive fallen frames before the character is reset
    solver_iterations: int | None = None  # override the tracker's physics solver iterations


class Actor:
    """Planner + tracker with compiled step functions, shared by all sessions."""

    def __init__(self, planner: Planner, tracker: LoadedTracker,
                 config: ActorConfig = ActorConfig()) -> None:
        self.planner = planner
        self.tracker = tracker
        self.config = config
        sim = replace(tracker.sim_config, projectile=True)
        if config.solver_iterations is not None:
            sim = replace(sim, solver_iterations=config.solver_iterations)
        self.sim_config = sim
        self.sys = load_system(sim)
        self.perturbation = PerturbationConfig()
        self._step = jax.jit(self._step_impl)
        self._push = jax.jit(lambda state, key: launch(sim, self.sys, state, self.perturbation,
                                                       key))
        self._standing = jax.jit(self._standing_impl)

    @property
    def max_frames(self) -> int:
        return self.planner.config.max_frames

    def _step_impl(self, state: Any, target: TrackTarget) -> tuple[Any, jax.Array, jax.Array,
                                                                      jax.Array]:
        t = self.tracker
        state, _ = track(self.sim_config, self.sys, t.model, t.params, t.norm, state, target,
                         None)
        pos, rot = link_frames(state)
        return state, humanoid_q(state), pos, rot

    def _standing_impl(self, xy: jax.Array, yaw: jax.Array) -> Any:
        human = jnp.zeros(SKELETON.q_size).at[2].set(STANDING_ROOT_HEIGHT)
        human = human.at[:2].set(xy).at[3:7].set(yaw_quat(yaw))
        q = jnp.concatenate([human, jnp.array(PARKED_PROJECTILE_Q)])
        return init(self.sim_config, self.sys, q, jnp.zeros(self.sys.qd_size()))

    def step(self, state: Any, target: TrackTarget) -> tuple[Any, np.ndarray, np.ndarray,
                                                              np.ndarray]:
        """One closed-loop control step; returns (state, q (35,), link pos (13, 3) [m],
        link rot (13, 4) wxyz) with the arrays on the host."""
        state, q, pos, rot = self._step(state, target)
        return state, np.asarray(q), np.asarray(pos), np.asarray(rot)

    def standing(self, xy: Iterable[float] = (0.0, 0.0), yaw: float = 0.0) -> Any:
        """A standing, resting character at ground point xy [m] facing yaw [rad]."""
        return self._standing(jnp.asarray(tuple(xy), jnp.float32), jnp.float32(yaw))

    def push(self, state: Any, key: jax.Array) -> Any:
        """The state with the 2 kg box thrown at the pelvis (the paper's perturbation)."""
        return self._push(state, key)

    def warm_up(self, report: Callable[[str, float], None] | None = None) -> dict[str, float]:
        """Compile everything a session uses; returns seconds per part (and reports each)."""
        seconds: dict[str, float] = {}

        def timed(name: str, fn: Callable[[], Any]) -> None:
            start = time.perf_counter()
            jax.block_until_ready(fn())
            seconds[name] = time.perf_counter() - start
            if report is not None:
                report(name, seconds[name])

        state = self.standing()
        q = np.asarray(humanoid_q(state))[None]
        timed("planner", lambda: self.planner.plan(
            "a person stands still", self.config.plan_frames, jax.random.PRNGKey(0),
            ddim_steps=self.config.ddim_steps, guidance=self.config.guidance, history=q,
            waypoint=(1.0, 0.0)).q)
        target = frame_at(plan_targets(np.repeat(q, 2, axis=0)), 1)
        timed("tracker", lambda: self.step(state, target)[1])
        timed("push", lambda: self.push(state, jax.random.PRNGKey(0)).q)
        timed("standing", lambda: self.standing((1.0, 2.0), 0.5).q)
        return seconds
