"""Live sessions: real-time stepping, the shared cap, and one flooding client not starving
the shared planner pool."""

from __future__ import annotations

import threading
import time

import pytest

from server.sessions import FRAME_PERIOD_S, SessionCapError, SessionManager


def test_sessions_step_in_real_time_under_one_cap(server_actor) -> None:
    manager = SessionManager(server_actor, max_sessions=2)
    frames: list[float] = []
    try:
        live = manager.open("websocket", lambda frame: frames.append(frame.time_s))
        other = manager.open("viser", lambda frame: None)
        with pytest.raises(SessionCapError, match="session cap"):
            manager.open("websocket", lambda frame: None)
        assert manager.counts() == {"in_use": 2, "max": 2, "websocket": 1, "viser": 1}
        assert frames == []  # nothing streams before start()
        live.start()
        start = time.monotonic()
        while len(frames) < 15 and time.monotonic() - start < 60:
            time.sleep(0.01)
        elapsed = time.monotonic() - start
        assert len(frames) >= 15
        # Paced: never faster than 30 frames per second.
        assert elapsed >= 14 * FRAME_PERIOD_S
        assert frames == sorted(frames)
        manager.close(other)
        assert manager.counts()["in_use"] == 1
        manager.open("viser", lambda frame: None)  # the freed slot is usable again
        assert live.stats().frame >= 15
    finally:
        manager.shutdown()
    assert manager.counts()["in_use"] == 0


def test_a_flood_of_instructions_samples_only_the_latest(server_actor) -> None:
    manager = SessionManager(server_actor, max_sessions=1)
    gate = threading.Event()
    sampled: list[str] = []
    try:
        live = manager.open("websocket", lambda frame: None)
        session = live.session
        original = session._sample

        def counting(instruction, *args):
            sampled.append(instruction)
            return original(instruction, *args)

        session._sample = counting
        manager.pool.submit(gate.wait)  # the planner thread is busy
        for i in range(20):
            session.instruct(f"a person walks {i}")
        session.step()  # applies the 20 commands: 20 requests, 19 superseded
        gate.set()
        deadline = time.monotonic() + 60
        while session.plans_made == 0 and time.monotonic() < deadline:
            session.step()
        assert session.instruction == "a person walks 19"
        assert sampled == ["a person walks 19"]
    finally:
        gate.set()
        manager.shutdown()


def test_live_sessions_choose_their_plans_from_standing(server_actor) -> None:
    """A manager's sessions sample `standing_candidates` plans from standing and stand by,
    unsimulated, until the chosen one takes over."""
    manager = SessionManager(server_actor, max_sessions=1, standing_candidates=3)
    try:
        session = manager.open("websocket", lambda frame: None).session
        frames = []
        deadline = time.monotonic() + 120
        while session.plans_made == 0 and time.monotonic() < deadline:
            frames.append(session.step())
        plan = next(e for f in frames for e in f.events if e["type"] == "plan")
        assert plan["candidates"] == 3
        assert not any(f.simulated for f in frames[:-1]) and frames[-1].simulated
    finally:
        manager.shutdown()
