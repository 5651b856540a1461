"""The REST and websocket API: valid requests, every kind of bad input, streaming, the cap.

In-process requests go through FastAPI's TestClient; streaming, disconnects and the session
cap use a real websocket client against a real uvicorn server on loopback.
"""

from __future__ import annotations

import asyncio
import json
import os
import time

import numpy as np
import pytest
import websockets
from fastapi.testclient import TestClient
from pydantic import ValidationError

from core.sim.assist import AssistConfig
from server.__main__ import parse_settings
from server.app import MAX_BODY_BYTES, create_app
from server.runtime import load_actor
from server.schemas import Limits
from server.ws import TRY_AGAIN_LATER
from tests.live_server import live_server, loopback_settings

GOOD = {"instruction": "a person walks forward", "seconds": 1.0}


@pytest.fixture(scope="module")
def client(server_actor):
    app = create_app(loopback_settings(max_sessions=2), actor_factory=lambda s, r: server_actor,
                     report=lambda line: None)
    with TestClient(app) as client:
        yield client


def test_health_info_and_pages(client: TestClient) -> None:
    assert client.get("/health").json() == {"status": "ok"}
    info = client.get("/api/info").json()
    assert {"jax", "brax", "flax", "viser", "fastapi"} <= set(info["versions"])
    assert info["settings"]["max_sessions"] == 2
    assert info["sessions"] == {"in_use": 0, "max": 2, "websocket": 0, "viser": 0}
    assert "model" in info["planner"]["config"] and "skill" in info["tracker"]["config"]
    assert info["actor"]["ddim_steps"] == 4
    assert set(info["warm_up_s"]) >= {"planner", "tracker"}
    assert info["cpu_cores"] == sorted(os.sched_getaffinity(0))
    landing = client.get("/")
    assert landing.status_code == 200 and "/ws.html" in landing.text
    assert "new WebSocket" in client.get("/ws.html").text
    doc = client.get("/api.md")
    assert doc.headers["content-type"].startswith("text/markdown") and "WS /ws" in doc.text
    assert client.get("/docs").status_code == 200
    assert "/generate" in client.get("/openapi.json").json()["paths"]


def test_generate_returns_the_simulated_motion(client: TestClient) -> None:
    reply = client.post("/generate", json={**GOOD, "waypoints": [[0.5, 0.0]], "seed": 3})
    assert reply.status_code == 200, reply.text
    body = reply.json()
    motion = body["motion"]
    frames = 31  # 1 s at 30 fps and the start frame
    pos, rot = np.array(motion["link_pos"]), np.array(motion["link_rot"])
    assert pos.shape == (frames, 13, 3) and rot.shape == (frames, 13, 4)
    assert np.all(np.isfinite(pos)) and np.allclose(np.linalg.norm(rot, axis=-1), 1, atol=1e-3)
    assert np.all(np.diff(motion["t"]) > 0) and motion["fps"] == 30
    assert motion["link_names"][0] == "pelvis"
    np.testing.assert_allclose(motion["root"]["pos"], pos[:, 0], atol=1e-4)
    assert body["plans"] and np.array(body["plans"][0]["q"]).shape[1] == 35
    (outcome,) = body["waypoints"]
    assert outcome["point"] == [0.5, 0.0] and outcome["closest_m"] >= 0
    assert outcome["reached"] == (outcome["frame"] is not None)
    assert body["timings"]["total_s"] > 0 and body["instruction"] == GOOD["instruction"]
    # The server's default: the first plan, from standing, chosen among 4.
    assert body["plans"][0]["candidates"] == 4 and 0 <= body["plans"][0]["candidate"] < 4


def test_a_generate_request_can_ask_for_one_plan_without_a_choice(client: TestClient) -> None:
    request = {**GOOD, "waypoints": [[0.5, 0.0]], "seed": 3}
    one = client.post("/generate", json={**request, "plan_candidates": 1})
    assert one.status_code == 200, one.text
    assert all(plan["candidates"] == 1 and plan["candidate"] == 0
               for plan in one.json()["plans"])
    again = client.post("/generate", json={**request, "plan_candidates": 1}).json()
    assert again["motion"]["link_pos"] == one.json()["motion"]["link_pos"]  # seeded


def _json(text: str) -> dict:
    return {"content": text, "headers": {"content-type": "application/json"}}


BAD_REQUESTS = {
    "empty instruction": ({"json": {"instruction": ""}}, "instruction"),
    "white space": ({"json": {"instruction": " \t\n "}}, "instruction"),
    "too long": ({"json": {"instruction": "walk " * 100}}, "instruction"),
    "missing instruction": ({"json": {"seconds": 2}}, "instruction"),
    "instruction not text": ({"json": {"instruction": 5}}, "instruction"),
    "too many waypoints": ({"json": {**GOOD, "waypoints": [[1, 1]] * 17}}, "waypoints"),
    "waypoint out of range": ({"json": {**GOOD, "waypoints": [[1, 1], [0, -51]]}},
                              "waypoints.1.1"),
    "waypoint NaN": (_json('{"instruction": "walk", "waypoints": [[NaN, 0]]}'),
                     "waypoints.0.0"),
    "waypoint Infinity": (_json('{"instruction": "walk", "waypoints": [[0, -Infinity]]}'),
                          "waypoints.0.1"),
    "waypoint overflow": (_json('{"instruction": "walk", "waypoints": [[1e999, 0]]}'),
                          "waypoints.0.0"),
    "waypoint of 3 numbers": ({"json": {**GOOD, "waypoints": [[1, 2, 3]]}}, "waypoints.0"),
    "waypoint text": ({"json": {**GOOD, "waypoints": [["1", 2]]}}, "waypoints.0.0"),
    "waypoint bool": ({"json": {**GOOD, "waypoints": [[True, 2]]}}, "waypoints.0.0"),
    "waypoints not a list": ({"json": {**GOOD, "waypoints": 3}}, "waypoints"),
    "zero seconds": ({"json": {**GOOD, "seconds": 0}}, "seconds"),
    "no plan candidates": ({"json": {**GOOD, "plan_candidates": 0}}, "plan_candidates"),
    "too many plan candidates": ({"json": {**GOOD, "plan_candidates": 9}}, "plan_candidates"),
    "too many seconds": ({"json": {**GOOD, "seconds": 1e6}}, "seconds"),
    "seconds NaN": (_json('{"instruction": "walk", "seconds": NaN}'), "seconds"),
    "negative seed": ({"json": {**GOOD, "seed": -1}}, "seed"),
    "seed text": ({"json": {**GOOD, "seed": "1"}}, "seed"),
    "unknown field": ({"json": {**GOOD, "speed": 2}}, "speed"),
    "malformed JSON": (_json('{"instruction": "walk",'), "body"),
    "not an object": ({"json": ["walk"]}, "body"),
}


@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_bad_generate_requests_get_422_naming_the_field(client: TestClient, case: str) -> None:
    kwargs, field = BAD_REQUESTS[case]
    reply = client.post("/generate", **kwargs)
    assert reply.status_code == 422, reply.text
    locations = [".".join(str(p) for p in d["loc"][1:]) or "body" for d in reply.json()["detail"]]
    assert any(loc == field or loc.startswith(field + ".") for loc in locations), locations


def test_oversized_body_gets_413_and_the_server_keeps_running(client: TestClient) -> None:
    reply = client.post("/generate", **_json(json.dumps(
        {"instruction": "a" * (MAX_BODY_BYTES + 10)})))
    assert reply.status_code == 413
    assert client.get("/health").status_code == 200


BAD_MESSAGES = {
    "malformed JSON": ('{"type": "instruct", ', "message"),
    "not an object": ("[1, 2]", "message"),
    "unknown type": ('{"type": "fly"}', "type"),
    "no type": ('{"text": "walk"}', "type"),
    "empty text": ('{"type": "instruct", "text": "   "}', "text"),
    "long text": (json.dumps({"type": "instruct", "text": "x" * 301}), "text"),
    "text not a string": ('{"type": "instruct", "text": 3}', "text"),
    "extra field": ('{"type": "push", "force": 9}', "force"),
    "NaN point": ('{"type": "waypoints", "points": [[NaN, 1]]}', "points.0.0"),
    "far point": ('{"type": "waypoints", "points": [[0, 1], [50.5, 0]]}', "points.1.0"),
    "too many points": (json.dumps({"type": "waypoints", "points": [[0, 0]] * 17}), "points"),
    "point text": ('{"type": "waypoints", "points": [["a", 1]]}', "points.0.0"),
    "deep nesting": ("[" * 100_000, "message"),
}


def test_bad_websocket_messages_get_errors_and_the_stream_goes_on(client: TestClient) -> None:
    with client.websocket_connect("/ws") as ws:
        assert ws.receive_json()["state"] == "ready"
        for text, field in BAD_MESSAGES.values():
            ws.send_text(text[:60_000])
            assert _next_of(ws, "error")["field"] == field, text[:80]
        ws.send_bytes(b"\x00\xff garbage")
        assert _next_of(ws, "error")["field"] == "message"
        ws.send_text('{"type": "waypoints", "points": [[1.5, -2]]}')
        assert _next_of(ws, "accepted")["command"] == "waypoints"
        for command in ("push", "reset"):
            ws.send_text(json.dumps({"type": command}))
            assert _next_of(ws, "accepted")["command"] == command
        assert _next_of(ws, "frame")["index"] > 0


def test_frames_carry_the_thrown_box_after_a_push(client: TestClient) -> None:
    with client.websocket_connect("/ws") as ws:
        assert ws.receive_json()["state"] == "ready"
        assert _next_of(ws, "frame")["box"] is None
        ws.send_text('{"type": "push"}')
        assert _next_of(ws, "accepted")["command"] == "push"
        for _ in range(200):
            frame = _next_of(ws, "frame")
            if frame["box"] is not None:
                break
        box = frame["box"]
        assert len(box["pos"]) == 3 and len(box["rot"]) == 4
        assert np.linalg.norm(np.subtract(box["pos"][:2], frame["root"]["pos"][:2])) < 3.0


def _next_of(ws, kind: str) -> dict:
    """The next message of type `kind`, skipping frames and status."""
    for _ in range(10_000):
        message = ws.receive_json()
        if message["type"] == kind:
            return message
        assert message["type"] in ("frame", "status"), message
    raise AssertionError(f"no {kind} message")


# A real server on loopback.
@pytest.fixture(scope="module")
def loopback(server_actor):
    settings = loopback_settings(max_sessions=2)
    with live_server(settings, server_actor) as app:
        yield f"ws://{settings.host}:{settings.api_port}/ws", app.state.runtime


async def sessions_drop_to(runtime, count: int) -> None:
    """Until the server has noticed closed sockets (it takes a moment after the close)."""
    deadline = time.monotonic() + 5
    while runtime.sessions.counts()["in_use"] > count:
        assert time.monotonic() < deadline, runtime.sessions.counts()
        await asyncio.sleep(0.05)


def test_streams_frames_with_increasing_timestamps(loopback) -> None:
    url, runtime = loopback

    async def run() -> list[dict]:
        await sessions_drop_to(runtime, 1)
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps({"type": "instruct", "text": "a person runs forward"}))
            frames = []
            while len(frames) < 60:
                message = json.loads(await asyncio.wait_for(ws.recv(), 30))
                if message["type"] == "frame":
                    frames.append(message)
            return frames

    frames = asyncio.run(run())
    assert np.all(np.diff([f["t"] for f in frames]) > 0)
    assert np.all(np.diff([f["index"] for f in frames]) >= 1)
    assert np.array(frames[-1]["link_pos"]).shape == (13, 3)
    events = [e["type"] for f in frames for e in f["events"]]
    assert "plan" in events


def test_disconnect_frees_the_session_and_the_cap_refuses(loopback) -> None:
    url, runtime = loopback

    async def run() -> None:
        await sessions_drop_to(runtime, 0)  # the previous test's socket may still be closing
        first = await websockets.connect(url)
        second = await websockets.connect(url)
        for ws in (first, second):
            assert json.loads(await ws.recv())["state"] == "ready"
        # A third is refused, clearly.
        async with websockets.connect(url) as third:
            refusal = json.loads(await third.recv())
            assert refusal["code"] == "session_cap" and "session cap" in refusal["message"]
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await third.recv()
            assert closed.value.rcvd.code == TRY_AGAIN_LATER
        # A client that vanishes mid-stream (no closing handshake) frees its slot.
        await second.recv()
        second.transport.abort()
        await sessions_drop_to(runtime, 1)
        async with websockets.connect(url) as again:
            assert json.loads(await again.recv())["state"] == "ready"
        await first.close()

    asyncio.run(run())


def test_an_oversized_message_closes_only_its_own_socket(loopback) -> None:
    url, runtime = loopback

    async def run() -> None:
        await sessions_drop_to(runtime, 0)
        async with websockets.connect(url) as witness, websockets.connect(url) as big:
            for ws in (witness, big):
                assert json.loads(await ws.recv())["state"] == "ready"
            await big.send(json.dumps({"type": "instruct", "text": "x" * 70_000}))
            with pytest.raises(websockets.ConnectionClosed) as closed:
                while True:
                    await big.recv()
            assert closed.value.rcvd.code == 1009  # message too big
            before = None
            while before is None or before["type"] != "frame":
                before = json.loads(await witness.recv())
            after = json.loads(await witness.recv())
            while after["type"] != "frame":
                after = json.loads(await witness.recv())
            assert after["index"] > before["index"]

    asyncio.run(run())


def test_limits_name_the_configured_bounds() -> None:
    limits = Limits(max_instruction_chars=5, max_waypoints=1, max_seconds=2.0,
                    coordinate_bound_m=3.0)
    assert limits.instruction("  walk ") == "walk"
    with pytest.raises(ValueError, match="at most 5"):
        limits.instruction("walk on")
    with pytest.raises(ValueError, match=r"waypoints\.0\.1"):
        limits.waypoints([(0.0, 3.5)])


def test_the_root_assist_is_off_and_plans_from_standing_are_chosen_among_4(checkpoints) -> None:
    assert parse_settings([]).assist_force == 0.0
    settings = parse_settings(["--assist-force", "100", "--assist-torque", "50",
                               "--max-sessions", "1"])
    lines: list[str] = []
    actor = load_actor(settings.model_copy(update={"planner_dir": checkpoints / "planner",
                                                   "tracker_dir": checkpoints / "tracker"}),
                       lines.append)
    assert actor.config.assist == AssistConfig(max_force=100.0, max_torque=50.0)
    assert any("not physical" in line for line in lines)
    assert actor.config.standing_plan_candidates == 4
    assert actor.config.continuation_plan_candidates == 1
    assert any("among 4 plans from standing" in line for line in lines)
    assert actor.config.drift_replan_m == 0.0
    choosing = parse_settings(["--standing-plan-candidates", "3",
                               "--continuation-plan-candidates", "2", "--drift-replan", "1.25"])
    chooser = load_actor(settings.model_copy(update={
        "planner_dir": checkpoints / "planner", "tracker_dir": checkpoints / "tracker",
        "standing_plan_candidates": choosing.standing_plan_candidates,
        "continuation_plan_candidates": choosing.continuation_plan_candidates,
        "drift_replan_m": choosing.drift_replan_m}), lines.append)
    assert chooser.config.standing_plan_candidates == 3
    assert chooser.config.continuation_plan_candidates == 2
    assert any("among 3 plans from standing" in line for line in lines)
    assert any("among 2 plans where a plan continues" in line for line in lines)
    assert chooser.config.drift_replan_m == 1.25
    assert any("drifts 1.25 m" in line for line in lines)
    for flag, name in (("--standing-plan-candidates", "standing_plan_candidates"),
                       ("--continuation-plan-candidates", "continuation_plan_candidates")):
        with pytest.raises(ValidationError, match=name):
            parse_settings([flag, "0"])
    with pytest.raises(ValidationError, match="assist_force"):
        parse_settings(["--assist-force", "-1"])
    with pytest.raises(ValidationError, match="drift_replan_m"):
        parse_settings(["--drift-replan", "-0.5"])


def test_live_sessions_do_not_choose_unless_asked(client: TestClient) -> None:
    assert parse_settings([]).live_plan_candidates == 1
    assert client.app.state.runtime.sessions.standing_candidates == 1
    assert parse_settings(["--live-plan-candidates", "3"]).live_plan_candidates == 3
    with pytest.raises(ValidationError, match="live_plan_candidates"):
        parse_settings(["--live-plan-candidates", "0"])
