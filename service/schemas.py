"""Request and response bodies of the HTTP API (pydantic v2).

Units: metres (soil state is in the encoder's PCA coordinates of depth maps in metres, actions
u1..u3 and drag lengths in metres), fill factor as a fraction (1.0 = struck capacity).

What a schema can check without a model (finite numbers, types, lengths that do not depend on the
model, target in (0, 1.5]) is checked here; what depends on the model (soil-state length n_s, the
depth-map size H×W, the action box, the batch and sample limits of the settings) is checked by the
routes against the model the request names. Both give 422 in the one error shape.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    model_validator,
)

from bucketfill.core.limits import MAX_TARGET_FILL
from bucketfill.core.trials import PLAUSIBLE_HEIGHT_M

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite JSON number (integers accepted; NaN, ±Infinity, strings and booleans refused)."""


def _integral(value: Any) -> Any:
    """A JSON number with no fractional part is an integer (JSON Schema's ``integer``: 7.0 is
    one); anything else is left for the strict check to refuse."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def count(minimum: int) -> Any:
    """A JSON integer of at least ``minimum`` (7 or 7.0; 7.5, strings and booleans refused)."""
    return Annotated[int, Field(strict=True, ge=minimum), BeforeValidator(_integral)]

Height = Annotated[
    float, Field(strict=True, allow_inf_nan=False, ge=-PLAUSIBLE_HEIGHT_M, le=PLAUSIBLE_HEIGHT_M)
]
"""A depth-map cell (m above or below the bucket centre), within the plausible height of any
rig (``core.trials.PLAUSIBLE_HEIGHT_M``)."""

Coordinate = Annotated[float, Field(strict=True, ge=-100.0, le=100.0, allow_inf_nan=False)]
"""A position (m), -100 to 100."""

Angle = Annotated[float, Field(strict=True, ge=-math.tau, le=math.tau, allow_inf_nan=False)]
"""A bucket rotation (rad), within one turn either way."""

ModelName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")]

TargetFill = Annotated[float, Field(strict=True, gt=0.0, le=MAX_TARGET_FILL, allow_inf_nan=False)]
"""A target fill factor (fraction) in (0, MAX_TARGET_FILL]."""

MAX_SOIL_DIM = 64
MAX_MAP_SIDE = 512
MapRow = Annotated[list[Height], Field(min_length=1, max_length=MAX_MAP_SIDE)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --------------------------------------------------------------------------- errors
class ErrorDetail(BaseModel):
    code: str = Field(description="Machine-readable error code, e.g. invalid_input.")
    message: str = Field(description="What was wrong, in a sentence.")
    field: str | None = Field(description="The offending input (dotted path), when there is one.")


class ErrorResponse(BaseModel):
    """The one shape of every error response."""

    error: ErrorDetail


# --------------------------------------------------------------------------- shared
class ModelRef(BaseModel):
    name: str = Field(description="Name of the bundle set that answered.")
    version: str = Field(description="Its version (the active one).")


def _one_soil_form(schema: dict[str, Any]) -> None:
    """The OpenAPI form of :meth:`SoilInput._exactly_one`: exactly one of the two fields is
    given (present and not ``null``); the other is absent or ``null``."""
    forms = []
    for given, other in (("soil_state", "depth_map"), ("depth_map", "soil_state")):
        forms.append({
            "title": f"soil as {given}",
            "required": [given],
            "properties": {given: {"type": "array"}, other: {"type": "null"}},
        })
    schema["oneOf"] = forms


class SoilInput(_Strict):
    """Soil as encoder coordinates (``soil_state``, n_s) or as a depth map (H×W, metres):
    exactly one of the two (the document says so with a ``oneOf`` of the two forms)."""

    model_config = ConfigDict(json_schema_extra=_one_soil_form)

    soil_state: list[Finite] | None = Field(
        None,
        min_length=1,
        max_length=MAX_SOIL_DIM,
        description="Soil state in the encoder's coordinates (n_s values).",
    )
    depth_map: list[MapRow] | None = Field(
        None,
        min_length=1,
        max_length=MAX_MAP_SIDE,
        description="Depth map (H rows of W values, metres relative to the bucket centre); "
        "the service encodes it with the model's PCA.",
    )

    @model_validator(mode="after")
    def _exactly_one(self) -> SoilInput:
        if (self.soil_state is None) == (self.depth_map is None):
            raise ValueError("give exactly one of soil_state and depth_map")
        return self


Length = Annotated[float, Field(strict=True, ge=0.0, le=100.0, allow_inf_nan=False)]
"""A length in metres, 0 to 100 (integers accepted)."""


class ArmInput(_Strict):
    """What the arm knows of itself (metres): needed by a model whose fill inputs are
    ``"proprio"`` (``GET /v1/models/{name}``: ``fill_inputs``), ignored by a ``"seed"`` one."""

    penetration_depth: Length | None = Field(
        None, description="Commanded penetration depth of this drag (m)."
    )
    dragged_length: Length | None = Field(
        None, description="Length dragged since penetrating (m)."
    )


class FillQuery(SoilInput, ArmInput):
    action: list[Finite] = Field(
        min_length=3, max_length=3, description="Scoop action [u1, u2, u3] (m), inside the box."
    )


class SoilQuery(SoilInput):
    drag_length: Length = Field(description="Drag length v (m), 0 to 100.")


def _ends_in_order(rows: list[list[float]]) -> list[list[float]]:
    return [sorted(row) for row in rows]


BoundsRows = Annotated[
    list[Annotated[list[Finite], Field(min_length=2, max_length=2)]],
    Field(min_length=3, max_length=3),
    AfterValidator(_ends_in_order),
]
"""An action box, one row per action: the two ends of its interval (m), in either order (a
schema cannot compare two values, so the document cannot promise min <= max; the service takes
the row as the interval between its two numbers)."""


# --------------------------------------------------------------------------- predict
def _some_items(schema: dict[str, Any]) -> None:
    """The OpenAPI form of :meth:`PredictRequest._something`: fill or soil has an item."""
    schema["anyOf"] = [
        {"title": f"{field} items", "required": [field], "properties": {field: {"minItems": 1}}}
        for field in ("fill", "soil")
    ]


class PredictRequest(_Strict):
    model_config = ConfigDict(json_schema_extra=_some_items)

    model: ModelName | None = Field(None, description="Model name; default the first active.")
    fill: list[FillQuery] = Field(
        default_factory=list, max_length=4096, description="(soil, scoop action) pairs."
    )
    soil: list[SoilQuery] = Field(
        default_factory=list, max_length=4096, description="(soil, drag length) pairs."
    )
    interval: Annotated[float, Field(strict=True, gt=0.0, lt=1.0)] = Field(
        0.95, description="Probability of the central fill interval."
    )

    @model_validator(mode="after")
    def _something(self) -> PredictRequest:
        if not self.fill and not self.soil:
            raise ValueError("give at least one item in fill or soil")
        return self


class LatentMoments(BaseModel):
    a: float = Field(description="Mean of the latent f (fill-factor units).")
    c2: float = Field(description="Variance of f.")
    mu: float = Field(description="Mean of the log noise variance g.")
    s2: float = Field(description="Variance of g.")


class Interval(BaseModel):
    probability: float
    lower: float
    upper: float
    method: Literal["gauss-hermite-mixture"] = Field(
        "gauss-hermite-mixture",
        description="Exact central quantiles of the predictive distribution: the scale mixture "
        "of normals over the noise g, by Gauss–Hermite quadrature.",
    )


class FillPredictionOut(BaseModel):
    mean: float = Field(description="Predictive mean fill factor E[y*] (fraction).")
    variance: float = Field(description="Predictive variance V[y*].")
    latent: LatentMoments
    interval: Interval


class SoilPredictionOut(BaseModel):
    mean: list[float] = Field(description="Predicted soil state after the drag (n_s).")
    variance: list[float] = Field(description="Its variance per component (n_s).")


class PredictResponse(BaseModel):
    model: ModelRef
    soil_names: list[str]
    fill: list[FillPredictionOut]
    soil: list[SoilPredictionOut]


# --------------------------------------------------------------------------- optimise
class TrajectoryRequest(_Strict):
    n_points: count(2) = Field(  # type: ignore[valid-type]
        description="Samples along the scoop (≥ 2).")
    start: list[Coordinate] = Field(
        default_factory=lambda: [0.0, 0.0],
        min_length=2,
        max_length=2,
        description="Bucket centre (x, z) at the start of the scoop (m).",
    )
    theta_start: Angle | None = Field(
        None, description="Bucket rotation at the start (rad); default 0 (the world's origin)."
    )
    theta_end: Angle | None = Field(
        None,
        description="Bucket rotation at the end (rad); default the theta_end the model's world "
        "description records.",
    )


class TrajectoryOut(BaseModel):
    t: list[float] = Field(description="Phase in [0, 1].")
    x: list[float] = Field(description="Bucket-centre x (m).")
    z: list[float] = Field(description="Bucket-centre z (m).")
    theta: list[float] = Field(description="Bucket angle (rad).")


class OptimiseScoopRequest(SoilInput, ArmInput):
    model: ModelName | None = Field(None, description="Model name; default the first active.")
    target_fill: TargetFill = Field(
        description=f"Target fill factor y_d (fraction), in (0, {MAX_TARGET_FILL:g}].")
    bounds: BoundsRows | None = Field(
        None, description="Tighter action box [[min, max]] × 3 (m), inside the model's."
    )
    trajectory: TrajectoryRequest | None = Field(
        None, description="Ask for the bucket-centre trajectory of the chosen scoop."
    )


class ScoopOut(BaseModel):
    action: list[float] = Field(description="Optimal scoop action [u1, u2, u3] (m).")
    mean: float = Field(description="Predicted mean fill factor.")
    variance: float = Field(description="Predicted fill variance.")
    cost: float = Field(description="Expected squared error to the target C_s.")
    status: Literal["converged", "max_iter", "failed"]
    iterations: int


class OptimiseScoopResponse(ScoopOut):
    model: ModelRef
    action_names: list[str]
    target_fill: float
    trajectory: TrajectoryOut | None = None


# --------------------------------------------------------------------------- decide
class DecideTransitionRequest(SoilInput, ArmInput):
    model: ModelName | None = Field(None, description="Model name; default the first active.")
    target_fill: TargetFill = Field(
        description=f"Target fill factor y_d (fraction), in (0, {MAX_TARGET_FILL:g}].")
    remaining_stroke: Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)] = Field(
        description="Drag stroke left in the workspace L (m)."
    )
    samples: count(1) | None = Field(  # type: ignore[valid-type]
        None, description="Importance samples per drag option k; given, the decision is "
        "importance sampling with k draws per option; omitted, the service's decision "
        "sampler (default a deterministic quadrature rule, n_samples nodes per option)."
    )
    bounds: BoundsRows | None = Field(
        None, description="Tighter action box [[min, max]] × 3 (m), inside the model's."
    )


class DragOptionOut(BaseModel):
    length: float = Field(description="Drag length v (m).")
    cost: float | None = Field(description="Expected cost after dragging v; null if no estimate.")
    stderr: float | None = Field(description="Its error estimate: the importance samples' "
                                 "standard error, or the quadrature's difference to its "
                                 "embedded rule; null if none.")
    n_samples: int
    ess: float | None = Field(description="Effective sample size of the importance weights.")


class DragOut(BaseModel):
    step: float = Field(description="Drag this far (m), then ask again.")


class DecideTransitionResponse(BaseModel):
    model: ModelRef
    decision: Literal["scoop", "drag"]
    scoop: ScoopOut = Field(description="The best scoop now (its action when decision=scoop).")
    drag: DragOut | None = Field(description="Present when decision=drag.")
    scoop_cost: float
    drag_step: float
    drag_options: list[DragOptionOut]


# --------------------------------------------------------------------------- models
class VersionOut(BaseModel):
    version: str
    status: Literal["active", "not_loaded", "invalid"]
    error: str | None = None


class RequestLimits(BaseModel):
    """The service's request limits (its settings), so a client can check its own settings
    before it acts on anything."""

    max_batch: int = Field(description="Most fill / soil items in one predict.")
    max_samples: int = Field(description="Most importance samples of a decide-transition.")
    max_drag_options: int = Field(
        description="Most drag options remaining_stroke / drag_step of a decide-transition."
    )
    max_trajectory_points: int = Field(description="Most trajectory.n_points of a scoop.")


class ModelInfo(BaseModel):
    name: str
    version: str = Field(description="The active version.")
    versions: list[VersionOut] = Field(description="Every version found, newest first.")
    soil_names: list[str]
    action_names: list[str]
    action_bounds: list[list[float]] = Field(description="[[min, max]] per action (m).")
    drag_step: float = Field(description="Drag step d (m).")
    depth_map_shape: list[int] = Field(description="[H, W] of the depth maps it encodes.")
    model_kind: str
    fill_inputs: Literal["seed", "proprio"] = Field(
        "seed", description="What the fill model reads besides the action: 'seed' the soil "
        "state only; 'proprio' also penetration_depth and dragged_length, which requests to "
        "predict, optimise-scoop and decide-transition must then carry.")
    metrics: dict[str, Any] = Field(description="Training metrics (NMSE, NLPD per model).")
    created_at: str | None = None
    loaded_at: str
    limits: RequestLimits = Field(description="The service's request limits.")


class ModelsResponse(BaseModel):
    models: list[ModelInfo]


class ReloadResponse(BaseModel):
    model: ModelRef
    previous_version: str | None
    loaded_at: str
    load_seconds: float


# --------------------------------------------------------------------------- health
class LiveResponse(BaseModel):
    status: Literal["ok"] = "ok"


class ReadyResponse(BaseModel):
    status: Literal["ready"] = "ready"
    models: list[ModelRef]
