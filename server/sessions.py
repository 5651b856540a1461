"""Live characters: each a `core.actor.session.Session` stepped at 30 fps by its own thread.

    manager = SessionManager(actor, max_sessions=4, planner_workers=1)
    live = manager.open("websocket", on_frame=send)   # raises SessionCapError when full
    live.start()                                      # frames flow from now on
    live.session.instruct("a person waves")           # commands: any thread
    manager.close(live)                               # stops and joins the thread

Every live session (websocket or Viser tab) counts against one cap, and all of them share
one planner thread pool, so a flood of instructions from one client queues behind the
others' plans instead of multiplying the CPU load. Each frame goes to the session's
`on_frame` callback, called in the stepping thread: a listener must not block for long
(the websocket hands the frame to its event loop; Viser sends it from there).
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
    """One Session and the thread that steps it in real time."""

    def __init__(self, session_id: int, kind: str, session: Session,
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
        self._on_frame = on_frame
        self._on_error = on_error
        self._stop = threading.Event()
        self._step_s: deque[float] = deque(maxlen=FPS)
        self._sent_at: deque[float] = deque(maxlen=FPS + 1)
        self._plan_s: float | None = None
        self._frame = 0
        self._thread = threading.Thread(target=self._run, name=f"session-{session_id}",
                                        daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop stepping and wait for the thread (at most one step)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join()

    @property
    def running(self) -> bool:
        return self._thread.is_alive() and not self._stop.is_set()

    def stats(self) -> SessionStats:
        steps, sent = list(self._step_s), list(self._sent_at)
        step = sum(steps) / len(steps) if steps else 0.0
        fps = (len(sent) - 1) / (sent[-1] - sent[0]) if len(sent) > 1 and sent[-1] > sent[0] \
            else 0.0
        s = self.session
        return SessionStats(self._frame, fps, 1000.0 * step,
                            FRAME_PERIOD_S / step if step > 0 else 0.0, self._plan_s,
                            s.plans_made, s.instruction, s.current_flag, len(s.waypoints))

    def _run(self) -> None:
        next_at = time.monotonic()
        failures = 0
        while not self._stop.is_set():
            start = time.perf_counter()
            try:
                frame = self.session.step()
            except Exception as error:  # a failed plan or step: report, go on
                log.exception("session %d: step failed", self.id)
                failures += 1
                self._report(f"simulation step failed: {error}")
                if failures >= MAX_FAILURES:
                    self._report("session stopped after repeated failures")
                    self._stop.set()
                    break
                frame = None
            else:
                failures = 0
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
            next_at += FRAME_PERIOD_S
            delay = next_at - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -MAX_LAG_FRAMES * FRAME_PERIOD_S:
                next_at = time.monotonic()

    def _report(self, message: str) -> None:
        if self._on_error is not None:
            try:
                self._on_error(message)
            except Exception:
                log.exception("session %d: error listener failed", self.id)


class SessionManager:
    """Opens and closes live sessions under one cap, with one shared planner pool."""

    def __init__(self, actor: Actor, max_sessions: int, planner_workers: int = 1) -> None:
        self.actor = actor
        self.max_sessions = max_sessions
        self.pool = ThreadPoolExecutor(planner_workers, thread_name_prefix="planner")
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
            self._opening += 1  # the slot is held while the Session is built, unlocked
        try:
            session = Session(self.actor, seed=session_id, planner_pool=self.pool)
            live = LiveSession(session_id, kind, session, on_frame, on_error)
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
        self.pool.shutdown(wait=True, cancel_futures=True)
