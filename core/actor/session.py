"""One simulated character following instructions and flags: InsActor's loop, live.

    session = Session(actor, seed=0, planner_pool=pool)   # pool=None: plan synchronously
    session.instruct("a person walks forward")            # any thread
    frame = session.step()                                # the stepping thread, 30 per s

Each `step` is one closed-loop control step (Algorithm 1): z = encoder(sim state, next
planned frame), a = decoder(sim state, z), physics. Plans are autoregressive (Sec. 3.4):
a plan of `plan_frames` is executed for `execute_frames`, then the next one, inpainted with
the latest `history_frames` *simulated* frames as its history, takes over, so motion of any
length is continuous and the plan follows what really happened in the physics. The
planner's first new frames need not continue the history's body and heading, so they are
eased out of it over `seam_blend_frames` (`core.actor.targets.blend_seam`). With
`drift_replan_m` set, a plan is also replaced early, by one sampled from the simulated
state, as soon as the body's error against it exceeds that distance (after at least
`drift_min_frames` of it): the plan follows the body instead of leaving it to fall.

With a planner pool, plans are computed in the background while the character keeps
tracking the current plan; the next plan is started `lookahead_frames` early and joined at
the frame that corresponds to the time that has passed since its history was taken, so
the stream never waits for the planner. A new instruction, new flags or a reset request a
plan at once, from the current simulated state; the first pose of the new plan streams as
soon as it is sampled (`docs/serving.md` has the measured latency).

Flags are followed in order: the current flag is inpainted as the plan's waypoint (the root
x, y of its last 25% of frames), and the next flag becomes the target once the pelvis is
within `waypoint_reach_m` of it. Falls (the head more than 0.5 m below the plan's head for
`fall_frames` frames in a row, `core.sim.falls`) and non-finite states reset the character
to standing where it was, facing where it faced; the session goes on and reports it.

A plan from standing (the first, and every one after a reset) is joined at its first frame:
while it is sampled the session streams the standing pose without simulating (`step`), so
the plan takes over from exactly the state it was made from, however long sampling takes.
That is what lets a session, live or offline, sample several plans from standing and
execute the one the tracker does best on (`standing_candidates`, `core.actor.plan_choice`).
An offline session can also choose where a plan continues the last
(`continuation_candidates`).

A push throws the paper's 2 kg box at the character; it is simulated with the box until the
box lands (at most `push_frames`). If the Actor has candidate trackers, those frames (and,
with the arbiter's `after_hit_steps`, that many after the box's last hit) are the look-ahead
arbiter's (`Actor.arbitrated_step`): each step hands it the plan's next frames (the last
repeated past the plan's end), and a step that simulated candidates ahead reports a
`look_ahead` event with the candidate it chose.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import jax
import numpy as np

from core.actor.actor import Actor
from core.actor.plan_choice import Chooser, choose_plan, state_at_join
from core.actor.targets import (
    blend_seam,
    frame_at,
    history_pace,
    plan_targets,
    ramp_clock,
    smooth_plan,
    waypoint_request,
)
from core.rotations import heading_angle
from core.sim.falls import body_error, has_fallen
from core.sim.perturbation import has_landed
from core.sim.simulator import humanoid_q, link_frames
from core.skills.arbiter import FIRST_CHOICE
from core.skills.tracker import TrackTarget

DEFAULT_INSTRUCTION = "a person stands still"


@dataclass(frozen=True)
class PlanResult:
    """A plan placed in the world, ready to be joined."""

    q: np.ndarray  # (T, 35) world frame; frames [0, k) are the history
    targets: TrackTarget  # (T, ...) FK of q
    history_frames: int  # k
    requested_at: int  # simulated frames of the session at the history's last frame
    generation: int  # command generation it was made for (stale plans are dropped)
    seconds: float  # wall time of sampling
    flag_index: int | None  # the flag it heads for, if any
    waypoint_xy: np.ndarray | None  # (2,) world [m] where it was inpainted to end
    candidates: int = 1  # plans sampled to choose it from (core.actor.plan_choice)
    candidate: int = 0  # which of them it is


@dataclass
class Frame:
    """One frame, as streamed: simulated, or standing by (`simulated`)."""

    index: int  # frames since the session started (streamed, simulated or standing by)
    time_s: float  # index / 30 [s]
    q: np.ndarray  # (35,) [m, rad]
    link_pos: np.ndarray  # (13, 3) [m]
    link_rot: np.ndarray  # (13, 4) wxyz
    flag_index: int | None  # the flag being headed for, None without flags / all reached
    events: list[dict[str, Any]] = field(default_factory=list)
    box: tuple[np.ndarray, np.ndarray] | None = None  # thrown box pos (3,) [m], rot (4,) wxyz
    simulated: bool = True  # False: standing by for a plan from standing, nothing simulated


def sample_plan(actor: Actor, instruction: str, history: np.ndarray,
                flag_xy: np.ndarray | None, key: jax.Array
                ) -> tuple[np.ndarray, np.ndarray | None]:
    """The plan a session samples: history (k, 35) world [m, rad] inpainted, towards the
    flag flag_xy (2,) world [m] if any (`waypoint_request` sizes it), else `plan_frames`,
    its first new frames eased out of the history (`blend_seam`), low-passed in time
    (`smooth_plan`) and its clock started at the history's pace (`ramp_clock`).
    Returns (q (T, 35) world, frames [0, k) the history; the inpainted waypoint (2,) world
    [m], None without a flag)."""
    c = actor.config
    waypoint, frames = None, c.plan_frames
    if flag_xy is not None:
        waypoint, frames = waypoint_request(history, flag_xy, c.waypoint_speed_m_s,
                                            actor.max_frames, c.min_plan_frames,
                                            c.path_ease_frames)
    plan = actor.planner.plan(instruction, frames, key, ddim_steps=c.ddim_steps,
                              guidance=c.guidance, history=history, waypoint=waypoint,
                              path_ease=c.path_ease_frames)
    waypoint_world = None if waypoint is None else np.asarray(
        plan.frame.xy_to_world(np.asarray(waypoint, np.float64)))
    blended = blend_seam(plan.in_world(), len(history), c.seam_blend_frames)
    smoothed = smooth_plan(blended, len(history), c.plan_smoothing_frames)
    return (ramp_clock(smoothed, len(history), c.start_ramp_frames, history_pace(history)),
            waypoint_world)


def first_plan_key(seed: int) -> jax.Array:
    """The key of the first plan of `Session(actor, seed)` (its first split of the seed)."""
    return jax.random.split(jax.random.PRNGKey(seed))[1]


class Session:
    """A character's simulation state, its plans and its pending commands."""

    def __init__(self, actor: Actor, seed: int = 0, instruction: str = DEFAULT_INSTRUCTION,
                 planner_pool: ThreadPoolExecutor | None = None,
                 on_plan: Callable[[PlanResult], None] | None = None,
                 standing_candidates: int = 1, continuation_candidates: int = 1,
                 chooser: Chooser = choose_plan) -> None:
        """on_plan: called (in the stepping thread) with every plan as it takes over.
        standing_candidates: plans sampled from standing (the first plan and every plan
        after a reset), of which the one the tracker does best on is executed
        (`core.actor.plan_choice.choice_key`: towards a flag, followed to its switch, then
        nearest the flag; 1: no choice).
        Live (`step`) the character stands by, not simulated, while they are sampled
        and simulated: each costs a plan and a rollout of the frames it would execute.
        continuation_candidates: the same for the plans that continue the current one when
        it reaches its switch frame, scored from the state the current plan is simulated
        ahead to. For offline sessions (`advance`) only: a live character joins such a plan
        where the elapsed wall time puts it, which no simulation ahead can know. chooser:
        samples and chooses (`choose_plan`'s signature; `bench.choice_rules` passes one
        that records)."""
        for name, count in (("standing_candidates", standing_candidates),
                            ("continuation_candidates", continuation_candidates)):
            if count < 1:
                raise ValueError(f"{name} must be >= 1, not {count}")
        self.actor = actor
        self._standing_candidates = standing_candidates
        self._continuation_candidates = continuation_candidates
        self._chooser = chooser
        self._on_plan = on_plan
        self.config = actor.config
        self._pool = planner_pool
        self._lock = threading.Lock()
        self._commands: list[tuple[str, Any]] = []
        self._key = jax.random.PRNGKey(seed)
        self.instruction = instruction
        self.waypoints: list[np.ndarray] = []
        self.flag_index = 0
        self.frame_index = 0
        self.simulated_frames = 0  # control steps simulated (frames standing by are not)
        self.plan: PlanResult | None = None
        self.plans_made = 0
        self.waited_s = 0.0  # wall time spent waiting for plans (`begin_step(wait_at_switch)`)
        self._cursor = 0  # plan frame the simulation is at
        self._generation = 0
        self._pending: Future | PlanResult | None = None
        self._pending_generation = -1
        self._pending_standing = False  # the pending plan starts from standing
        self._pending_drift = False  # the pending plan replaces one the body drifted from
        self._joined_cursor = 0  # the plan frame the current plan took over at
        self._drift = 0.0  # [m] body error against the plan at the last simulated frame
        self._fallen_frames = 0
        self._events: list[dict[str, Any]] = []
        self._reset_to(np.zeros(2), 0.0)

    # Commands: safe from any thread, applied at the start of the next step.
    def instruct(self, text: str) -> None:
        self._command("instruct", text)

    def set_waypoints(self, points: list[tuple[float, float]]) -> None:
        self._command("waypoints", [np.asarray(p, np.float64) for p in points])

    def push(self) -> None:
        self._command("push", None)

    def reset(self) -> None:
        self._command("reset", None)

    def _command(self, kind: str, value: Any) -> None:
        with self._lock:
            self._commands.append((kind, value))

    # Stepping: one thread only.
    def step(self) -> Frame:
        """Advance one control step (1/30 s) and return the new frame. While a plan from
        standing is being sampled the character stands by: the frame repeats the standing
        pose and nothing is simulated, so the plan takes over where it was made from."""
        target = self.begin_step()
        if self.standing_by:
            return self._stand_by()
        return self.end_step(target, *self._physics_step(target))

    def _physics_step(self, target: TrackTarget) -> tuple[Any, np.ndarray, np.ndarray,
                                                          np.ndarray]:
        """`Actor.step` towards `target`, or the arbiter's step after a push."""
        if not self.actor.arbitrates(self.state, self._arbiter_choice):
            self._arbiter_choice = FIRST_CHOICE
            return self.actor.step(self.state, target)
        state, q, pos, rot, self._arbiter_choice, compared = self.actor.arbitrated_step(
            self.state, self._targets_ahead(), self._arbiter_choice)
        if compared:
            self._event("look_ahead", candidate=int(self._arbiter_choice.candidate))
        return state, q, pos, rot

    def _targets_ahead(self) -> TrackTarget:
        """The arbiter's horizon of targets from this step's (time-major)."""
        horizon = self.config.arbiter.horizon
        if self.plan is None:
            return jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], horizon, axis=0),
                                self._hold)
        rows = np.minimum(np.arange(self._cursor, self._cursor + horizon), len(self.plan.q) - 1)
        return jax.tree.map(lambda x: x[rows], self.plan.targets)

    @property
    def standing_by(self) -> bool:
        """No plan yet since a reset, and one from standing is being sampled (a thrown box
        is in flight: the character is simulated)."""
        return (self.plan is None and self._pending is not None and self._pending_standing
                and not self.actor.has_box(self.state))

    @property
    def plan_cursor(self) -> int:
        """The frame of `plan` the last step's target was (meaningless without a plan)."""
        return self._cursor

    def _stand_by(self) -> Frame:
        self.frame_index += 1
        return self._frame(None, simulated=False)

    def _frame(self, box: tuple[np.ndarray, np.ndarray] | None, simulated: bool) -> Frame:
        """The frame of the present state, with the events since the last one."""
        events, self._events = self._events, []
        return Frame(self.frame_index, self.frame_index / 30.0, self.q, self.pos, self.rot,
                     self.current_flag, events, box, simulated)

    def begin_step(self, wait_at_switch: bool = False) -> TrackTarget:
        """The first half of `step`: apply commands, join plans and return the target of
        this control step. The caller steps the physics from `self.state` and passes the
        result to `end_step`.

        wait_at_switch: with a planner pool, wait for a pending plan when it is due (the
        current plan's switch frame, or no plan at all) instead of going on without it, so
        that where plans take over does not depend on how fast they were sampled.
        """
        self._apply_commands()
        self._join_plan(wait_at_switch and self._plan_due())
        if self._wants_next_plan():
            self._request_plan("drift" if self._drifted() else "continue")
            self._join_plan(wait_at_switch and self._join_at_once())
        return self._next_target()

    def end_step(self, target: TrackTarget, state: Any, q: np.ndarray, pos: np.ndarray,
                 rot: np.ndarray) -> Frame:
        """The second half of `step`: take the stepped physics state (with its q (35,),
        link pos (13, 3) and rot (13, 4) on the host), check it and return the frame."""
        self.frame_index += 1
        self.simulated_frames += 1
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(pos))):
            self._event("reset", reason="non-finite simulation state")
            xy, yaw = self.q[:2], float(heading_angle(self.q[3:7]))
            self._reset_to(xy, yaw)
            self._request_plan("reset")
        else:
            self.state, self.q, self.pos, self.rot = state, q, pos, rot
            self.history.append(q)
            if self.config.drift_replan_m > 0:
                self._drift = float(body_error(pos, np.asarray(target.links.pos)))
            self._check_fall(target)
            self._check_flag()
        box = self.actor.box_pose(self.state)
        if box is not None:
            self._box_frames -= 1
            # Landed, or out of time: simulate without it again (a box lying on the floor
            # changes the humanoid's contact forces, core.sim.perturbation.park).
            if self._box_frames <= 0 or bool(has_landed(box[0])):
                self.state = self.actor.settle(self.state)
        return self._frame(box, simulated=True)

    def advance(self, max_frames: int) -> list[Frame]:
        """Offline stepping (`core.actor.offline`): up to `max_frames` control steps, the
        frames up to the next replanning point run as one compiled rollout
        (`Actor.rollout`). The frames are the ones `step` would have made one by one.

        For a session whose commands were all given before the call. With a planner pool the
        next plan is sampled `lookahead_frames` ahead, while those frames are simulated, and
        joined exactly at the switch frame (`begin_step(wait_at_switch=True)`), so the result
        does not depend on timing either.
        """
        target = self.begin_step(wait_at_switch=True)
        if (self.plan is None or max_frames <= 1 or self.actor.has_box(self.state)
                or self.actor.arbitrates(self.state, self._arbiter_choice)):
            return [self.end_step(target, *self._physics_step(target))]
        first = self._cursor  # the plan frame `target` is
        # The last frame of this rollout: where the next plan is requested, or joined.
        end = self._switch_frame() - (0 if self._pending is not None else self._lead())
        count = min(max(end - first, 0) + 1, max_frames, self.actor.chunk_frames)
        rows = np.minimum(np.arange(first, first + count), len(self.plan.q) - 1)
        targets = jax.tree.map(lambda x: x[rows], self.plan.targets)
        flag = self.current_flag
        drift_from = None
        if self.config.drift_replan_m > 0 and self._pending is None:
            drift_from = max(self._joined_cursor + self.config.drift_min_frames - first, 0)
        state, q, pos, rot = self.actor.rollout(
            self.state, targets, self._fallen_frames,
            None if flag is None else self.waypoints[flag], drift_from)
        self._cursor = int(rows[len(q) - 1])
        frames = []
        for i in range(len(q)):
            frames.append(self.end_step(frame_at(targets, i), state, q[i], pos[i], rot[i]))
            if any(e["type"] in ("fell", "reset") for e in frames[-1].events):
                break  # the character was reset: later frames (none, normally) are void
        return frames

    @property
    def current_flag(self) -> int | None:
        return self.flag_index if self.flag_index < len(self.waypoints) else None

    def _apply_commands(self) -> None:
        with self._lock:
            commands, self._commands = self._commands, []
        for kind, value in commands:
            if kind == "instruct":
                self.instruction = value
                self._request_plan("instruction")
            elif kind == "waypoints":
                self.waypoints, self.flag_index = value, 0
                self._request_plan("waypoints")
            elif kind == "push":
                self._key, key = jax.random.split(self._key)
                self.state = self.actor.push(self.state, key)
                self._box_frames = self.config.push_frames
                self._event("push")
            elif kind == "reset":
                self._reset_to(np.zeros(2), 0.0)
                self._event("reset", reason="requested")
                self._request_plan("reset")

    def _reset_to(self, xy: np.ndarray, yaw: float) -> None:
        self.state = self.actor.standing(xy, yaw)
        q = np.asarray(humanoid_q(self.state))
        self.q = q
        self.pos, self.rot = (np.asarray(x) for x in link_frames(self.state))
        self.history: deque[np.ndarray] = deque([q], maxlen=self.config.history_frames)
        self.plan, self._fallen_frames, self._box_frames = None, 0, 0
        self._arbiter_choice = FIRST_CHOICE  # the arbiter's, after a push (Actor.arbitrated_step)
        self._hold = frame_at(plan_targets(np.stack([q, q])), 1)

    # Planning.
    def _request_plan(self, reason: str) -> None:
        """Start a plan from the current simulated state (newer requests win)."""
        self._generation += 1
        self._key, key = jax.random.split(self._key)
        history = np.stack(self.history)
        flag = self.current_flag
        flag_xy = None if flag is None else self.waypoints[flag]
        args = (self.instruction, history, flag, flag_xy, key, self._generation,
                self.simulated_frames, self.state, self._ahead(reason, flag_xy))
        self._pending_generation = self._generation
        self._pending_standing = len(history) == 1
        self._pending_drift = reason == "drift"
        self._event("planning", reason=reason)
        if isinstance(self._pending, Future):
            # Superseded: if it has not started, it never will (a shared pool would
            # otherwise sample every plan a flood of commands asked for).
            self._pending.cancel()
        if self._pool is None:
            self._pending = self._sample(*args)
        else:
            self._pending = self._pool.submit(self._sample, *args)

    def _sample(self, instruction: str, history: np.ndarray, flag: int | None,
                flag_xy: np.ndarray | None, key: jax.Array, generation: int,
                requested_at: int, state: Any,
                ahead: tuple[TrackTarget | None, int, np.ndarray | None] | None
                ) -> PlanResult:
        start = time.perf_counter()
        count, joined, elapsed = self._choice(len(history), state, ahead)
        q, waypoint_world, chosen = self._chooser(
            self.actor, joined, len(history),
            lambda k: sample_plan(self.actor, instruction, history, flag_xy, k), key, count,
            elapsed, flag_xy)
        return PlanResult(q, plan_targets(q), len(history), requested_at, generation,
                          time.perf_counter() - start, flag, waypoint_world, count, chosen)

    def _choice(self, history_frames: int, state: Any,
                ahead: tuple[TrackTarget | None, int, np.ndarray | None] | None
                ) -> tuple[int, Any, int]:
        """For a plan requested from `state` with `history_frames` history frames: (plans to
        sample and choose from, the state it takes over from, frames that will have passed
        since its history ended when it does)."""
        if self.actor.has_box(state):  # the box's flight is not simulated ahead
            return 1, state, 0
        if history_frames == 1:
            return self._standing_candidates, state, 0
        if ahead is None:
            return 1, state, 0
        targets, fallen, flag_xy = ahead
        joined = state_at_join(self.actor, state, targets, fallen, flag_xy)
        if joined is None:  # it falls or reaches the flag first: the plan will be dropped
            return 1, state, 0
        return self._continuation_candidates, joined, 0 if targets is None else len(
            targets.joints)

    def _ahead(self, reason: str, flag_xy: np.ndarray | None
               ) -> tuple[TrackTarget | None, int, np.ndarray | None] | None:
        """For a continuation plan of a choosing session: the current plan's targets still
        to run before its switch frame (None: none), the fallen-frame counter and the flag,
        from which `state_at_join` simulates the state the plan will take over from. None
        when the plan is not chosen: other requests are joined as soon as they are sampled."""
        if reason != "continue" or self._continuation_candidates == 1 or self.plan is None:
            return None
        rows = np.arange(self._cursor + 1, self._switch_frame() + 1)
        if len(rows) > self.actor.chunk_frames:
            return None  # more than one compiled rollout ahead: not worth it
        targets = None if len(rows) == 0 else jax.tree.map(lambda x: x[rows], self.plan.targets)
        return targets, self._fallen_frames, flag_xy

    def _join_plan(self, wait: bool = False) -> None:
        pending = self._pending
        if pending is None or (isinstance(pending, Future) and not pending.done() and not wait):
            return
        self._pending = None
        if isinstance(pending, Future):
            begin = time.perf_counter()
            result = pending.result()
            self.waited_s += time.perf_counter() - begin
        else:
            result = pending
        if result.generation != self._pending_generation:
            return  # superseded by a newer command
        # Plan frame k - 1 is the simulated frame `requested_at`; frames have passed since
        # (none for a plan from standing: the character stood by while it was sampled).
        cursor = result.history_frames - 1 + (self.simulated_frames - result.requested_at)
        self.plan, self._cursor = result, min(cursor, len(result.q) - 1)
        self._joined_cursor, self._drift = self._cursor, 0.0
        self.plans_made += 1
        if self._on_plan is not None:
            self._on_plan(result)
        choice = ({} if result.candidates == 1 else
                  {"candidate": result.candidate, "candidates": result.candidates})
        self._event("plan", seconds=round(result.seconds, 4), frames=len(result.q),
                    instruction=self.instruction, flag=result.flag_index, **choice)

    def _switch_frame(self) -> int:
        """The frame of the current plan at which the next one takes over."""
        return min(self.plan.history_frames - 1 + self.config.execute_frames,
                   len(self.plan.q) - 1)

    def _lead(self) -> int:
        """Frames before the switch at which the next plan is requested."""
        return self.config.lookahead_frames if self._pool is not None else 0

    def _join_at_once(self) -> bool:
        """The pending plan takes over as soon as it is there, not at a switch frame: there
        is no plan, or it replaces one the body drifted from."""
        return self.plan is None or (self._pending is not None and self._pending_drift)

    def _plan_due(self) -> bool:
        """The pending plan is needed now: it joins at once, or the switch frame is here."""
        return self._join_at_once() or self._cursor >= self._switch_frame()

    def _drifted(self) -> bool:
        """The body has left the current plan (`ActorConfig.drift_replan_m`)."""
        threshold = self.config.drift_replan_m
        return (threshold > 0 and self.plan is not None and self._drift > threshold
                and self._cursor - self._joined_cursor >= self.config.drift_min_frames)

    def _wants_next_plan(self) -> bool:
        if self._pending is not None:
            return False
        if self.plan is None:
            return True
        return self._cursor >= self._switch_frame() - self._lead() or self._drifted()

    def _next_target(self) -> TrackTarget:
        if self.plan is None:
            return self._hold
        self._cursor = min(self._cursor + 1, len(self.plan.q) - 1)
        return frame_at(self.plan.targets, self._cursor)

    # Monitoring.
    def _check_fall(self, target: TrackTarget) -> None:
        fallen = bool(has_fallen(self.pos, target.links.pos))
        self._fallen_frames = self._fallen_frames + 1 if fallen else 0
        if self._fallen_frames >= self.config.fall_frames:
            self._event("fell")
            self._reset_to(self.q[:2], float(heading_angle(self.q[3:7])))
            self._request_plan("fell")

    def _check_flag(self) -> None:
        flag = self.current_flag
        if flag is None:
            return
        if np.linalg.norm(self.q[:2] - self.waypoints[flag]) <= self.config.waypoint_reach_m:
            self._event("flag_reached", index=flag)
            self.flag_index += 1
            self._request_plan("next flag" if self.current_flag is not None else "flags done")

    def _event(self, kind: str, **data: Any) -> None:
        self._events.append({"type": kind, "frame": self.frame_index, **data})
