"""The OpenAPI document as the service runs: what each model it serves takes, exactly.

The request schemas of ``service.schemas`` say what holds for every model (types, finiteness,
exactly one of ``soil_state`` and ``depth_map``, targets in (0, 1.5]). What depends on the model
(the soil-state length n_s, the depth-map size H×W, the action box, whether the arm state is
required, whether a trajectory needs ``theta_end``) and on the settings (batch, sample, drag
option and trajectory limits) is checked by the routes; this module writes the same checks into
the document. Each model request schema becomes a ``oneOf`` with one form per active model,
told apart by ``model``: the first active model's form also takes ``model`` absent or ``null``
(the default model). Without an active model the document keeps the generic schemas (every model
request is then a 503).
"""

from __future__ import annotations

import copy
from typing import Any

from bucketfill.service.registry import LoadedModel
from bucketfill.service.routes import (
    BOUNDS_TOLERANCE,
    max_remaining_stroke,
    soil_range,
    world_angle,
)
from bucketfill.service.settings import ServiceSettings

# request schema -> the item schemas it refers to, by property
_REQUESTS = ("PredictRequest", "OptimiseScoopRequest", "DecideTransitionRequest")
_ITEMS = {"fill": "FillQuery", "soil": "SoilQuery"}


def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{name}"}


def _not_null(prop: dict[str, Any]) -> dict[str, Any]:
    """The non-null branch of an optional field's ``anyOf`` (the field's schema itself if none)."""
    for branch in prop.get("anyOf", []):
        if branch.get("type") != "null":
            return branch  # type: ignore[no-any-return]
    return prop


def _required(schema: dict[str, Any], field: str) -> None:
    """Make ``field`` required and not ``null``."""
    prop = schema["properties"][field]
    keep = {k: v for k, v in prop.items() if k in ("title", "description")}
    schema["properties"][field] = {**_not_null(prop), **keep}
    if field not in schema.setdefault("required", []):
        schema["required"].append(field)


def _soil(schema: dict[str, Any], model: LoadedModel) -> None:
    bundle = model.bundle
    n_s = len(bundle.soil_names)
    rows, cols = bundle.depth_map_shape
    state = _not_null(schema["properties"]["soil_state"])
    state["minItems"] = state["maxItems"] = n_s
    state.pop("items", None)
    state["prefixItems"] = [{"type": "number", "minimum": float(lo), "maximum": float(hi)}
                            for lo, hi in soil_range(model)]
    state["items"] = False
    depth_map = _not_null(schema["properties"]["depth_map"])
    depth_map["minItems"] = depth_map["maxItems"] = rows
    depth_map["items"]["minItems"] = depth_map["items"]["maxItems"] = cols


def _arm(schema: dict[str, Any], model: LoadedModel) -> None:
    if model.bundle.needs_proprio:
        for field in ("penetration_depth", "dragged_length"):
            _required(schema, field)


def _box(model: LoadedModel, tolerance: float = 0.0) -> list[dict[str, Any]]:
    return [
        {"type": "number", "minimum": float(lo) - tolerance, "maximum": float(hi) + tolerance}
        for lo, hi in model.bundle.action_bounds
    ]


def _action(schema: dict[str, Any], model: LoadedModel) -> None:
    prop = schema["properties"]["action"]
    prop.pop("items", None)
    prop["prefixItems"] = _box(model)
    prop["items"] = False


def _bounds(schema: dict[str, Any], model: LoadedModel) -> None:
    rows = _not_null(schema["properties"]["bounds"])
    rows.pop("items", None)
    rows["prefixItems"] = [
        {"type": "array", "items": value, "minItems": 2, "maxItems": 2}
        for value in _box(model, BOUNDS_TOLERANCE)
    ]
    rows["items"] = False


def _model_field(schema: dict[str, Any], model: LoadedModel, default: bool) -> None:
    prop = schema["properties"]["model"]
    keep = {k: v for k, v in prop.items() if k in ("title", "description")}
    if default:
        schema["properties"]["model"] = {
            "anyOf": [{"type": "string", "const": model.name}, {"type": "null"}], **keep}
    else:
        schema["properties"]["model"] = {"type": "string", "const": model.name, **keep}
        schema.setdefault("required", []).append("model")


def _specialise(components: dict[str, Any], base: dict[str, Any], model: LoadedModel,
                default: bool, settings: ServiceSettings) -> dict[str, dict[str, Any]]:
    """The model's forms of the request schemas (and of the item schemas they refer to)."""
    out: dict[str, dict[str, Any]] = {}
    tag = model.name

    def item(kind: str) -> str:
        name = f"{_ITEMS[kind]}.{tag}"
        schema = copy.deepcopy(base[_ITEMS[kind]])
        _soil(schema, model)
        if kind == "fill":
            _arm(schema, model)
            _action(schema, model)
        out[name] = schema
        return name

    predict = copy.deepcopy(base["PredictRequest"])
    for kind in ("fill", "soil"):
        prop = predict["properties"][kind]
        prop["items"] = _ref(item(kind))
        prop["maxItems"] = min(int(prop.get("maxItems", settings.max_batch)), settings.max_batch)
    _model_field(predict, model, default)
    out[f"PredictRequest.{tag}"] = predict

    optimise = copy.deepcopy(base["OptimiseScoopRequest"])
    _soil(optimise, model)
    _arm(optimise, model)
    _bounds(optimise, model)
    _model_field(optimise, model, default)
    trajectory = copy.deepcopy(base["TrajectoryRequest"])
    n_points = trajectory["properties"]["n_points"]
    n_points["maximum"] = settings.max_trajectory_points
    if world_angle(model, "theta_end") is None:
        _required(trajectory, "theta_end")
    out[f"TrajectoryRequest.{tag}"] = trajectory
    prop = optimise["properties"]["trajectory"]
    for branch in prop.get("anyOf", []):
        if branch.get("$ref", "").endswith("/TrajectoryRequest"):
            branch["$ref"] = _ref(f"TrajectoryRequest.{tag}")["$ref"]
    out[f"OptimiseScoopRequest.{tag}"] = optimise

    decide = copy.deepcopy(base["DecideTransitionRequest"])
    _soil(decide, model)
    _arm(decide, model)
    _bounds(decide, model)
    _model_field(decide, model, default)
    samples = _not_null(decide["properties"]["samples"])
    samples["maximum"] = settings.max_samples
    stroke = decide["properties"]["remaining_stroke"]
    stroke["exclusiveMaximum"] = max_remaining_stroke(model, settings)
    out[f"DecideTransitionRequest.{tag}"] = decide
    return out


def add_model_schemas(schema: dict[str, Any], models: list[LoadedModel],
                      settings: ServiceSettings) -> dict[str, Any]:
    """Write what each active model takes into an OpenAPI document (in place; returned).

    ``models`` are the active models, the default (the first) first."""
    components = schema.get("components", {}).get("schemas", {})
    if not models or not all(name in components for name in (*_REQUESTS, *_ITEMS.values(),
                                                               "TrajectoryRequest")):
        return schema
    base = copy.deepcopy(components)
    for i, model in enumerate(models):
        components.update(_specialise(components, base, model, i == 0, settings))
    for request in _REQUESTS:
        components[request] = {
            "title": request,
            "description": "One form per model the service serves, told apart by `model` "
            "(absent or null: the first, the default model).",
            "oneOf": [_ref(f"{request}.{model.name}") for model in models],
        }
    return schema
