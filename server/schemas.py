"""Request, response and websocket message shapes, and the input limits they are checked
against (the same checks for REST, websocket and Viser input).

Pydantic checks types and finiteness (the schemas in /docs); `Limits` adds the configured
bounds (instruction length, flag count, coordinates, duration), so a bad value is always
reported with the name of its field, e.g. `waypoints.2.0`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from server.settings import MAX_PLAN_CANDIDATES, Settings

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Point = tuple[Finite, Finite]  # (x, y) [m] on the ground, world frame (+z up)
Vec3 = list[float]
Quat = list[float]  # w, x, y, z


class InputError(ValueError):
    """A request or message value outside what the server accepts."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def field_name(loc: Sequence[int | str]) -> str:
    """Pydantic's error location as a dotted name, e.g. ("waypoints", 2, 0) -> waypoints.2.0."""
    return ".".join(str(part) for part in loc) or "body"


@dataclass(frozen=True)
class Limits:
    """The configured bounds on user input."""

    max_instruction_chars: int
    max_waypoints: int
    max_seconds: float
    coordinate_bound_m: float

    @classmethod
    def from_settings(cls, settings: Settings) -> Limits:
        return cls(settings.max_instruction_chars, settings.max_waypoints, settings.max_seconds,
                   settings.coordinate_bound_m)

    def instruction(self, text: str, field: str = "instruction") -> str:
        """The instruction with surrounding white space removed; raises InputError if it is
        empty or longer than `max_instruction_chars`."""
        text = text.strip()
        if not text:
            raise InputError(field, "must not be empty or only white space")
        if len(text) > self.max_instruction_chars:
            raise InputError(field, f"is {len(text)} characters long; at most "
                                    f"{self.max_instruction_chars} are accepted")
        return text

    def waypoints(self, points: Sequence[Point], field: str = "waypoints") -> list[Point]:
        """The points unchanged; raises InputError if there are too many or one is out of
        the |x|, |y| <= coordinate_bound_m square (pydantic has already checked finiteness)."""
        if len(points) > self.max_waypoints:
            raise InputError(field, f"has {len(points)} points; at most {self.max_waypoints} "
                                    "are accepted")
        bound = self.coordinate_bound_m
        for i, point in enumerate(points):
            for axis, value in enumerate(point):
                if not math.isfinite(value) or abs(value) > bound:
                    raise InputError(f"{field}.{i}.{axis}",
                                     f"{value} is outside [-{bound:g}, {bound:g}] m")
        return list(points)

    def seconds(self, seconds: float, field: str = "seconds") -> float:
        if not 1.0 / 30.0 <= seconds <= self.max_seconds:
            raise InputError(field, f"{seconds} s is outside [1/30, {self.max_seconds:g}] s")
        return seconds


# REST.
class GenerateRequest(BaseModel):
    """POST /generate: simulate an instruction (and flags, in order) from standing at (0, 0)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"instruction": "a person walks forward", "seconds": 6.0},
        {"instruction": "a person runs", "waypoints": [[3.0, 0.0], [3.0, 3.0]], "seed": 1}]})

    instruction: str = Field(description="what the character should do (English)")
    waypoints: list[Point] | None = Field(None, description="flags [[x, y], ...] [m], visited "
                                                            "in order")
    seconds: Finite = Field(6.0, description="length of the motion [s]")
    seed: int = Field(0, ge=0, le=2**31 - 1, strict=True, description="random seed")
    plan_candidates: int | None = Field(
        None, ge=1, le=MAX_PLAN_CANDIDATES, strict=True, description="plans sampled "
        "whenever the character starts from standing, of which the one the tracker does best "
        "on is executed (1: no choice, fastest; null: the server's standing_plan_candidates)")

    def checked(self, limits: Limits) -> GenerateRequest:
        """This request with the instruction stripped; raises InputError on a bad value."""
        if self.waypoints is not None:
            limits.waypoints(self.waypoints)
        return self.model_copy(update={"instruction": limits.instruction(self.instruction),
                                       "seconds": limits.seconds(self.seconds)})


class RootTrack(BaseModel):
    """The root (pelvis) per frame."""

    pos: list[Vec3] = Field(description="(T, 3) [m]")
    rot: list[Quat] = Field(description="(T, 4) wxyz")


class Motion(BaseModel):
    """A simulated motion at `fps`; frame 0 is the start, frame i is at t = i / fps."""

    fps: int
    link_names: list[str] = Field(description="the 13 links, in the order of link_* arrays")
    t: list[float] = Field(description="(T,) [s]")
    root: RootTrack
    link_pos: list[list[Vec3]] = Field(description="(T, 13, 3) [m] link origins, world")
    link_rot: list[list[Quat]] = Field(description="(T, 13, 4) wxyz, link to world")


class PlanInfo(BaseModel):
    """One kinematic plan the physics tracked."""

    start_frame: int = Field(description="motion frame at which the plan took over")
    seconds: float = Field(description="wall time spent sampling it [s]")
    q: list[list[float]] = Field(description="(N, 35) planned q: root pos (3) [m], root wxyz "
                                             "(4), 28 hinge angles [rad], world frame")
    candidates: int = Field(1, description="plans sampled to choose it from")
    candidate: int = Field(0, description="its index among them")


class WaypointOutcome(BaseModel):
    index: int
    point: Point
    reached: bool = Field(description="pelvis came within reach_m of the flag (ground plane)")
    frame: int | None = Field(description="frame it was reached, or null")
    closest_m: float = Field(description="closest pelvis-to-flag distance on the ground [m]")


class Timings(BaseModel):
    total_s: float = Field(description="wall time of the rollout [s]")
    planning_s: float = Field(description="the plans' sampling; the next plan is sampled while "
                              "the frames before it simulate, so this overlaps simulation_s")
    simulation_s: float = Field(description="total_s less the time spent waiting for plans")
    queued_s: float = Field(description="time waiting for an earlier /generate to finish")


class GenerateResponse(BaseModel):
    instruction: str
    seconds: float
    seed: int
    motion: Motion
    plans: list[PlanInfo]
    waypoints: list[WaypointOutcome]
    reach_m: float = Field(description="distance at which a flag counts as reached [m]")
    events: list[dict[str, Any]] = Field(description="session events (plan, flag_reached, "
                                                     "fell, reset), each with its frame")
    timings: Timings


class Health(BaseModel):
    status: Literal["ok"]


class SessionCounts(BaseModel):
    in_use: int
    max: int
    websocket: int
    viser: int


class Info(BaseModel):
    planner: dict[str, Any] = Field(description="the planner checkpoint's config.json, card")
    tracker: dict[str, Any] = Field(description="the tracker checkpoint's config.json, card")
    actor: dict[str, Any] = Field(description="the actor's planning / execution settings")
    versions: dict[str, str]
    settings: dict[str, Any]
    sessions: SessionCounts
    warm_up_s: dict[str, float] = Field(description="compile time per part at start-up [s]")
    cpu_cores: list[int] = Field(description="the CPU cores the server may compute on")


# Websocket: client -> server.
class InstructMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["instruct"]
    text: str = Field(strict=True)


class WaypointsMessage(BaseModel):
    """Replace the flags: the character heads to points[0] first (an empty list clears)."""

    model_config = ConfigDict(extra="forbid")
    type: Literal["waypoints"]
    points: list[Point]


class PushMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["push"]


class ResetMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["reset"]


ClientMessage = InstructMessage | WaypointsMessage | PushMessage | ResetMessage
MESSAGE_TYPES = ("instruct", "waypoints", "push", "reset")
_client_message = TypeAdapter(Annotated[ClientMessage, Field(discriminator="type")])


def parse_client_message(data: Any, limits: Limits) -> ClientMessage:
    """A decoded JSON value as a checked client message; raises InputError naming the field."""
    if not isinstance(data, dict):
        raise InputError("message", f"must be a JSON object, got {type(data).__name__}")
    kind = data.get("type")
    if kind not in MESSAGE_TYPES:
        raise InputError("type", f"unknown message type {kind!r}; expected one of "
                                 f"{', '.join(MESSAGE_TYPES)}")
    try:
        message = _client_message.validate_python(data)
    except ValidationError as error:
        detail = error.errors(include_url=False)[0]
        loc = detail["loc"][1:] if detail["loc"][:1] == (kind,) else detail["loc"]  # the tag
        raise InputError(field_name(loc), detail["msg"]) from None
    if isinstance(message, InstructMessage):
        return message.model_copy(update={"text": limits.instruction(message.text, "text")})
    if isinstance(message, WaypointsMessage):
        limits.waypoints(message.points, "points")
    return message
