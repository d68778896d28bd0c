"""The HTTP API's bodies (pydantic, strict) and its JSON response: what the routers read
and answer."""

from typing import Annotated, Literal, Union

from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from policy_runtime.loop import LoopConfig
from service.scene import MAX_OBSTACLES
from telemetry.archive import dumps_json

#: The control loop's period [s] (policy_runtime.loop.LoopConfig.dt_s; paper sec:mdp: 0.01 s):
#: the shortest timeout a reach may ask for (one tick).
CONTROL_PERIOD_S: float = LoopConfig.dt_s

#: Request bodies: strict types (a JSON string is never a number or a boolean; pydantic
#: strict mode still takes an integer for a float), finite numbers (NaN, Infinity and
#: 1e400, which JSON parsers read as inf, answer "Input should be a finite number" before
#: any range check), no unknown fields.
STRICT_BODY = ConfigDict(strict=True, allow_inf_nan=False, extra="forbid")

#: ``Idempotency-Key``: 1-128 printable ASCII characters (space to tilde).
IDEMPOTENCY_KEY_PATTERN = r"^[ -~]{1,128}$"

#: Header of an idempotent replay (the answer of an earlier request with that key).
REPLAYED_HEADER = "Idempotent-Replayed"

Coordinate = Annotated[float, Field(ge=-10.0, le=10.0)]
Point = Annotated[list[Coordinate], Field(min_length=3, max_length=3, description="[m], pelvis frame")]
Length = Annotated[float, Field(gt=0.0, le=5.0)]


class _ObstacleBody(BaseModel):
    name: str = Field(..., min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$", description="unique in the scene")
    ttl_s: float | None = Field(None, gt=0, le=86_400, description="the obstacle lapses after this long [s] (default: never)")
    model_config = STRICT_BODY


class BoxBody(_ObstacleBody):
    type: Literal["box"]
    center_m: Point
    half_extents_m: Annotated[list[Length], Field(min_length=3, max_length=3, description="[m], > 0")]
    orientation_wxyz: Annotated[list[Annotated[float, Field(ge=-2.0, le=2.0)]],
                                Field(min_length=4, max_length=4)] | None = Field(
        None, description="unit quaternion (w, x, y, z) of the box axes in the pelvis frame (default: aligned)")


class SphereBody(_ObstacleBody):
    type: Literal["sphere"]
    center_m: Point
    radius_m: Length


class CapsuleBody(_ObstacleBody):
    type: Literal["capsule"]
    from_m: Point
    to_m: Point
    radius_m: Length


ObstacleBody = Annotated[Union[BoxBody, SphereBody, CapsuleBody], Field(discriminator="type")]


class SceneBody(BaseModel):
    """The whole scene: named obstacles in the pelvis frame."""

    obstacles: Annotated[list[ObstacleBody], Field(max_length=MAX_OBSTACLES)]
    model_config = STRICT_BODY


class ErrorBody(BaseModel):
    """The body of every 4xx/5xx answer (``service.errors``): a code, a sentence, and the
    values of the check that failed (limits, the offending field, ``details`` of a schema
    fault, ``trial_id``, ``retry_after_s``, ...)."""

    error: str = Field(..., description="what failed, snake_case (e.g. unreachable, malformed, fault_latched)")
    message: str = Field(..., description="the same, for a person")
    model_config = ConfigDict(extra="allow")


#: Declared for every operation: FastAPI's default 422 schema (``{"detail": ...}``) is
#: not what this API answers.
ERROR_RESPONSES = {"4XX": {"model": ErrorBody, "description": "refused: the one error body"},
                   "5XX": {"model": ErrorBody, "description": "failed: the one error body (503 from /ready: its "
                                                              "readiness report)"}}


def obstacle_dicts(items) -> list[dict]:
    return [o.model_dump(exclude_none=True) for o in items]


class StrictJSONResponse(JSONResponse):
    """JSON response that never fails on a non-finite float: NaN/Infinity (no JSON
    values) are sent as null, e.g. the final error of a trial aborted before its first
    state. The app's default response class and that of its own error handlers
    (Starlette's built-in 404/405 answers carry no numbers)."""

    def render(self, content) -> bytes:
        return dumps_json(content).encode()


class ReachBody(BaseModel):
    """A target end-effector pose."""

    position: Annotated[list[Annotated[float, Field(ge=-10.0, le=10.0)]],
                        Field(min_length=3, max_length=3, description="target position [m] in `frame`, |x| <= 10 m")]
    orientation: Annotated[list[Annotated[float, Field(ge=-2.0, le=2.0)]],
                           Field(min_length=4, max_length=4, description="unit quaternion (w, x, y, z), EE frame -> `frame`")]
    frame: str = Field("pelvis", max_length=64, description="frame of the pose (pelvis: x forward, y left, z up)")
    controller: Literal["policy", "minjerk", "optimal", "min_energy"] | None = Field(
        None, description="default: the service setting (min_energy); min_energy: the minimum-energy plan from the "
                           "measured state, around the body and the scene, settled within max_duration_s; policy: "
                           "the shipped actor; minjerk: the textbook baseline; optimal: the energy oracle's plan, "
                           "solved at admission within optimal_budget_s (min-jerk when there is none, said in the record)")
    max_duration_s: float | None = Field(None, ge=0.5, le=30, description="longest reach to settled [s] (default: the "
                                         "setting default_max_duration_s, 3.6): min_energy plans within it; a minjerk "
                                         "or optimal reach whose plan is longer is refused (duration_infeasible)")
    ik_seed_rad: Annotated[list[Annotated[float, Field(ge=-6.3, le=6.3)]], Field(min_length=7, max_length=7)] | None = Field(
        None, description="joint configuration [rad] (7, within the joint limits) the IK starts from: the reach ends in "
                          "the posture nearest it (e.g. a home posture; default: the arm's configuration at the "
                          "reach's start). A min_energy reach that names it keeps that posture (no goal-posture choice)")
    position_tolerance_m: float | None = Field(None, gt=0, le=0.2, description="success tolerance [m] (default 0.04)")
    orientation_tolerance_rad: float | None = Field(None, gt=0, le=1.0, description="success tolerance [rad] (default 0.15)")
    timeout_s: float | None = Field(None, ge=CONTROL_PERIOD_S, le=30, description="timeout of the first entry into the tolerance [s] (default 3; at least one control tick, 0.01 s)")
    settle: bool | None = Field(None, description="settle after the first entry (default: the service setting, true); false: the paper's stop at first entry")
    settle_position_tolerance_m: float | None = Field(None, gt=0, le=0.2, description="settle position tolerance [m] (default 0.005)")
    settle_orientation_tolerance_rad: float | None = Field(None, gt=0, le=1.0, description="settle orientation tolerance [rad] (default 0.0262 = 1.5 deg)")
    settle_timeout_s: float | None = Field(None, ge=CONTROL_PERIOD_S, le=30, description="longest settle after the first entry [s] (default 3; at least one control tick, 0.01 s)")
    preempt: bool = Field(False, description="replace the running reach now: it stops where it is (no fault) and this one starts from there")
    obstacles: Annotated[list[ObstacleBody], Field(max_length=MAX_OBSTACLES)] | None = Field(
        None, description="obstacles (as PUT /scene's) that admission checks with the scene; put into the scene by name once admitted")
    dry_run: bool = Field(False, description="admission only: no trial, no motion")

    model_config = STRICT_BODY
