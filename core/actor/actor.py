"""The shared half of InsActor: loaded checkpoints and warm, compiled functions.

One `Actor` serves every session (browser tab, websocket, `POST /generate`): the planner's
sampler and the tracker's closed-loop step are compiled once, at start-up, and are pure
functions of their inputs, so sessions in different threads can call them at once.

Two physics systems: the humanoid alone, and the humanoid with the 2 kg box of the paper's
perturbation. The box is a real body, and its contact pairs with every link make a control
step about 2.5x dearer (`docs/serving.md`), so characters are simulated without it except
for the seconds after a push: `push` moves a state into the box system with the box
thrown, `settle` moves it back (both re-initialise the pipeline state from the generalized
coordinates, which define it). `step` picks the compiled step by the state's size.

With candidate trackers (`core.skills.arbiter`; the tracker is their first), the seconds
after a push are tracked by the look-ahead arbiter instead (`arbitrated_step`): when the
body is off its plan, each candidate is simulated ahead along the plan's next frames and the
one that ends nearest runs. That is while the box is in the simulation and, with the
arbiter's `after_hit_steps`, for that many steps after its last hit on the body (the box
may have landed); otherwise the character runs the tracker alone, at its own cost.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from core.actor.rollout import make_rollout
from core.actor.targets import frame_at, plan_targets
from core.character.mjcf import STANDING_ROOT_HEIGHT
from core.character.skeleton import SKELETON
from core.planner.planner import Planner
from core.rotations import yaw_quat
from core.sim.assist import NO_ASSIST, AssistConfig
from core.sim.perturbation import PerturbationConfig, launch
from core.sim.simulator import (
    SimConfig,
    humanoid_q,
    humanoid_qd,
    humanoid_state,
    init,
    link_frames,
    load_system,
)
from core.skills.arbiter import (
    DEFAULT_ARBITER,
    FIRST_CHOICE,
    ArbiterConfig,
    Candidates,
    Choice,
    arbitrated_step,
)
from core.skills.checkpoint import LoadedTracker
from core.skills.tracker import TrackTarget, track

BOX_LINK = SKELETON.num_links  # the box's index among the box system's bodies


@dataclass(frozen=True)
class ActorConfig:
    """How plans are made and executed (the paper's loop, sized for a 2-core CPU)."""

    plan_frames: int = 120  # frames per plan without a flag (4 s at 30 fps)
    execute_frames: int = 60  # frames of a plan executed before the next plan takes over
    history_frames: int = 10  # latest simulated frames inpainted as the next plan's history
    lookahead_frames: int = 15  # start the next plan this many frames before it is needed
    ddim_steps: int = 10  # DDIM steps per plan: scored like 50, 4x faster (docs/planner.md)
    guidance: float = 2.5  # classifier-free guidance scale
    waypoint_reach_m: float = 0.5  # a flag counts as reached within this [m] (pelvis, ground)
    waypoint_speed_m_s: float = 1.2  # assumed travel speed when sizing a plan to a flag
    # Frames over which a waypoint path eases from the history's pace to the travel speed
    # and to rest at the flag (Planner.plan's path_ease; 0: full speed from the first frame).
    path_ease_frames: int = 0
    # Frames over which a plan's first new frames are eased out of its history's last
    # (core.actor.targets.blend_seam; 0: the planner's frames as sampled). 30 (1 s): the
    # committed tracker stays up 1.34 s instead of 1.07 s on the first plans from standing
    # (45, 60: 1.40, 1.34 s), and falls 257 instead of 305 times in bench.actor
    # (docs/tracker.md, session 15).
    seam_blend_frames: int = 30
    # Frames over which a plan's clock speeds up from the history's pace to its own
    # (core.actor.targets.ramp_clock; 0: the plan as sampled). A plan from standing walks
    # off at full pace at once, which every tracker falls from about 1.3 s in. Off: over
    # 60 frames the committed tracker falls 207 instead of 257 times in bench.actor but
    # reaches 10 flags instead of 16 (docs/tracker.md, session 17).
    start_ramp_frames: int = 0
    # Gaussian low-pass of a plan's new frames in time, sigma in frames
    # (core.actor.targets.smooth_plan; 0: the plan as sampled): the planner's frames jitter
    # from one to the next, and the tracker's targets take velocities by finite differences.
    plan_smoothing_frames: float = 0.0
    # Plans sampled from standing (an episode's first, and every plan after a reset) in
    # offline generation (core.actor.offline.generate, POST /generate), of which the one
    # the tracker does best on over its executed frames is kept (core.actor.plan_choice:
    # towards a flag, followed to its switch, then nearest the flag; without one, up
    # longest; 1: the first, no simulation). Live sessions do not choose.
    standing_plan_candidates: int = 1
    # The same for the plans that continue the current one at its switch frame, scored from
    # the state the current plan is simulated ahead to (Session.continuation_candidates).
    continuation_plan_candidates: int = 1
    # Replan from the simulated state as soon as the mean body-position error against the
    # plan exceeds this [m] (core.sim.falls.body_error; 0: off, plans switch only every
    # execute_frames). A plan the body no longer follows is replaced by one sampled from
    # where the body is, before the error grows into a fall (docs/tracker.md, session 23).
    drift_replan_m: float = 0.0
    drift_min_frames: int = 10  # frames of a plan executed before a drift may replace it
    min_plan_frames: int = 45  # shortest plan (1.5 s)
    max_waypoints: int = 16  # flags a session may hold
    fall_frames: int = 15  # consecutive fallen frames before the character is reset
    push_frames: int = 60  # frames simulated with the box after a push (its flight and fall)
    rollout_frames: int = 60  # most frames per compiled offline rollout
    solver_iterations: int | None = None  # override the tracker's physics solver iterations
    # The root assist (core/sim/assist.py): a capped wrench holding the pelvis to the plan.
    # Off by default; on, the character is held up by a force that is not its own.
    assist: AssistConfig = NO_ASSIST
    # How candidate trackers, when the Actor has them, are arbitrated after a push
    # (core.skills.arbiter; the horizon is how many plan frames each step needs ahead).
    arbiter: ArbiterConfig = DEFAULT_ARBITER


class Actor:
    """Planner + tracker with compiled step functions, shared by all sessions."""

    def __init__(self, planner: Planner, tracker: LoadedTracker,
                 config: ActorConfig = ActorConfig(),
                 candidates: Candidates | None = None) -> None:
        """candidates: trackers arbitrated after a push (`arbitrated_step`), `tracker`'s
        weights their first; None: the tracker alone, pushed or not."""
        if candidates is not None and config.assist.enabled:
            raise ValueError("the arbiter's candidates are simulated without the root assist")
        self.planner = planner
        self.tracker = tracker
        self.config = config
        self.candidates = candidates
        sim = replace(tracker.sim_config, projectile=False)
        if config.solver_iterations is not None:
            sim = replace(sim, solver_iterations=config.solver_iterations)
        self.sim_config, self.sys = sim, load_system(sim)
        box_sim = replace(sim, projectile=True)
        self.box_sim_config, self.box_sys = box_sim, load_system(box_sim)
        self.perturbation = PerturbationConfig()
        step = self._step_fn(sim, self.sys)
        self._step = jax.jit(step)
        self._step_box = jax.jit(self._step_fn(box_sim, self.box_sys))
        self._push = jax.jit(self._push_impl)
        if candidates is not None:
            self._arbitrated_step = jax.jit(self._arbitrated_fn(sim, self.sys))
            self._arbitrated_step_box = jax.jit(self._arbitrated_fn(box_sim, self.box_sys))
        self._settle = jax.jit(lambda state: init(sim, self.sys, humanoid_q(state),
                                                  humanoid_qd(state)))
        self._standing = jax.jit(self._standing_impl)
        self._rollout = jax.jit(make_rollout(step, config.fall_frames, config.waypoint_reach_m))

    @property
    def max_frames(self) -> int:
        return self.planner.config.max_frames

    @property
    def chunk_frames(self) -> int:
        """Frames per compiled offline rollout (`rollout`)."""
        return self.config.rollout_frames

    def _step_fn(self, sim: SimConfig, sys: Any
                 ) -> Callable[[Any, TrackTarget], tuple[Any, jax.Array, jax.Array, jax.Array]]:
        t = self.tracker

        def step(state: Any, target: TrackTarget) -> tuple[Any, jax.Array, jax.Array,
                                                           jax.Array]:
            state, _ = track(sim, sys, t.model, t.params, t.norm, state, target, None,
                             self.config.assist)
            pos, rot = link_frames(state)
            return state, humanoid_q(state), pos, rot

        return step

    def _arbitrated_fn(self, sim: SimConfig, sys: Any) -> Callable[..., tuple]:
        def step(state: Any, ahead: TrackTarget, choice: Choice
                 ) -> tuple[Any, jax.Array, jax.Array, jax.Array, Choice, jax.Array]:
            state, choice, compared = arbitrated_step(self.config.arbiter, self.candidates,
                                                      sim, sys, state, ahead, choice)
            pos, rot = link_frames(state)
            return state, humanoid_q(state), pos, rot, choice, compared

        return step

    def _push_impl(self, state: Any, key: jax.Array) -> Any:
        lifted = humanoid_state(self.box_sim_config, self.box_sys, humanoid_q(state),
                                humanoid_qd(state))
        return launch(self.box_sim_config, self.box_sys, lifted, self.perturbation, key)

    def _standing_impl(self, xy: jax.Array, yaw: jax.Array) -> Any:
        q = jnp.zeros(SKELETON.q_size).at[2].set(STANDING_ROOT_HEIGHT)
        q = q.at[:2].set(xy).at[3:7].set(yaw_quat(yaw))
        return init(self.sim_config, self.sys, q, jnp.zeros(SKELETON.qd_size))

    @staticmethod
    def has_box(state: Any) -> bool:
        """Whether `state` is of the box system (after a push, before `settle`)."""
        return state.q.shape[-1] > SKELETON.q_size

    @staticmethod
    def box_pose(state: Any) -> tuple[np.ndarray, np.ndarray] | None:
        """The box's position (3,) [m] and rotation (4,) wxyz, None without the box."""
        if not Actor.has_box(state):
            return None
        return np.asarray(state.x.pos[BOX_LINK]), np.asarray(state.x.rot[BOX_LINK])

    def step(self, state: Any, target: TrackTarget) -> tuple[Any, np.ndarray, np.ndarray,
                                                              np.ndarray]:
        """One closed-loop control step; returns (state, q (35,), link pos (13, 3) [m],
        link rot (13, 4) wxyz) with the arrays on the host."""
        step = self._step_box if self.has_box(state) else self._step
        state, q, pos, rot = step(state, target)
        return state, np.asarray(q), np.asarray(pos), np.asarray(rot)

    def arbitrates(self, state: Any, choice: Choice) -> bool:
        """Whether the step from `state` with the arbiter's `choice` is the arbiter's: with
        candidates, while the box is thrown or the alert after its last hit lasts."""
        return self.candidates is not None and (self.has_box(state)
                                                or int(choice.alert_left) > 0)

    def arbitrated_step(self, state: Any, ahead: TrackTarget, choice: Choice
                        ) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, Choice, bool]:
        """One control step by the arbiter (with candidates) towards the first of the
        plan's next `ActorConfig.arbiter.horizon` targets `ahead` (time-major); returns
        `step`'s four results, the next choice, and whether candidates were simulated ahead
        in it."""
        step = self._arbitrated_step_box if self.has_box(state) else self._arbitrated_step
        state, q, pos, rot, choice, compared = step(state, ahead, choice)
        return state, np.asarray(q), np.asarray(pos), np.asarray(rot), choice, bool(compared)

    def rollout(self, state: Any, targets: TrackTarget, fallen: int,
                flag_xy: np.ndarray | None, drift_from: int | None = None
                ) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
        """Up to len(targets) <= `chunk_frames` control steps in one compiled call
        (`core.actor.rollout`), stopping after the first frame that is non-finite, ends a
        fall (`fallen` fallen frames before it) or reaches flag_xy (2,) [m], and, from
        frame `drift_from` of the call on (None: never), after the first frame whose body
        error exceeds `ActorConfig.drift_replan_m`. Without the box.

        targets: time-major TrackTarget (n, ...). Returns (state after the last stepped
        frame, q (m, 35), link pos (m, 13, 3), link rot (m, 13, 4)) for the m <= n frames
        stepped, on the host.
        """
        count = len(targets.joints)
        if not 0 < count <= self.chunk_frames:
            raise ValueError(f"1 to {self.chunk_frames} frames per rollout, not {count}")
        if self.has_box(state):
            raise ValueError("rollouts simulate without the box: settle the state first")
        padded = jax.tree.map(
            lambda x: np.concatenate([x, np.repeat(x[-1:], self.chunk_frames - count, 0)]),
            targets)
        flag = np.zeros(2, np.float32) if flag_xy is None else np.asarray(flag_xy, np.float32)
        drift_m = 0.0 if drift_from is None else self.config.drift_replan_m
        chunk = self._rollout(state, padded, np.int32(count), np.int32(fallen), flag,
                              np.bool_(flag_xy is not None), np.float32(drift_m),
                              np.int32(drift_from or 0))
        stepped = int(chunk.stepped)
        return (chunk.state, np.asarray(chunk.q)[:stepped], np.asarray(chunk.link_pos)[:stepped],
                np.asarray(chunk.link_rot)[:stepped])

    def standing(self, xy: Iterable[float] = (0.0, 0.0), yaw: float = 0.0) -> Any:
        """A standing, resting character at ground point xy [m] facing yaw [rad]."""
        return self._standing(jnp.asarray(tuple(xy), jnp.float32), jnp.float32(yaw))

    def push(self, state: Any, key: jax.Array) -> Any:
        """The state, in the box system, with the 2 kg box thrown at the pelvis (the paper's
        perturbation); a box already flying is thrown anew."""
        return self._push(state, key)

    def settle(self, state: Any) -> Any:
        """The state without the box (the humanoid exactly as it is)."""
        return self._settle(state) if self.has_box(state) else state

    def warm_up(self, report: Callable[[str, float], None] | None = None,
                offline: bool = True) -> dict[str, float]:
        """Compile everything a session uses and (`offline`) the compiled rollout of
        `generate`; returns seconds per part (and reports each)."""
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
        pushed = self.push(state, jax.random.PRNGKey(0))
        timed("tracker with box", lambda: self.step(pushed, target)[1])
        if self.candidates is not None:
            ahead = plan_targets(np.repeat(q, self.config.arbiter.horizon, axis=0))
            timed("arbiter with box", lambda: self.arbitrated_step(pushed, ahead,
                                                                   FIRST_CHOICE)[1])
            timed("arbiter", lambda: self.arbitrated_step(state, ahead, FIRST_CHOICE)[1])
        timed("settle", lambda: self.settle(pushed).q)
        if offline:
            targets = plan_targets(np.repeat(q, self.chunk_frames, axis=0))
            timed("rollout", lambda: self.rollout(state, targets, 0, None)[1])
        timed("standing", lambda: self.standing((1.0, 2.0), 0.5).q)
        return seconds
