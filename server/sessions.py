"""Live characters: `core.actor.session.Session`s stepped at 30 fps by a few lane threads.

    manager = SessionManager(actor, max_sessions=4, planner_workers=1, lanes=2)
    live = manager.open("websocket", on_frame=send)   # raises SessionCapError when full
    live.start()                                      # frames flow from now on
    live.session.instruct("a person waves")           # commands: any thread
    manager.close(live)                               # stops it (waits out its step)

Every live session (websocket or Viser tab) counts against one cap, and all of them share
one planner thread pool, so a flood of instructions from one client queues behind the
others' plans instead of multiplying the CPU load. Each frame goes to the session's
`on_frame` callback, called in the stepping thread: a listener must not block for long
(the websocket hands the frame to its event loop; Viser sends it from there).
From standing (a new session, and after every fall or reset) each character stands by,
not simulated, until its plan has been sampled; with `standing_candidates` K > 1 it samples
K plans and executes the one the tracker does best on (`core.actor.session.Session`),
standing by while all K are sampled and simulated.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from core.actor.actor import Actor
from core.actor.session import Frame, Session
from server.settings import FPS

log = logging.getLogger(__name__)

FRAME_PERIOD_S = 1.0 / FPS
# A stream that fell this many frames behind (a slow CPU) restarts its clock rather than
# bursting frames to catch up.
MAX_LAG_FRAMES = 3
# Consecutive failing steps after which a session gives up (one failure is reported and
# the session goes on: a failed plan is dropped and the character keeps its last plan).
MAX_FAILURES = 30


class SessionCapError(RuntimeError):
    """All `max_sessions` live sessions are in use."""


@dataclass(frozen=True)
class SessionStats:
    """How a live session is doing, for status lines and /api/info."""

    frame: int  # frames simulated
    fps: float  # frames streamed per second, over the last second
    step_ms: float  # mean wall time of one control step (planning joins included) [ms]
    sim_speed: float  # simulation speed / real time if it ran flat out (frame period / step)
    plan_s: float | None  # wall time of the latest plan's sampling [s]
    plans: int  # plans made so far
    instruction: str
    flag: int | None  # the flag (index into the session's waypoints) headed for
    flags: int  # flags the session holds


class LiveSession:
    """One Session, stepped in real time by the manager's `Stepper` once started."""

    def __init__(self, session_id: int, kind: str, session: Session, stepper: Stepper,
                 on_frame: Callable[[Frame], None],
                 on_error: Callable[[str], None] | None = None) -> None:
        """Args:
            kind: "websocket" or "viser" (for counting).
            on_frame: called with every frame, in the stepping thread.
            on_error: called with a message when a step fails (the session goes on) or the
                session gives up after MAX_FAILURES failures in a row.
        """
        self.id = session_id
        self.kind = kind
        self.session = session
        self.lane = stepper
        self._on_frame = on_frame
        self._on_error = on_error
        self._started = False
        self._stop = threading.Event()
        self._failures = 0
        self._step_s: deque[float] = deque(maxlen=FPS)
        self._sent_at: deque[float] = deque(maxlen=FPS + 1)
        self._plan_s: float | None = None
        self._frame = 0

    def start(self) -> None:
        """Frames flow from the next stepping round on."""
        self._started = True
        self.lane.add(self)

    def stop(self) -> None:
        """Stop stepping; from any other thread, returns once no step of it is running."""
        self._stop.set()
        self.lane.remove(self)

    @property
    def running(self) -> bool:
        return self._started and not self._stop.is_set() and self.lane.alive

    def stats(self) -> SessionStats:
        steps, sent = list(self._step_s), list(self._sent_at)
        step = sum(steps) / len(steps) if steps else 0.0
        fps = (len(sent) - 1) / (sent[-1] - sent[0]) if len(sent) > 1 and sent[-1] > sent[0] \
            else 0.0
        s = self.session
        return SessionStats(self._frame, fps, 1000.0 * step,
                            FRAME_PERIOD_S / step if step > 0 else 0.0, self._plan_s,
                            s.plans_made, s.instruction, s.current_flag, len(s.waypoints))

    # Called by the stepper, in its thread.
    def _step(self) -> None:
        """One control step and its frame to the listener (a failure is reported)."""
        if self._stop.is_set():
            return
        start = time.perf_counter()
        try:
            frame = self.session.step()
        except Exception as error:
            self._failed(error)
            return
        self._failures = 0
        self._step_s.append(time.perf_counter() - start)
        self._frame = frame.index
        for event in frame.events:
            if event["type"] == "plan":
                self._plan_s = event["seconds"]
        try:
            self._on_frame(frame)
        except Exception:
            log.exception("session %d: frame listener failed", self.id)
        self._sent_at.append(time.monotonic())

    def _failed(self, error: Exception) -> None:
        """A failed plan or step: report it and go on, or give up after MAX_FAILURES."""
        log.error("session %d: step failed", self.id, exc_info=error)
        self._failures += 1
        self._report(f"simulation step failed: {error}")
        if self._failures >= MAX_FAILURES:
            self._report("session stopped after repeated failures")
            self.stop()

    def _report(self, message: str) -> None:
        if self._on_error is not None:
            try:
                self._on_error(message)
            except Exception:
                log.exception("session %d: error listener failed", self.id)


class Stepper:
    """A thread that steps its live sessions one after the other at 30 fps (a lane).

    The manager runs one lane per core (`lanes`): a control step is a few milliseconds of
    XLA work that releases the GIL, so two lanes step two characters at once, while one
    thread per session would leave the OS to interleave many threads (and the planner's)
    with no regard for the frame clock. A vmapped step of several characters was measured
    slower than stepping them in turn (docs/serving.md).
    """

    def __init__(self, name: str) -> None:
        self._lock = threading.Lock()  # guards the member list
        self._round = threading.Lock()  # held while a round runs
        self._members: list[LiveSession] = []
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() and not self._closed.is_set()

    def add(self, live: LiveSession) -> None:
        with self._lock:
            if live not in self._members:
                self._members.append(live)
        self._wake.set()

    def remove(self, live: LiveSession) -> None:
        with self._lock:
            if live in self._members:
                self._members.remove(live)
        if threading.current_thread() is not self._thread:
            with self._round:  # wait out a round that may still be stepping it
                pass

    def close(self) -> None:
        self._closed.set()
        self._wake.set()
        if threading.current_thread() is not self._thread:
            self._thread.join()

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._closed.is_set():
            with self._lock:
                members = list(self._members)
            if not members:
                self._wake.wait()
                self._wake.clear()
                next_at = time.monotonic()
                continue
            with self._round:
                for live in members:
                    live._step()
            next_at += FRAME_PERIOD_S
            delay = next_at - time.monotonic()
            if delay > 0:
                self._closed.wait(delay)
            elif delay < -MAX_LAG_FRAMES * FRAME_PERIOD_S:
                next_at = time.monotonic()


class SessionManager:
    """Opens and closes live sessions under one cap, with one shared planner pool."""

    def __init__(self, actor: Actor, max_sessions: int, planner_workers: int = 1,
                 lanes: int = 2, standing_candidates: int = 1) -> None:
        self.actor = actor
        self.max_sessions = max_sessions
        self.standing_candidates = standing_candidates
        self.pool = ThreadPoolExecutor(planner_workers, thread_name_prefix="planner")
        self.lanes = [Stepper(f"session-lane-{i}") for i in range(lanes)]
        self._lock = threading.Lock()
        self._sessions: dict[int, LiveSession] = {}
        self._opening = 0  # slots taken by sessions being built
        self._next_id = 0

    def open(self, kind: str, on_frame: Callable[[Frame], None],
             on_error: Callable[[str], None] | None = None) -> LiveSession:
        """A new character standing at the origin, not yet stepping (call `start` once the
        listener is ready); raises SessionCapError when full. Blocks for a few milliseconds
        (the standing state is computed)."""
        with self._lock:
            if len(self._sessions) + self._opening >= self.max_sessions:
                raise SessionCapError(f"refused: session cap reached ({self.max_sessions} "
                                     "live sessions, websocket and Viser tabs together); "
                                     "try again when one closes")
            session_id = self._next_id
            self._next_id += 1
            lane = min(self.lanes, key=lambda stepper: sum(
                live.lane is stepper for live in self._sessions.values()))
            self._opening += 1  # the slot is held while the Session is built, unlocked
        try:
            session = Session(self.actor, seed=session_id, planner_pool=self.pool,
                              standing_candidates=self.standing_candidates)
            live = LiveSession(session_id, kind, session, lane, on_frame, on_error)
            with self._lock:
                self._sessions[session_id] = live
        finally:
            with self._lock:
                self._opening -= 1
        return live

    def close(self, live: LiveSession) -> None:
        """Free a session's slot and stop it (closing twice is harmless)."""
        with self._lock:
            self._sessions.pop(live.id, None)
        live.stop()

    def live(self, kind: str | None = None) -> list[LiveSession]:
        """The open sessions (of one kind: "websocket" or "viser"), oldest first."""
        with self._lock:
            return [s for s in self._sessions.values() if kind is None or s.kind == kind]

    def counts(self) -> dict[str, int]:
        """{"in_use", "max", "websocket", "viser"}."""
        with self._lock:
            kinds = [s.kind for s in self._sessions.values()]
            in_use = len(self._sessions) + self._opening
        return {"in_use": in_use, "max": self.max_sessions,
                "websocket": kinds.count("websocket"), "viser": kinds.count("viser")}

    def shutdown(self) -> None:
        """Stop every session and the planner pool."""
        for live in self.live():
            self.close(live)
        for lane in self.lanes:
            lane.close()
        self.pool.shutdown(wait=True, cancel_futures=True)
