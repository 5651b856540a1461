"""Shared fixtures: the motion library is built once per test session into a temp cache."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from core.data.library import MotionLibrary, load_library


@pytest.fixture(scope="session")
def library(tmp_path_factory: pytest.TempPathFactory) -> MotionLibrary:
    return load_library(tmp_path_factory.mktemp("cache"))


CHECKPOINTS = Path(os.environ.get("INSACTOR_TEST_CHECKPOINTS",
                                  Path(__file__).resolve().parents[1] / "checkpoints"))


@pytest.fixture(scope="session")
def checkpoints() -> Path:
    """The committed checkpoints (INSACTOR_TEST_CHECKPOINTS points elsewhere, for
    development against a run's export)."""
    return CHECKPOINTS


@pytest.fixture(scope="session")
def server_actor():
    """The Actor the server tests share: the checkpoints the server would load (settings:
    INSACTOR_PLANNER_DIR / INSACTOR_TRACKER_DIR or checkpoints/), with 4 DDIM steps per
    plan instead of 20 so that tests plan quickly, choosing plans from standing as the
    server's settings say; compiled once (persistent JAX cache)."""
    from core.actor.actor import Actor, ActorConfig
    from core.planner.planner import Planner
    from core.skills.checkpoint import load_tracker
    from server.runtime import configure_jax_cache
    from server.settings import Settings

    settings = Settings()
    missing = [str(d) for d in (settings.planner_dir, settings.tracker_dir)
               if not (d / "params.safetensors").exists()]
    if missing:
        pytest.skip(f"no checkpoint in {', '.join(missing)}: train with `make train-planner` "
                    "/ `make train-locomotion-lower-lr` or point INSACTOR_PLANNER_DIR / "
                    "INSACTOR_TRACKER_DIR at one")
    configure_jax_cache(settings)
    actor = Actor(Planner.load(settings.planner_dir), load_tracker(settings.tracker_dir),
                  ActorConfig(ddim_steps=4,
                              standing_plan_candidates=settings.standing_plan_candidates))
    actor.warm_up()
    return actor
