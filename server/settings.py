"""Server settings: defaults, overridden by INSACTOR_* environment variables and then by the
command line (`python -m server --help`).

    INSACTOR_API_PORT=9000 INSACTOR_MAX_SESSIONS=2 python -m server
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from core.cpu_cores import parse_cores
from core.planner.planner import DEFAULT_DIR as PLANNER_DIR
from core.skills.checkpoint import DEFAULT_DIR as TRACKER_DIR

FPS = 30  # frames per second of every stream and motion (the planner's and tracker's rate)
MAX_PLAN_CANDIDATES = 8  # most plans sampled to choose one from (core/actor/plan_choice.py)


def _plan_candidates(default: int, description: str) -> Any:
    """A count of plans to sample and choose among, 1 (no choice) to MAX_PLAN_CANDIDATES."""
    return Field(default, ge=1, le=MAX_PLAN_CANDIDATES, description=description)


class Settings(BaseSettings):
    """Everything the server can be told; /api/info reports the values in use."""

    model_config = SettingsConfigDict(env_prefix="INSACTOR_", frozen=True)

    host: str = Field("127.0.0.1", description="address both servers bind (loopback only)")
    api_port: int = Field(8000, ge=1, le=65535, description="FastAPI (REST, /ws, pages)")
    viser_port: int = Field(8080, ge=1, le=65535, description="the Viser 3D scene")
    viser: bool = Field(True, description="serve the Viser scene at all")
    max_sessions: int = Field(4, ge=1, le=64, description="live characters at once: "
                              "websocket sessions and Viser tabs together")
    planner_workers: int = Field(1, ge=1, le=8, description="threads sampling plans for all "
                                 "live sessions")
    stepping_lanes: int = Field(2, ge=1, le=16, description="threads stepping the live "
                                "sessions at 30 fps, each its share in turn (one per core)")
    generate_queue: int = Field(4, ge=1, le=64, description="POST /generate requests running or "
                                "waiting; more get 503")
    planner_dir: Path = Field(PLANNER_DIR, description="planner checkpoint directory")
    tracker_dir: Path = Field(TRACKER_DIR, description="tracker checkpoint directory, or an "
                              "arbiter's (core.skills.arbiter: its candidates track the "
                              "seconds after a push)")
    assist_force: float = Field(0.0, ge=0, description="root assist: cap on a force holding "
                                "the pelvis to the plan [N] (0: none; not physical, "
                                "docs/tracker.md)")
    assist_torque: float = Field(0.0, ge=0, description="root assist: cap on its torque [N m] "
                                 "(0: none)")
    standing_plan_candidates: int = _plan_candidates(
        4, "POST /generate: plans sampled from standing (the first, "
        "and after every fall), of which the one the tracker does best on is executed "
        "(core/actor/plan_choice.py; 1: no choice; each more costs a plan and a 2 s rollout; "
        "a request's plan_candidates overrides it)")
    continuation_plan_candidates: int = _plan_candidates(
        1, "POST /generate: the same for the plans that continue the "
        "last at its switch frame, scored from the state it is simulated ahead to")
    live_plan_candidates: int = _plan_candidates(
        1, "live sessions (websocket, Viser): plans sampled from "
        "standing (a new character, and after every fall or reset), of which the one the "
        "tracker does best on is executed; the character stands by while they are sampled "
        "and simulated, about 0.6 s per plan on the 2-core CPU (1: no choice)")
    drift_replan_m: float = Field(
        0.0, ge=0, description="replan from the simulated state as soon as the body is this far "
        "from its plan on average [m] (live sessions and POST /generate; 0: off, plans switch "
        "every 2 s)")
    max_instruction_chars: int = Field(300, ge=1, description="longest instruction [characters]")
    max_waypoints: int = Field(16, ge=1, description="most flags per request or session")
    max_seconds: float = Field(30.0, gt=0, description="longest POST /generate motion [s]")
    coordinate_bound_m: float = Field(50.0, gt=0, description="waypoints need |x|, |y| <= this "
                                      "[m]")
    jax_cache_dir: Path = Field(Path.home() / ".cache" / "insactor" / "jax",
                                description="JAX persistent compilation cache (fast restarts)")
    cpu_cores: str = Field("", description="CPU cores the server computes on, as `taskset -c` "
                           "names them ('0', '0-1'; '': every core it has); pinned at start "
                           "by `python -m server`, before JAX starts (core/cpu_cores.py)")

    @field_validator("cpu_cores")
    @classmethod
    def _known_cores(cls, spec: str) -> str:
        parse_cores(spec)  # ValueError (a validation error) for cores it may not run on
        return spec
