"""A real uvicorn server (and Viser scene) on free loopback ports, in a thread of the test
process, serving a prebuilt Actor: what `python -m server` runs, minus loading."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import uvicorn
from fastapi import FastAPI

from core.actor.actor import Actor
from core.viz.render_character import free_loopback_port
from server.__main__ import WS_MAX_MESSAGE_BYTES
from server.app import create_app
from server.settings import Settings

START_TIMEOUT_S = 120.0


def loopback_settings(**overrides: object) -> Settings:
    """Settings on free loopback ports (Viser off unless asked for)."""
    values = {"api_port": free_loopback_port(), "viser_port": free_loopback_port(),
              "viser": False, **overrides}
    return Settings(**values)


@contextmanager
def live_server(settings: Settings, actor: Actor) -> Iterator[FastAPI]:
    """Serve until the block ends; yields the app (its runtime is app.state.runtime)."""
    app = create_app(settings, actor_factory=lambda s, report: actor, report=lambda line: None)
    config = uvicorn.Config(app, host=settings.host, port=settings.api_port,
                            ws="websockets-sansio", ws_max_size=WS_MAX_MESSAGE_BYTES,
                            lifespan="on", log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.05)
    try:
        yield app
    finally:
        server.should_exit = True
        thread.join(timeout=30)
