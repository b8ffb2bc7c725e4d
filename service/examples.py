"""Request examples for the OpenAPI document, taken from the model being served.

An example must work against the model a client talks to, so each is built from the active
default model: a soil state and scoop action from the fill model's own training data (a real
point in the encoder's range and inside the action box), for a model whose fill inputs are
``"proprio"`` also that point's penetration depth and dragged length, the drag step, and targets
inside (0, 1.5]. Without a loaded model the document carries no request examples.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bucketfill.service.registry import LoadedModel
from bucketfill.service.routes import world_angle
from bucketfill.service.settings import ServiceSettings


def training_point(model: LoadedModel) -> tuple[list[float], list[float], dict[str, float]]:
    """A (soil state, action, arm state) the fill model was trained on, the action kept in the
    box; the arm state (``penetration_depth``, ``dragged_length``, m) only for a model that
    reads it (``"proprio"``), empty otherwise."""
    bundle = model.bundle
    n_s = len(bundle.soil_names)
    n_p = len(bundle.proprio_names)
    bounds = np.asarray(bundle.action_bounds, dtype=np.float64)
    X = getattr(bundle.fill_model, "train_X", None)
    if X is not None:
        X = np.asarray(X.detach().numpy() if hasattr(X, "detach") else X, dtype=np.float64)
    if X is None or X.ndim != 2 or X.shape[0] == 0 or X.shape[1] != n_s + n_p + bounds.shape[0]:
        arm = {"penetration_depth": 0.0, "dragged_length": 0.0} if n_p else {}
        return [0.0] * n_s, bounds.mean(axis=1).tolist(), arm
    row = X[X.shape[0] // 2]
    action = np.clip(row[n_s + n_p:], bounds[:, 0], bounds[:, 1])
    arm = {}
    if n_p:
        depth, dragged = np.clip(row[n_s:n_s + n_p], 0.0, 100.0)
        arm = {"penetration_depth": round(float(depth), 6),
               "dragged_length": round(float(dragged), 6)}
    return ([round(float(v), 6) for v in row[:n_s]], [round(float(v), 6) for v in action], arm)


def _limit(settings: ServiceSettings | None, name: str) -> int:
    """A request limit of ``settings`` (its default when None)."""
    if settings is None:
        return int(ServiceSettings.model_fields[name].default)
    return int(getattr(settings, name))


def request_examples(model: LoadedModel, settings: ServiceSettings | None = None
                     ) -> dict[tuple[str, str], dict[str, Any]]:
    """(method, path) -> example request body for each endpoint that takes one, inside the
    service's request limits ``settings`` (the default limits when None)."""
    soil, action, arm = training_point(model)
    step = float(model.bundle.drag_step)
    trajectory: dict[str, Any] = {"n_points": min(5, _limit(settings, "max_trajectory_points")),
                                  "start": [0.0, 0.0]}
    if world_angle(model, "theta_end") is None:
        trajectory["theta_end"] = 0.75
    return {
        ("post", "/v1/predict"): {
            "fill": [{"soil_state": soil, "action": action, **arm}],
            "soil": [{"soil_state": soil, "drag_length": step}],
            "interval": 0.9,
        },
        ("post", "/v1/optimise-scoop"): {
            "soil_state": soil,
            **arm,
            "target_fill": 0.65,
            "trajectory": trajectory,
        },
        ("post", "/v1/decide-transition"): {
            "soil_state": soil,
            **arm,
            "target_fill": 0.65,
            "remaining_stroke": min(2, _limit(settings, "max_drag_options")) * step,
            "samples": min(16, _limit(settings, "max_samples")),
        },
    }


def add_examples(schema: dict[str, Any], model: LoadedModel | None,
                 settings: ServiceSettings | None = None) -> dict[str, Any]:
    """Put the request examples of ``model`` into an OpenAPI document (in place; returned)."""
    if model is None:
        return schema
    for (method, path), body in request_examples(model, settings).items():
        operation = schema.get("paths", {}).get(path, {}).get(method)
        if not operation or "requestBody" not in operation:
            continue
        media = operation["requestBody"]["content"]["application/json"]
        media["examples"] = {
            "default": {
                "summary": f"against model {model.name} version {model.version}",
                "value": body,
            }
        }
    return schema
