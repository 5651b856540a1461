"""What a running server holds (settings, the shared Actor, live sessions, the /generate
queue) and how the Actor is built at start-up: checkpoints loaded, then compiled.

The compiled functions go to JAX's persistent compilation cache (`Settings.jax_cache_dir`),
so the second start of the server skips most of the compile time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import jax
from fastapi import Depends, Request, WebSocket

from core.actor.actor import Actor, ActorConfig
from core.planner.planner import Planner
from core.sim.assist import AssistConfig
from core.skills.arbiter import DEFAULT_ARBITER, is_arbiter, load_arbiter, settings_text
from core.skills.checkpoint import load_tracker
from server.generation import Generator
from server.schemas import Limits
from server.sessions import SessionManager
from server.settings import Settings

Report = Callable[[str], None]
ActorFactory = Callable[[Settings, Report], Actor]


def configure_jax_cache(settings: Settings) -> None:
    """Store every compilation that took at least a second in the persistent cache."""
    settings.jax_cache_dir.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(settings.jax_cache_dir))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def load_actor(settings: Settings, report: Report) -> Actor:
    """The Actor of the checkpoints in `settings` (not yet compiled), reporting progress."""
    report(f"loading planner from {settings.planner_dir}")
    planner = Planner.load(settings.planner_dir)
    report(f"loading tracker from {settings.tracker_dir}")
    candidates, arbiter = None, DEFAULT_ARBITER
    if is_arbiter(settings.tracker_dir):
        trackers, candidates, arbiter = load_arbiter(settings.tracker_dir)
        tracker = trackers[0]
        report(f"after a push, a look-ahead arbiter over {len(trackers)} trackers "
               f"({settings_text(arbiter)})")
    else:
        tracker = load_tracker(settings.tracker_dir)
    assist = AssistConfig(max_force=settings.assist_force, max_torque=settings.assist_torque)
    if assist.enabled:
        report(f"root assist on: up to {assist.max_force:g} N and {assist.max_torque:g} N m "
               "on the pelvis (not physical)")
    for count, where in ((settings.standing_plan_candidates, "from standing"),
                         (settings.continuation_plan_candidates, "where a plan continues")):
        if count > 1:
            report(f"POST /generate chooses among {count} plans {where}")
    if settings.drift_replan_m > 0:
        report(f"replanning when the body drifts {settings.drift_replan_m:g} m from its plan")
    if settings.live_plan_candidates > 1:
        report(f"live sessions choose among {settings.live_plan_candidates} plans from standing")
    return Actor(planner, tracker, ActorConfig(
        assist=assist, standing_plan_candidates=settings.standing_plan_candidates,
        continuation_plan_candidates=settings.continuation_plan_candidates,
        drift_replan_m=settings.drift_replan_m, arbiter=arbiter), candidates)


def warm_up(actor: Actor, report: Report) -> dict[str, float]:
    """Compile what sessions and /generate use; returns seconds per part."""
    report("compiling (cached after the first start)")
    return actor.warm_up(report=lambda name, seconds: report(f"  {name}: {seconds:.1f} s"))


@dataclass
class Runtime:
    """The server's state, built in the lifespan and reached through `app.state.runtime`."""

    settings: Settings
    limits: Limits
    actor: Actor
    sessions: SessionManager
    warm_up_s: dict[str, float]
    generator: Generator


def get_runtime(request: Request) -> Runtime:
    """FastAPI dependency: the running server's state."""
    return request.app.state.runtime


def get_ws_runtime(websocket: WebSocket) -> Runtime:
    return websocket.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
WsRuntimeDep = Annotated[Runtime, Depends(get_ws_runtime)]
