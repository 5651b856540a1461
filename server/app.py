"""The FastAPI application: REST routes, the websocket, static pages, and the lifespan that
loads the models once and runs the Viser scene beside the API.

    app = create_app(Settings())                                    # what `python -m server` runs
    app = create_app(settings, actor_factory=lambda s, report: actor)  # tests: a prebuilt Actor
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from server import routes, ws
from server.generation import Generator
from server.runtime import ActorFactory, Report, Runtime, configure_jax_cache, load_actor, warm_up
from server.scene import ViserScene
from server.schemas import InputError, Limits
from server.sessions import SessionManager
from server.settings import Settings

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
MAX_BODY_BYTES = 64 * 1024  # requests are small (an instruction and at most a few flags)


def create_app(settings: Settings | None = None, actor_factory: ActorFactory | None = None,
               report: Report = print) -> FastAPI:
    """The application; models load (and the Viser scene starts) when it starts up.

    Args:
        settings: defaults plus INSACTOR_* environment variables if None.
        actor_factory: builds the Actor from (settings, report); default: the checkpoints in
            `settings.planner_dir` / `settings.tracker_dir`. It is warmed up either way.
        report: where start-up progress goes (a line at a time).
    """
    settings = settings or Settings()
    factory = actor_factory or load_actor

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        configure_jax_cache(settings)
        actor = await asyncio.to_thread(factory, settings, report)
        warm_up_s = await asyncio.to_thread(warm_up, actor, report)
        sessions = SessionManager(actor, settings.max_sessions, settings.planner_workers,
                                  settings.stepping_lanes, settings.live_plan_candidates)
        generator = Generator(actor, settings.generate_queue)
        app.state.runtime = Runtime(settings, Limits.from_settings(settings), actor, sessions,
                                    warm_up_s, generator)
        scene = None
        try:
            if settings.viser:
                scene = ViserScene.start(settings, sessions, app.state.runtime.limits)
                report(f"Viser scene: http://{settings.host}:{settings.viser_port}")
            report(f"API: http://{settings.host}:{settings.api_port} (docs at /docs)")
            yield
        finally:
            if scene is not None:
                scene.stop()
            sessions.shutdown()
            generator.shutdown()

    app = FastAPI(title="InsActor live", version="0.1.0", lifespan=lifespan,
                  description="Instruction-driven physics-based character animation: "
                              "REST and websocket API (reference: /api.md).")
    app.include_router(routes.router)
    app.include_router(ws.router)

    @app.exception_handler(InputError)
    async def input_error(request: Request, error: InputError) -> JSONResponse:
        # The shape of FastAPI's own validation errors, so clients handle both alike.
        loc = ["body", *error.field.split(".")]
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": loc, "msg": error.message, "type": "value_error"}]})

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, error: RequestValidationError) -> JSONResponse:
        # FastAPI's default echoes the bad input, which fails to encode when it is NaN or
        # infinite (500 instead of 422): report where and what, not the value.
        return JSONResponse(status_code=422, content={"detail": [
            _without_input(e) for e in error.errors()]})

    @app.middleware("http")
    async def limit_body(request: Request,
                         call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return JSONResponse(status_code=413, content={
                "detail": f"request body over {MAX_BODY_BYTES} bytes"})
        return await call_next(request)

    app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    return app


def _without_input(error: dict) -> dict:
    """A pydantic/FastAPI error without the offending value; malformed JSON is reported at
    "body" with the character position in the message (FastAPI puts the position in loc)."""
    if error["type"] == "json_invalid":
        position = error["loc"][-1]
        reason = error.get("ctx", {}).get("error", "invalid")
        return {"loc": ["body"], "msg": f"malformed JSON at character {position}: {reason}",
                "type": "json_invalid"}
    return {"loc": list(error["loc"]), "msg": error["msg"], "type": error["type"]}
