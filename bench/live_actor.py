"""Waypoints in live sessions: `python -m bench.live_actor [--json] [--targets N]
[--candidates K ...] [--execute-frames N] [--seam-blend N] [--drift-replan M]`.

bench.actor's waypoint task (its flags: `--seed` draws them) run the way the server runs a
websocket character: `server.sessions.SessionManager` with one planner thread and one
stepping lane at 30 frames per second of wall time. Plans take over when they have been
sampled, as they do live, and a plan chosen from standing costs the character the time it
stands by while the candidates are sampled and simulated. Each episode streams `--seconds`
x 30 frames from the character's own start. For each candidate count it reports the share
of flags reached, the median time to reach them and the falls, as bench.actor does, plus
the share of frames stood by and the frames streamed per second. `--execute-frames N`,
`--seam-blend N` and `--drift-replan M` run the sessions with other
`ActorConfig.execute_frames` (frames of a plan before the next), `seam_blend_frames` and
`drift_replan_m` (replan when the body is M metres off its plan).

The episodes run in real time (10 s each by default): 20 flags at three counts take about
11 minutes. Timings depend on the CPU, so nothing else should run meanwhile.
Prints a table; with --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.actor import actor_config, actor_flag_values, add_actor_flags
from core.actor.actor import Actor
from core.actor.session import Frame
from core.eval.benchmark_tasks import WAYPOINT_TEXT, waypoint_targets
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.planner.planner import Planner
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from server.sessions import SessionManager
from server.settings import FPS

# The ActorConfig flags of bench.actor that make sense live (bench.actor.ACTOR_FLAGS).
LIVE_FLAGS = ("--execute-frames", "--seam-blend", "--drift-replan")


@dataclass(frozen=True)
class Episode:
    """One live character heading for one flag."""

    reached_frame: int | None  # the frame the flag was reached, None if it was not
    falls: int
    frames: int  # frames streamed
    stood_by: int  # of them, standing by for a plan from standing (not simulated)
    spells: int  # runs of frames stood by: one per plan from standing that was waited for
    wall_s: float  # wall time of streaming them [s]


def run_episode(manager: SessionManager, flag_xy: np.ndarray, frames: int) -> Episode:
    """One session of `manager` told bench.actor's instruction and one flag before it
    starts, streamed until `frames` frames have come (in real time)."""
    streamed: list[Frame] = []
    done = threading.Event()

    def on_frame(frame: Frame) -> None:
        if len(streamed) < frames:
            streamed.append(frame)
        if len(streamed) >= frames:
            done.set()

    live = manager.open("websocket", on_frame)
    live.session.instruct(WAYPOINT_TEXT)
    live.session.set_waypoints([tuple(map(float, flag_xy))])
    start = time.perf_counter()
    live.start()
    try:
        # A session that gives up (server.sessions.MAX_FAILURES) stops streaming.
        if not done.wait(timeout=10 * frames / FPS + 120):
            raise RuntimeError(f"the live session streamed {len(streamed)} of {frames} frames")
    finally:
        manager.close(live)
    wall = time.perf_counter() - start
    events = [e for frame in streamed for e in frame.events]
    reached = [e["frame"] for e in events if e["type"] == "flag_reached"]
    simulated = [frame.simulated for frame in streamed]
    return Episode(reached[0] if reached else None, sum(e["type"] == "fell" for e in events),
                   len(streamed), simulated.count(False), stand_by_spells(simulated), wall)


def stand_by_spells(simulated: list[bool]) -> int:
    """Runs of consecutive frames that were not simulated (stood by)."""
    return sum(not now and before for before, now in zip([True, *simulated], simulated,
                                                         strict=False))


def summarise(episodes: list[Episode]) -> dict[str, float | int | None]:
    """bench.actor's figures of a set of episodes, plus standing by and the stream rate."""
    hits = [e.reached_frame for e in episodes if e.reached_frame is not None]
    frames, stood_by = sum(e.frames for e in episodes), sum(e.stood_by for e in episodes)
    return {
        "waypoint_success_live": len(hits) / len(episodes),
        "median_seconds_to_reach": float(np.median(hits) / FPS) if hits else None,
        "falls": sum(e.falls for e in episodes),
        "stood_by_share": stood_by / frames,
        # [s] mean time a plan from standing kept the character standing by
        "stood_by_s_per_plan": stood_by / FPS / max(sum(e.spells for e in episodes), 1),
        "fps": frames / sum(e.wall_s for e in episodes),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="draws the flags (bench.actor's)")
    parser.add_argument("--seconds", type=float, default=10.0, help="time allowed per flag")
    parser.add_argument("--candidates", type=int, nargs="+", default=[1, 2, 4],
                        help="plans sampled from standing to choose from, one run each")
    add_actor_flags(parser, LIVE_FLAGS)
    parser.add_argument("--tracker", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--planner", type=Path, default=PLANNER_DIR)
    args = parser.parse_args()
    start = time.perf_counter()
    actor = Actor(Planner.load(args.planner), load_tracker(args.tracker),
                  actor_config(args, LIVE_FLAGS))
    actor.warm_up()
    targets = waypoint_targets(args.targets, np.random.default_rng(args.seed))
    frames = round(args.seconds * FPS)
    runs = {}
    for count in args.candidates:
        manager = SessionManager(actor, max_sessions=1, lanes=1, standing_candidates=count)
        try:
            episodes = [run_episode(manager, target, frames)
                        for target in tqdm(targets, desc=f"{count} candidates")]
        finally:
            manager.shutdown()
        runs[count] = summarise(episodes)
    print(f"{WAYPOINT_TEXT!r}, {args.targets} flags in a 6 m square, {args.seconds:g} s of "
          "live stream each")
    print("candidates  reached  median s  falls  stood by  s per plan  fps")
    for count, run in runs.items():
        median = run["median_seconds_to_reach"]
        print(f"{count:10d}  {run['waypoint_success_live']:7.2f}  "
              f"{'-' if median is None else f'{median:.2f}':>8}  {run['falls']:5d}  "
              f"{run['stood_by_share']:8.2f}  {run['stood_by_s_per_plan']:10.2f}  "
              f"{run['fps']:4.1f}")
    if args.json:
        print(json.dumps({"targets": args.targets, "seed": args.seed,
                          "seconds_allowed": args.seconds, "runs": runs,
                          **actor_flag_values(args, LIVE_FLAGS),
                          "tracker": str(args.tracker), "planner": str(args.planner),
                          "bench_seconds": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
