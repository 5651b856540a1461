"""WS /ws: one live character per socket, its poses streamed at 30 fps as JSON.

Client -> server (JSON text): {"type": "instruct", "text": ...} | {"type": "waypoints",
"points": [[x, y], ...]} | {"type": "push"} | {"type": "reset"}; each valid one is answered
{"type": "accepted", "command": ...}, each bad one {"type": "error", "field", "message"}
and the stream goes on. Server -> client: {"type": "status", ...} on connect and once a
second, {"type": "frame", ...} 30 times a second. docs/api.md has the full schema.

A reader task and a sender task run per socket and the session ends as soon as either
does, so a client that leaves frees its session at once. When every session is taken the
socket is accepted, told why ({"type": "error", "code": "session_cap", ...}) and closed
with code 1013 (try again later).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from core.actor.session import Frame
from server.generation import rounded
from server.runtime import Runtime, WsRuntimeDep
from server.schemas import (
    InputError,
    InstructMessage,
    PushMessage,
    ResetMessage,
    WaypointsMessage,
    parse_client_message,
)
from server.sessions import LiveSession, SessionCapError
from server.settings import FPS

log = logging.getLogger(__name__)

router = APIRouter()

TRY_AGAIN_LATER = 1013  # websocket close code: the server is at capacity
OUTBOX_FRAMES = 2 * FPS  # frames a slow client may lag before the oldest are dropped
# Replies (errors, acknowledgements) a client may leave unread before it is disconnected:
# one that sends without reading would otherwise grow the server's memory without bound.
OUTBOX_MAX = 512
POLICY_VIOLATION = 1008
STATUS_PERIOD_S = 1.0


def frame_message(frame: Frame) -> str:
    """A frame as the JSON text streamed to clients."""
    return json.dumps({
        "type": "frame", "index": frame.index, "t": round(frame.time_s, 5),
        "root": {"pos": rounded(frame.q[:3]), "rot": rounded(frame.q[3:7])},
        "link_pos": rounded(frame.link_pos), "link_rot": rounded(frame.link_rot),
        "flag": frame.flag_index, "events": frame.events,
        "box": None if frame.box is None else {"pos": rounded(frame.box[0]),
                                                "rot": rounded(frame.box[1])},
    }, default=_plain)


def _plain(value: Any) -> Any:
    """json.dumps fallback for NumPy scalars and arrays in event data."""
    return value.tolist() if hasattr(value, "tolist") else str(value)


def status_message(live: LiveSession, runtime: Runtime, state: str = "running") -> str:
    stats = live.stats()
    return json.dumps({
        "type": "status", "state": state, "session": live.id, "fps_target": FPS,
        "frame": stats.frame, "fps": round(stats.fps, 2), "step_ms": round(stats.step_ms, 2),
        "sim_speed": round(stats.sim_speed, 2), "plan_s": stats.plan_s, "plans": stats.plans,
        "instruction": stats.instruction, "flag": stats.flag, "flags": stats.flags,
        "sessions": runtime.sessions.counts(),
    })


def error_message(field: str | None, message: str, **extra: Any) -> str:
    return json.dumps({"type": "error", "field": field, "message": message, **extra})


class Outbox:
    """Messages for one socket, filled from any thread, drained by the sender task; when a
    client reads too slowly the oldest frames are dropped (never status or errors)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._queue: asyncio.Queue[tuple[bool, str]] = asyncio.Queue()
        self._frames = 0

    def put_threadsafe(self, text: str, is_frame: bool = False) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: nobody to tell
            self._loop.call_soon_threadsafe(self.put, text, is_frame)

    def put(self, text: str, is_frame: bool = False) -> None:
        if is_frame:
            if self._frames >= OUTBOX_FRAMES:
                self._drop_oldest_frame()
            self._frames += 1
        self._queue.put_nowait((is_frame, text))

    def _drop_oldest_frame(self) -> None:
        kept: list[tuple[bool, str]] = []
        dropped = False
        while not self._queue.empty():
            item = self._queue.get_nowait()
            if item[0] and not dropped:
                dropped = True
                self._frames -= 1
            else:
                kept.append(item)
        for item in kept:
            self._queue.put_nowait(item)

    def backlog(self) -> int:
        """Messages waiting to be sent."""
        return self._queue.qsize()

    async def get(self) -> str:
        is_frame, text = await self._queue.get()
        if is_frame:
            self._frames -= 1
        return text


@router.websocket("/ws")
async def stream(websocket: WebSocket, runtime: WsRuntimeDep) -> None:
    await websocket.accept()
    outbox = Outbox(asyncio.get_running_loop())
    try:
        live = await asyncio.to_thread(
            runtime.sessions.open, "websocket",
            lambda frame: outbox.put_threadsafe(frame_message(frame), is_frame=True),
            lambda message: outbox.put_threadsafe(error_message(None, message)))
    except SessionCapError as full:
        await websocket.send_text(error_message(None, str(full), code="session_cap"))
        await websocket.close(code=TRY_AGAIN_LATER, reason="session cap reached")
        return
    try:
        outbox.put(status_message(live, runtime, "ready"))
        live.start()
        tasks = [asyncio.create_task(coroutine) for coroutine in (
            _read(websocket, live, runtime, outbox), _send(websocket, outbox),
            _report_status(live, runtime, outbox))]
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        await asyncio.gather(*pending, return_exceptions=True)
        for task in done:
            error = task.exception()
            if error is not None and not isinstance(error, WebSocketDisconnect):
                log.warning("websocket session %d ended: %r", live.id, error)
    finally:
        await asyncio.to_thread(runtime.sessions.close, live)
    with contextlib.suppress(Exception):  # the client may already be gone
        await websocket.close()


async def _read(websocket: WebSocket, live: LiveSession, runtime: Runtime,
                outbox: Outbox) -> None:
    """Apply client messages until the client leaves (or stops reading its replies)."""
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        if outbox.backlog() > OUTBOX_MAX:
            await websocket.close(code=POLICY_VIOLATION, reason="client is not reading")
            return
        text = message.get("text")
        if text is None:
            outbox.put(error_message("message", "binary messages are not accepted; send JSON "
                                                "text"))
            continue
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as error:
            outbox.put(error_message("message", f"malformed JSON: {error}"))
            continue
        try:
            command = parse_client_message(data, runtime.limits)
        except InputError as error:
            outbox.put(error_message(error.field, error.message))
            continue
        session = live.session
        if isinstance(command, InstructMessage):
            session.instruct(command.text)
        elif isinstance(command, WaypointsMessage):
            session.set_waypoints(command.points)
        elif isinstance(command, PushMessage):
            session.push()
        elif isinstance(command, ResetMessage):
            session.reset()
        outbox.put(json.dumps({"type": "accepted", "command": command.type}))


async def _send(websocket: WebSocket, outbox: Outbox) -> None:
    while True:
        await websocket.send_text(await outbox.get())


async def _report_status(live: LiveSession, runtime: Runtime, outbox: Outbox) -> None:
    """Status once a second; returns (ending the socket) if the session gave up."""
    while live.running:
        await asyncio.sleep(STATUS_PERIOD_S)
        outbox.put(status_message(live, runtime))
    outbox.put(status_message(live, runtime, "stopped"))
    await asyncio.sleep(STATUS_PERIOD_S)  # time for the sender to deliver it
