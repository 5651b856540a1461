"""The server as its clients see it: latency, stream rate, /generate time, bad input.

    .venv/bin/python -m bench.serving [--json] [--trials 10] [--window 5]

Starts the real server (`python -m server`, its own process, free loopback ports, the
checkpoints of the usual settings: INSACTOR_PLANNER_DIR / INSACTOR_TRACKER_DIR apply),
drives it over HTTP and websockets, stops it, and prints tables; with --json the last line
is one JSON object:

- first_pose_s_p50 / _p95: an instruction sent on a live socket -> the first frame whose
  events include the plan made for it (what a user waits for before the motion changes);
- fps_1_session, fps_4_sessions_min: frames received per second with one live socket, and
  the slowest of four at once;
- generate_6s_seconds: wall time of POST /generate for 6 s of motion, the median of
  GENERATE_SEEDS requests (seeds differ, so do the motions; all of them are listed), with
  the server's plan choice (generate_plan_candidates plans from standing);
  generate_6s_seconds_one_plan: the same requests asking for one plan (no choice);
- bad_inputs_tried / bad_inputs_crashed: malformed and out-of-range REST bodies and
  websocket messages sent while another socket streams; "crashed" counts any that did not
  get a 4xx / error message, stopped the other stream, or took the server down.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO

import httpx
import numpy as np
import websockets

from core.viz.render_character import free_loopback_port

ROOT = Path(__file__).resolve().parents[1]
GENERATE_SEEDS = (0, 1, 2, 3, 4)  # one timed POST /generate each
START_TIMEOUT_S = 900.0  # the first start compiles everything (cached afterwards)
INSTRUCTIONS = ("a person walks forward", "a person runs", "someone jumps up",
                "a person waves with the right hand", "a person kicks", "a person turns left",
                "a person walks backwards", "a person punches", "a person crawls",
                "a person stands still")

BAD_BODIES = [
    {"instruction": ""}, {"instruction": "   "}, {"instruction": "x" * 5000},
    {"seconds": 2}, {"instruction": 7}, {"instruction": None},
    {"instruction": "walk", "waypoints": [[0, 0]] * 100},
    {"instruction": "walk", "waypoints": [[1e6, 0]]},
    {"instruction": "walk", "waypoints": [[0, 1, 2]]},
    {"instruction": "walk", "waypoints": [["a", "b"]]},
    {"instruction": "walk", "waypoints": "everywhere"},
    {"instruction": "walk", "seconds": -3}, {"instruction": "walk", "seconds": 1e9},
    {"instruction": "walk", "seed": -5}, {"instruction": "walk", "seed": 2**70},
    {"instruction": "walk", "unknown": True}, [1, 2, 3], "walk", 42, None,
]
BAD_RAW_BODIES = [
    b'{"instruction": "walk", "waypoints": [[NaN, 0]]}',
    b'{"instruction": "walk", "seconds": Infinity}',
    b'{"instruction": "walk", "waypoints": [[1e999, 0]]}',
    b'{"instruction": ', b"\xff\xfe\x00garbage", b"[" * 50_000, b"", b"x" * 200_000,
]
BAD_WS_TEXT = [
    "{", "[]", "null", "42", '"instruct"', '{"type": "teleport"}', '{"text": "walk"}',
    '{"type": "instruct"}', '{"type": "instruct", "text": ""}',
    '{"type": "instruct", "text": 5}', json.dumps({"type": "instruct", "text": "y" * 1000}),
    '{"type": "waypoints", "points": [[NaN, 0]]}', '{"type": "waypoints", "points": [[0, 99]]}',
    '{"type": "waypoints", "points": "north"}', json.dumps({"type": "waypoints",
                                                            "points": [[0, 0]] * 50}),
    '{"type": "push", "strength": 100}', '{"type": "reset", "to": [1, 2]}', "[" * 30_000,
]
BAD_WS_BINARY = [b"\x00\x01\x02", b"\xff" * 1000]


def start_server(api_port: int, viser_port: int, max_sessions: int,
                 log: IO[bytes]) -> subprocess.Popen:
    """`python -m server` with its output going to `log` (a pipe nobody read would fill up
    and stall it)."""
    command = [sys.executable, "-m", "server", "--api-port", str(api_port), "--viser-port",
               str(viser_port), "--max-sessions", str(max_sessions)]
    return subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def log_tail(log: IO[bytes], chars: int = 3000) -> str:
    log.seek(0)
    return log.read().decode(errors="replace")[-chars:]


def wait_healthy(base: str, server: subprocess.Popen, log: IO[bytes]) -> float:
    start = time.perf_counter()
    while time.perf_counter() - start < START_TIMEOUT_S:
        if server.poll() is not None:
            raise RuntimeError(f"the server exited ({server.returncode}):\n{log_tail(log)}")
        try:
            if httpx.get(base + "/health", timeout=2).status_code == 200:
                return time.perf_counter() - start
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise TimeoutError("the server did not become healthy")


def wait_sessions_closed(base: str, timeout: float = 30.0) -> None:
    """Until the server has noticed that the previous phase's sockets closed."""
    deadline = time.perf_counter() + timeout
    while httpx.get(base + "/api/info").json()["sessions"]["in_use"] > 0:
        if time.perf_counter() > deadline:
            raise TimeoutError("sessions of closed sockets were not freed")
        time.sleep(0.1)


async def next_frame(ws: websockets.ClientConnection, timeout: float = 30.0) -> dict:
    while True:
        message = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        if message["type"] == "frame":
            return message


async def first_pose_latency(url: str, trials: int) -> list[float]:
    """Seconds from sending each instruction to the first frame carrying its plan."""
    latencies = []
    async with websockets.connect(url) as ws:
        await next_frame(ws)
        for i in range(trials):
            text = f"{INSTRUCTIONS[i % len(INSTRUCTIONS)]} ({i})"
            sent = time.perf_counter()
            await ws.send(json.dumps({"type": "instruct", "text": text}))
            while True:
                frame = await next_frame(ws)
                if any(e["type"] == "plan" and e.get("instruction") == text
                       for e in frame["events"]):
                    latencies.append(time.perf_counter() - sent)
                    break
            for _ in range(30):  # a second of motion before the next one
                await next_frame(ws)
    return latencies


async def stream_rates(url: str, sockets: int, window_s: float) -> list[float]:
    """Frames per second received on each of `sockets` concurrent sockets."""

    async def one(i: int) -> float:
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps({"type": "instruct", "text": INSTRUCTIONS[i]}))
            for _ in range(30):  # settle: the first plan, JIT-free steady state
                await next_frame(ws)
            start, frames = time.perf_counter(), 0
            while time.perf_counter() - start < window_s:
                await next_frame(ws)
                frames += 1
            return frames / (time.perf_counter() - start)

    return list(await asyncio.gather(*(one(i) for i in range(sockets))))


async def bad_inputs(base: str, url: str) -> tuple[int, int, list[str]]:
    """Send every bad input while a witness socket streams; returns (tried, crashed,
    descriptions of the crashes)."""
    tried, failures = 0, []
    async with websockets.connect(url) as witness, httpx.AsyncClient(base_url=base,
                                                                       timeout=60) as http:
        await next_frame(witness)

        async def witness_alive() -> bool:
            try:
                await next_frame(witness, timeout=10)
                return (await http.get("/health")).status_code == 200
            except Exception:
                return False

        for body in BAD_BODIES:
            tried += 1
            reply = await http.post("/generate", json=body)
            if not 400 <= reply.status_code < 500 or not await witness_alive():
                failures.append(f"POST {json.dumps(body)[:60]} -> {reply.status_code}")
        for raw in BAD_RAW_BODIES:
            tried += 1
            reply = await http.post("/generate", content=raw,
                                    headers={"content-type": "application/json"})
            if not 400 <= reply.status_code < 500 or not await witness_alive():
                failures.append(f"POST raw {raw[:40]!r} -> {reply.status_code}")
        async with websockets.connect(url) as ws:
            for message in [*BAD_WS_TEXT, *BAD_WS_BINARY]:
                tried += 1
                await ws.send(message)
                answer = None
                while answer is None:
                    reply = json.loads(await asyncio.wait_for(ws.recv(), 30))
                    if reply["type"] in ("error", "accepted"):
                        answer = reply
                if answer["type"] != "error" or not await witness_alive():
                    failures.append(f"WS {str(message)[:60]} -> {answer}")
    return tried, len(failures), failures


async def generate_seconds(base: str, plan_candidates: int | None = None) -> list[float]:
    """Wall time of POST /generate for 6 s of "a person walks forward", once per seed, with
    the server's plan choice (plan_candidates None) or the given one."""
    times = []
    async with httpx.AsyncClient(base_url=base, timeout=600) as http:
        for seed in GENERATE_SEEDS:
            start = time.perf_counter()
            body = {"instruction": "a person walks forward", "seconds": 6.0, "seed": seed}
            if plan_candidates is not None:
                body["plan_candidates"] = plan_candidates
            reply = await http.post("/generate", json=body)
            reply.raise_for_status()
            times.append(time.perf_counter() - start)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="last line: a JSON summary")
    parser.add_argument("--trials", type=int, default=10, help="instructions timed")
    parser.add_argument("--window", type=float, default=5.0, help="stream-rate window [s]")
    args = parser.parse_args(argv)

    api_port, viser_port = free_loopback_port(), free_loopback_port()
    base, url = f"http://127.0.0.1:{api_port}", f"ws://127.0.0.1:{api_port}/ws"
    with tempfile.TemporaryFile() as log:
        server = start_server(api_port, viser_port, max_sessions=4, log=log)
        try:
            start_s = wait_healthy(base, server, log)
            info = httpx.get(base + "/api/info").json()
            latencies = asyncio.run(first_pose_latency(url, args.trials))
            wait_sessions_closed(base)
            fps_1 = asyncio.run(stream_rates(url, 1, args.window))
            wait_sessions_closed(base)
            fps_4 = asyncio.run(stream_rates(url, 4, args.window))
            wait_sessions_closed(base)
            generate_s = asyncio.run(generate_seconds(base))
            generate_one_s = asyncio.run(generate_seconds(base, plan_candidates=1))
            tried, crashed, failures = asyncio.run(bad_inputs(base, url))
            alive = server.poll() is None and httpx.get(base + "/health").status_code == 200
        finally:
            server.terminate()
            try:
                server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
            if server.returncode not in (0, -15):
                print(log_tail(log), file=sys.stderr)

    result = {
        "first_pose_s_p50": round(float(np.percentile(latencies, 50)), 3),
        "first_pose_s_p95": round(float(np.percentile(latencies, 95)), 3),
        "fps_1_session": round(fps_1[0], 2),
        "fps_4_sessions_min": round(min(fps_4), 2),
        "fps_4_sessions": [round(f, 2) for f in fps_4],
        "generate_6s_seconds": round(float(np.median(generate_s)), 3),
        "generate_6s_seconds_all": [round(t, 3) for t in generate_s],
        "generate_plan_candidates": info["settings"]["standing_plan_candidates"],
        "generate_6s_seconds_one_plan": round(float(np.median(generate_one_s)), 3),
        "bad_inputs_tried": tried,
        "bad_inputs_crashed": crashed + (0 if alive else 1),
        "server_start_s": round(start_s, 1),
        "ddim_steps": info["actor"]["ddim_steps"],
        "cpu_count": os.cpu_count(),
    }
    print(f"{'measure':<34}{'value':>10}")
    for key in ("first_pose_s_p50", "first_pose_s_p95", "fps_1_session", "fps_4_sessions_min",
                "generate_6s_seconds", "generate_6s_seconds_one_plan", "server_start_s"):
        print(f"{key:<34}{result[key]:>10}")
    print(f"\nbad inputs: {tried} tried, {result['bad_inputs_crashed']} crashed")
    for failure in failures:
        print(f"  {failure}")
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
