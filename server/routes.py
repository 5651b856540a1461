"""REST routes: thin wrappers over the runtime (schemas in server/schemas.py)."""

from __future__ import annotations

import platform
from dataclasses import asdict
from importlib import metadata
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import PlainTextResponse

from core.cpu_cores import available_cores
from server.generation import GeneratorBusyError
from server.runtime import RuntimeDep
from server.schemas import GenerateRequest, GenerateResponse, Health, Info, SessionCounts

router = APIRouter()

API_DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"
VERSIONED = ("jax", "jaxlib", "brax", "flax", "viser", "fastapi", "uvicorn", "pydantic",
             "numpy")


@router.get("/health", response_model=Health, tags=["server"])
async def health() -> Health:
    """Answers as soon as the server accepts requests (models are loaded by then)."""
    return Health(status="ok")


@router.get("/api/info", response_model=Info, tags=["server"])
async def info(runtime: RuntimeDep) -> Info:
    """Checkpoints, versions, settings and sessions in use."""
    settings, actor = runtime.settings, runtime.actor
    versions = {name: metadata.version(name) for name in VERSIONED}
    versions["python"] = platform.python_version()
    return Info(
        planner=_checkpoint(actor.planner.info, settings.planner_dir),
        tracker=_checkpoint(actor.tracker.info, settings.tracker_dir),
        actor=asdict(actor.config), versions=versions,
        settings=settings.model_dump(mode="json"),
        sessions=SessionCounts(**runtime.sessions.counts()), warm_up_s=runtime.warm_up_s,
        cpu_cores=sorted(available_cores()))


def _checkpoint(config: dict[str, Any], directory: Path) -> dict[str, Any]:
    card = directory / "card.md"
    return {"directory": str(directory), "config": config,
            "card": card.read_text() if card.exists() else None}


@router.post("/generate", response_model=GenerateResponse, tags=["motion"],
             responses={422: {"description": "a field is invalid (named in detail.loc)"},
                        503: {"description": "too many /generate requests at once"}})
async def generate(request: GenerateRequest,
                   runtime: RuntimeDep) -> GenerateResponse:
    """Simulate the instruction (and flags, in order) from standing at the origin.

    Returns every frame's link poses, the plans the tracker followed, whether each flag
    was reached, and timings. An InputError (a value out of the configured limits) becomes
    a 422 naming the field, like pydantic's own errors.
    """
    checked = request.checked(runtime.limits)
    try:
        return await runtime.generator.run(checked)
    except GeneratorBusyError as busy:
        raise HTTPException(503, str(busy)) from None


@router.get("/api.md", response_class=PlainTextResponse, tags=["server"])
async def api_doc() -> PlainTextResponse:
    """The REST and websocket API reference (Markdown)."""
    return PlainTextResponse(API_DOC.read_text(), media_type="text/markdown; charset=utf-8")
