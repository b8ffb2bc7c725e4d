"""The endpoints. They validate, call :class:`ControllerBundle` and shape the answer; no math.

Model work runs in plain ``def`` endpoints, which FastAPI runs in its worker-thread pool, so the
event loop never blocks. Model-dependent checks (soil-state length, depth-map size, action box,
batch and sample limits) raise :class:`InputError` naming the field; the handlers in
:mod:`bucketfill.service.errors` turn them into 422.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from fastapi import APIRouter, Depends, Request, Response

from bucketfill.core.errors import InputError, ModelFitError
from bucketfill.core.geometry import scoop_trajectory
from bucketfill.core.trials import PLAUSIBLE_HEIGHT_M
from bucketfill.models.control import TransitionDecision, drag_options
from bucketfill.service.admission import Admission, admit, admit_light, stop_check
from bucketfill.service.auth import require_token
from bucketfill.service.errors import ApiError
from bucketfill.service.metrics import CONTENT_TYPE, ServiceMetrics
from bucketfill.service.offload import DecisionProcesses
from bucketfill.service.registry import LoadedModel, ModelRegistry
from bucketfill.service.schemas import (
    ArmInput,
    DecideTransitionRequest,
    DecideTransitionResponse,
    DragOptionOut,
    DragOut,
    ErrorResponse,
    FillPredictionOut,
    Interval,
    LatentMoments,
    LiveResponse,
    ModelInfo,
    ModelRef,
    ModelsResponse,
    OptimiseScoopRequest,
    OptimiseScoopResponse,
    PredictRequest,
    PredictResponse,
    ReadyResponse,
    ReloadResponse,
    RequestLimits,
    ScoopOut,
    SoilInput,
    SoilPredictionOut,
    TrajectoryOut,
    VersionOut,
)
from bucketfill.service.settings import ServiceSettings

if TYPE_CHECKING:
    from bucketfill.models.control import ScoopResult


def _err(description: str) -> dict[str, Any]:
    return {"model": ErrorResponse, "description": description}


_AUTH_ERRORS: dict[int | str, dict[str, Any]] = {
    401: _err("Authentication is on and the bearer token is missing."),
    403: _err("Authentication is on and the bearer token is wrong."),
}
_MODEL_ERRORS: dict[int | str, dict[str, Any]] = {
    **_AUTH_ERRORS,
    404: _err("No active model of that name."),
    408: _err("The request body did not arrive within the body deadline."),
    413: _err("The request body is over the limit."),
    422: _err("Invalid input (the field names which)."),
    503: _err(
        "Not ready (no model loaded), the request timed out (`timeout`) or the model is at "
        "its admission limit (`overloaded`, with `Retry-After`)."
    ),
}
# the model endpoints hold a slot of their model's admission lane while they run: the heavy
# lane for the optimisations, the light lane for predict (so heavy work never queues it)
_ADMITTED = [Depends(admit, scope="function")]
_ADMITTED_LIGHT = [Depends(admit_light, scope="function")]

router = APIRouter()
v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_token)])


# --------------------------------------------------------------------------- helpers
def _registry(request: Request) -> ModelRegistry:
    registry: ModelRegistry = request.app.state.registry
    return registry


def _settings(request: Request) -> ServiceSettings:
    settings: ServiceSettings = request.app.state.settings
    return settings


def _metrics(request: Request) -> ServiceMetrics:
    metrics: ServiceMetrics = request.app.state.metrics
    return metrics


def _limit_torch_threads(n: int) -> None:
    """Apply the torch thread limit in this worker thread. OpenMP's limit is per thread (a
    limit set in the main thread does not reach the pool's threads, which then oversubscribe
    the cores and run small GP predictions tens of times slower) and MKL's is per process,
    so it is set at the start of every request's model work (a fraction of a microsecond)."""
    torch.set_num_threads(n)


def _use(request: Request, response: Response, name: str | None) -> LoadedModel:
    """Resolve the model a request names and mark the response with its name and version.

    Called first in every model endpoint, in the worker thread that runs it.
    """
    settings = _settings(request)
    admission: Admission = request.app.state.admission
    # a request whose model work runs alone (this one holds the only slot, over both lanes of
    # every model: a predict beside a decision means neither is alone) takes the cores that
    # concurrent requests would share
    alone = admission.running_total() <= 1
    _limit_torch_threads(settings.solo_threads() if alone else settings.torch_threads)
    model = _registry(request).get(name)
    request.state.model_ref = (model.name, model.version)
    response.headers["X-Model-Name"] = model.name
    response.headers["X-Model-Version"] = model.version
    return model


def _ref(model: LoadedModel) -> ModelRef:
    return ModelRef(name=model.name, version=model.version)


def _finite(value: Any, what: str) -> float:
    x = float(value)
    if not math.isfinite(x):
        raise ModelFitError(f"the model gave a non-finite {what}", field=what)
    return x


def _finite_list(values: Any, what: str) -> list[float]:
    return [_finite(v, what) for v in np.ravel(values)]


def _or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def soil_range(model: LoadedModel) -> np.ndarray:
    """The range (n_s, 2) (min, max) of each soil-state component over the depth maps whose
    every cell lies within ±``PLAUSIBLE_HEIGHT_M`` of the bucket centre: component k of a map m
    is (m - mean)·c_k, so it spans ∓PLAUSIBLE_HEIGHT_M·‖c_k‖₁ - mean·c_k. A soil state outside
    it encodes no plausible soil (the OpenAPI document states the same range)."""
    encoder = model.bundle.encoder
    mean = np.asarray(encoder.mean_, dtype=np.float64)
    comps = np.asarray(encoder.components_, dtype=np.float64)
    reach = PLAUSIBLE_HEIGHT_M * np.abs(comps).sum(axis=1)
    centre = -(comps @ mean)
    return np.column_stack([centre - reach, centre + reach])


def _soil_rows(model: LoadedModel, items: Sequence[SoilInput], prefix: str) -> np.ndarray:
    """Soil states (b, n_s) of the items, encoding the ones given as depth maps."""
    bundle = model.bundle
    n_s = len(bundle.soil_names)
    rows, cols = bundle.depth_map_shape
    S = np.zeros((len(items), n_s))
    maps: list[list[list[float]]] = []
    where: list[int] = []
    for i, item in enumerate(items):
        at = f"{prefix}{i}." if prefix else ""
        if item.soil_state is not None:
            if len(item.soil_state) != n_s:
                raise InputError(
                    f"soil_state must have {n_s} entries ({', '.join(bundle.soil_names)}) "
                    f"for model {model.name}, got {len(item.soil_state)}",
                    field=f"{at}soil_state",
                )
            box = soil_range(model)
            for k, value in enumerate(item.soil_state):
                lo, hi = box[k]
                if not lo <= value <= hi:
                    raise InputError(
                        f"soil_state {bundle.soil_names[k]}={value:.6g} is outside [{lo:.6g}, "
                        f"{hi:.6g}], the range of model {model.name}'s depth maps within "
                        f"±{PLAUSIBLE_HEIGHT_M:g} m",
                        field=f"{at}soil_state.{k}",
                    )
            S[i] = item.soil_state
            continue
        depth_map = item.depth_map or []
        if len(depth_map) != rows or any(len(r) != cols for r in depth_map):
            got_cols = sorted({len(r) for r in depth_map})
            raise InputError(
                f"depth_map must be {rows}×{cols} for model {model.name}, got {len(depth_map)} "
                f"rows of {'/'.join(map(str, got_cols))} values",
                field=f"{at}depth_map",
            )
        maps.append(depth_map)
        where.append(i)
    if maps:
        S[where] = bundle.encode(np.asarray(maps, dtype=np.float64))
    return S


def _arm_rows(model: LoadedModel, items: Sequence[ArmInput], prefix: str,
              indexed: bool = True) -> dict[str, np.ndarray]:
    """The arm's depth and dragged length per item (keyword arguments of the bundle's calls),
    for a model that reads them; empty for one that does not. A missing value is a 422 naming
    the field."""
    if not model.bundle.needs_proprio:
        return {}
    cols: dict[str, list[float]] = {"depth": [], "dragged": []}
    for i, item in enumerate(items):
        at = f"{prefix}.{i}." if indexed else prefix
        for key, field in (("depth", "penetration_depth"), ("dragged", "dragged_length")):
            value = getattr(item, field)
            if value is None:
                raise InputError(
                    f"model {model.name} reads the arm's state (fill inputs 'proprio'): give "
                    f"{field} (m)", field=f"{at}{field}")
            cols[key].append(float(value))
    return {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}


def _check_actions(model: LoadedModel, U: np.ndarray, prefix: str) -> None:
    bounds = np.asarray(model.bundle.action_bounds, dtype=np.float64)
    names = model.bundle.action_names
    for i, u in enumerate(U):
        for j, value in enumerate(u):
            lo, hi = bounds[j]
            if not lo <= value <= hi:
                raise InputError(
                    f"action {names[j]}={value:.6g} is outside model {model.name}'s bounds "
                    f"[{lo:.6g}, {hi:.6g}]",
                    field=f"{prefix}{i}.action.{j}",
                )


def _scoop_out(result: ScoopResult) -> ScoopOut:
    return ScoopOut(
        action=_finite_list(result.action, "action"),
        mean=_finite(result.mean, "mean"),
        variance=_finite(result.var, "variance"),
        cost=_finite(result.cost, "cost"),
        status=result.status,
        iterations=int(result.iterations),
    )


def _count_optimiser(request: Request, model: LoadedModel, endpoint: str, status: str) -> None:
    _metrics(request).record_optimiser(model.name, endpoint, status)


def world_angle(model: LoadedModel, key: str) -> float | None:
    """A scoop angle (rad) of the bundle's rig (``theta_start`` or ``theta_end``; the rig of
    the bundle's manifest, read in :mod:`bucketfill.models.bundlecheck`), or None when the
    model records no rig."""
    rig = getattr(model.bundle, "rig", None)
    value = getattr(rig, key, None) if rig is not None else None
    return float(value) if isinstance(value, int | float) else None


BOUNDS_TOLERANCE = 1e-9
"""How far (m) a ``bounds`` value may lie outside the model's action box: the rounding slack of
the bundle's own check (``ControllerBundle.check_bounds``)."""


def _bounds_in_box(model: LoadedModel, bounds: list[list[float]] | None) -> Any:
    """Tighter bounds clipped to the model's box where they stray past it by no more than the
    rounding slack (so that no action outside the box, e.g. u2 = -1e-300, comes back); bounds
    further out are passed on for the bundle to refuse."""
    if bounds is None:
        return None
    b = np.asarray(bounds, dtype=np.float64)
    box = np.asarray(model.bundle.action_bounds, dtype=np.float64)
    if b.shape != box.shape or np.any(b < box[:, :1] - BOUNDS_TOLERANCE) or np.any(
            b > box[:, 1:] + BOUNDS_TOLERANCE):
        return bounds
    return np.clip(b, box[:, :1], box[:, 1:])


def max_remaining_stroke(model: LoadedModel, settings: ServiceSettings) -> float:
    """The least stroke (m) for which a decision would weigh more than ``max_drag_options``
    drag options of the model's drag step (``control.drag_options``, which counts with its own
    rounding slack): ``remaining_stroke`` must be below it, the OpenAPI document's
    ``exclusiveMaximum``."""
    return _stroke_limit(float(model.bundle.drag_step), int(settings.max_drag_options))


@functools.lru_cache(maxsize=64)
def _stroke_limit(step: float, limit: int) -> float:
    """:func:`max_remaining_stroke` of a drag step and an option limit, found exactly by
    bisection over the doubles (the count only grows with the stroke); cached, as every
    decision asks it (the 64 bisection steps cost ~0.3 ms, a tenth of a decision's HTTP
    overhead)."""

    def bits(x: float) -> int:
        return int(np.float64(x).view(np.int64))

    lo, hi = bits(0.0), bits((limit + 2) * step)  # too_many(lo) is False, too_many(hi) True
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if drag_options(float(np.int64(mid).view(np.float64)), step).size > limit:
            hi = mid
        else:
            lo = mid
    return float(np.int64(hi).view(np.float64))


# --------------------------------------------------------------------------- health
@router.get("/healthz", response_model=LiveResponse, tags=["health"], summary="Liveness")
@router.get("/v2/health/live", response_model=LiveResponse, tags=["health"], summary="Liveness")
async def live() -> LiveResponse:
    """The process answers. Always 200 while it runs."""
    return LiveResponse()


@router.get(
    "/readyz",
    response_model=ReadyResponse,
    tags=["health"],
    summary="Readiness",
    responses={503: _err("No model is loaded (yet).")},
)
@router.get(
    "/v2/health/ready",
    response_model=ReadyResponse,
    tags=["health"],
    summary="Readiness",
    responses={503: _err("No model is loaded (yet).")},
)
async def ready(request: Request) -> ReadyResponse:
    """200 with the active models once at least one is loaded; 503 before."""
    registry = _registry(request)
    if not registry.ready:
        raise ApiError(503, "not_ready", registry.not_ready_reason())
    return ReadyResponse(models=[_ref(m) for m in registry.active_models()])


@router.get(
    "/metrics",
    tags=["health"],
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE.split(";")[0]: {"schema": {"type": "string"}}}}},
)
async def metrics(request: Request) -> Response:
    """The service's metrics in Prometheus text format."""
    return Response(_metrics(request).exposition(), media_type=CONTENT_TYPE)


# --------------------------------------------------------------------------- models
def _info(registry: ModelRegistry, model: LoadedModel, settings: ServiceSettings) -> ModelInfo:
    b = model.bundle
    created = b.manifest.get("created_at")
    return ModelInfo(
        name=model.name,
        version=model.version,
        versions=[
            VersionOut(version=r.version, status=r.status, error=r.error)
            for r in registry.versions(model.name)
        ],
        soil_names=list(b.soil_names),
        action_names=list(b.action_names),
        action_bounds=np.asarray(b.action_bounds, dtype=float).tolist(),
        drag_step=float(b.drag_step),
        depth_map_shape=[int(b.depth_map_shape[0]), int(b.depth_map_shape[1])],
        model_kind=str(b.manifest.get("model_kind", "unknown")),
        fill_inputs="proprio" if b.needs_proprio else "seed",
        metrics=_json_safe(b.metrics),
        created_at=str(created) if created is not None else None,
        loaded_at=model.loaded_at,
        limits=RequestLimits(
            max_batch=settings.max_batch,
            max_samples=settings.max_samples,
            max_drag_options=settings.max_drag_options,
            max_trajectory_points=settings.max_trajectory_points,
        ),
    )


def _json_safe(value: Any) -> Any:
    """Metrics for JSON: non-finite numbers (e.g. NMSE of an empty held-out set) become null."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    return str(value)


@v1.get(
    "/models",
    response_model=ModelsResponse,
    tags=["models"],
    summary="List the active models",
    responses={**_AUTH_ERRORS, 503: _err("Not ready.")},
)
def list_models(request: Request) -> ModelsResponse:
    """Every active model: versions found, input names and bounds, training metrics."""
    registry = _registry(request)
    active = registry.active_models()
    if not active:
        raise ApiError(503, "not_ready", registry.not_ready_reason())
    settings = _settings(request)
    return ModelsResponse(models=[_info(registry, m, settings) for m in active])


@v1.get(
    "/models/{name}",
    response_model=ModelInfo,
    tags=["models"],
    summary="One model",
    responses={**_AUTH_ERRORS, 404: _err("No active model of that name."), 503: _err("Not ready.")},
)
def get_model(name: str, request: Request, response: Response) -> ModelInfo:
    """The active version of model ``name``: versions, inputs, bounds, metrics."""
    model = _use(request, response, name)
    return _info(_registry(request), model, _settings(request))


@v1.post(
    "/models/{name}/reload",
    response_model=ReloadResponse,
    tags=["models"],
    summary="Load the newest version of a model",
    responses={
        **_AUTH_ERRORS,
        404: _err("No model of that name here or on disk."),
        409: _err("The new version failed to load or to pass its checks; the old one serves."),
    },
)
def reload_model(name: str, request: Request, response: Response) -> ReloadResponse:
    """Load the newest version on disk beside the active one; swap it in if it passes."""
    registry = _registry(request)
    with_old = {m.name: m.version for m in registry.active_models()}.get(name)
    if with_old is not None:
        request.state.model_ref = (name, with_old)
    outcome = registry.reload(name)
    model = outcome.model
    request.state.model_ref = (model.name, model.version)
    response.headers["X-Model-Name"] = model.name
    response.headers["X-Model-Version"] = model.version
    request.app.state.invalidate_openapi()
    return ReloadResponse(
        model=_ref(model),
        previous_version=outcome.previous_version,
        loaded_at=model.loaded_at,
        load_seconds=model.load_seconds,
    )


# --------------------------------------------------------------------------- predict
@v1.post(
    "/predict",
    response_model=PredictResponse,
    tags=["control"],
    summary="Predict fill factors and soil states",
    responses=_MODEL_ERRORS,
    dependencies=_ADMITTED_LIGHT,
)
def predict(body: PredictRequest, request: Request, response: Response) -> PredictResponse:
    """Fill-factor predictive moments of (soil, scoop action) pairs and soil-state predictions
    of (soil, drag length) pairs."""
    model = _use(request, response, body.model)
    limit = _settings(request).max_batch
    for name, items in (("fill", body.fill), ("soil", body.soil)):
        if len(items) > limit:
            raise InputError(f"{name} has {len(items)} items; at most {limit}", field=name)
    fill_out: list[FillPredictionOut] = []
    if body.fill:
        S = _soil_rows(model, body.fill, "fill.")
        U = np.asarray([q.action for q in body.fill], dtype=np.float64)
        _check_actions(model, U, "fill.")
        p = model.bundle.predict_fill(S, U, **_arm_rows(model, body.fill, "fill"))
        lower, upper = p.interval(body.interval)
        for i in range(len(body.fill)):
            mean = _finite(p.mean[i], "mean")
            var = _finite(p.var[i], "variance")
            fill_out.append(
                FillPredictionOut(
                    mean=mean,
                    variance=var,
                    latent=LatentMoments(
                        a=_finite(p.a[i], "a"),
                        c2=_finite(p.c2[i], "c2"),
                        mu=_finite(p.mu[i], "mu"),
                        s2=_finite(p.s2[i], "s2"),
                    ),
                    interval=Interval(
                        probability=body.interval,
                        lower=_finite(lower[i], "interval"),
                        upper=_finite(upper[i], "interval"),
                    ),
                )
            )
    soil_out: list[SoilPredictionOut] = []
    if body.soil:
        S = _soil_rows(model, body.soil, "soil.")
        V = np.asarray([q.drag_length for q in body.soil], dtype=np.float64)
        mean_s, var_s = model.bundle.predict_soil(S, V)
        for i in range(len(body.soil)):
            soil_out.append(
                SoilPredictionOut(
                    mean=_finite_list(mean_s[i], "mean"),
                    variance=_finite_list(var_s[i], "variance"),
                )
            )
    return PredictResponse(
        model=_ref(model),
        soil_names=list(model.bundle.soil_names),
        fill=fill_out,
        soil=soil_out,
    )


# --------------------------------------------------------------------------- optimise
@v1.post(
    "/optimise-scoop",
    response_model=OptimiseScoopResponse,
    tags=["control"],
    summary="The optimal scoop action for a soil state",
    responses=_MODEL_ERRORS,
    dependencies=_ADMITTED,
)
def optimise_scoop(
    body: OptimiseScoopRequest, request: Request, response: Response
) -> OptimiseScoopResponse:
    """Minimise the expected squared fill error to ``target_fill`` over the action box."""
    model = _use(request, response, body.model)
    traj_req = body.trajectory
    if traj_req is not None:
        limit = _settings(request).max_trajectory_points
        if traj_req.n_points > limit:
            raise InputError(
                f"trajectory.n_points is {traj_req.n_points}; at most {limit}",
                field="trajectory.n_points",
            )
    S = _soil_rows(model, [body], "")
    result = model.bundle.optimise_scoop(S, body.target_fill,
                                         bounds=_bounds_in_box(model, body.bounds),
                                         should_stop=stop_check(request),
                                         **_arm_rows(model, [body], "", indexed=False))[0]
    _count_optimiser(request, model, "optimise-scoop", result.status)
    scoop = _scoop_out(result)
    trajectory = None
    if traj_req is not None:
        theta_start = traj_req.theta_start
        if theta_start is None:
            theta_start = world_angle(model, "theta_start") or 0.0
        theta_end = traj_req.theta_end
        if theta_end is None:
            theta_end = world_angle(model, "theta_end")
        if theta_end is None:
            raise InputError(
                f"model {model.name} records no scoop end angle: give trajectory.theta_end",
                field="trajectory.theta_end",
            )
        tr = scoop_trajectory(
            np.asarray(scoop.action),
            (traj_req.start[0], traj_req.start[1]),
            theta_start,
            theta_end,
            traj_req.n_points,
        )
        trajectory = TrajectoryOut(
            t=_finite_list(tr.t, "trajectory"),
            x=_finite_list(tr.x, "trajectory"),
            z=_finite_list(tr.z, "trajectory"),
            theta=_finite_list(tr.theta, "trajectory"),
        )
    return OptimiseScoopResponse(
        model=_ref(model),
        action_names=list(model.bundle.action_names),
        target_fill=body.target_fill,
        trajectory=trajectory,
        **scoop.model_dump(),
    )


# --------------------------------------------------------------------------- decide


def _decide(request: Request, model: LoadedModel, kwargs: dict[str, Any]) -> TransitionDecision:
    """``model.bundle.decide_transition(**kwargs)``: in a child process (``model_processes``)
    when other model work of this worker runs beside it and a child is free, else here."""
    offload: DecisionProcesses | None = request.app.state.offload
    admission: Admission = request.app.state.admission
    where = "thread"
    if offload is not None and admission.running_total() > 1 and offload.ready(model.path):
        with offload.child() as taken:
            if taken:
                d = offload.decide(model.path, kwargs,
                                   getattr(request.state, "deadline", math.inf))
                if d is not None:
                    _metrics(request).decision_runs.labels(model=model.name, where="child").inc()
                    return d
                where = "thread_after_child"
    d = model.bundle.decide_transition(should_stop=stop_check(request), **kwargs)
    _metrics(request).decision_runs.labels(model=model.name, where=where).inc()
    return d  # type: ignore[no-any-return]


@v1.post(
    "/decide-transition",
    response_model=DecideTransitionResponse,
    tags=["control"],
    summary="Scoop now or drag one more step",
    responses=_MODEL_ERRORS,
    dependencies=_ADMITTED,
)
def decide_transition(
    body: DecideTransitionRequest, request: Request, response: Response
) -> DecideTransitionResponse:
    """Compare the cost of scooping now with the expected cost after each allowed drag."""
    model = _use(request, response, body.model)
    settings = _settings(request)
    if body.samples is not None and body.samples > settings.max_samples:
        raise InputError(
            f"samples is {body.samples}; at most {settings.max_samples}", field="samples"
        )
    step = float(model.bundle.drag_step)
    if body.remaining_stroke >= max_remaining_stroke(model, settings):
        raise InputError(
            f"remaining_stroke {body.remaining_stroke:g} m allows more than "
            f"{settings.max_drag_options} drag steps of {step:g} m",
            field="remaining_stroke",
        )
    S = _soil_rows(model, [body], "")
    arm = {k: float(v[0]) for k, v in _arm_rows(model, [body], "", indexed=False).items()}
    d = _decide(request, model, {"s": S[0], "y_d": body.target_fill,
                                 "remaining_stroke": body.remaining_stroke, "k": body.samples,
                                 "bounds": _bounds_in_box(model, body.bounds), **arm})
    _count_optimiser(request, model, "decide-transition", d.scoop.status)
    _metrics(request).decisions.labels(model=model.name, outcome=d.decision).inc()
    return DecideTransitionResponse(
        model=_ref(model),
        decision=d.decision,
        scoop=_scoop_out(d.scoop),
        drag=DragOut(step=_finite(d.drag_step, "drag_step")) if d.decision == "drag" else None,
        scoop_cost=_finite(d.scoop_cost, "scoop_cost"),
        drag_step=_finite(d.drag_step, "drag_step"),
        drag_options=[
            DragOptionOut(
                length=_finite(o.length, "length"),
                cost=_or_none(o.cost),
                stderr=_or_none(o.stderr),
                n_samples=int(o.n_samples),
                ess=_or_none(o.ess),
            )
            for o in d.drag_options
        ],
    )


router.include_router(v1)
