"""Shared fixtures: the motion library is built once per test session into a temp cache.

Every test process computes on one CPU core (the pytest-xdist worker gwN on the Nth core it
may run on, a plain `pytest` on the first), pinned here before any test starts JAX. XLA
sizes its thread pool and splits its work by the cores a process has, so 10 s of simulated
contacts end apart: the walk specialist's mean error measured 0.066 m on two cores, 0.118 m
on one (session 35). On one core the numbers the bars were measured at are the numbers
every machine with this CPU computes, and `make test` runs one worker per core.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from core.cpu_cores import available_cores, pin_to_cores
from core.data.library import MotionLibrary, load_library

# The cores the test run was given, before any pin (tests of pinning itself need them). An
# xdist controller stays unpinned, so that its workers inherit every core and each takes one.
ALL_CORES = sorted(available_cores())


def pytest_configure(config: pytest.Config) -> None:
    worker = os.environ.get("PYTEST_XDIST_WORKER")  # "gw3": xdist's fourth worker
    if worker is None and config.getoption("numprocesses", None):
        return  # the controller of `pytest -n N`: it runs no test
    index = int(worker.removeprefix("gw")) if worker else 0
    pin_to_cores([ALL_CORES[index % len(ALL_CORES)]])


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
