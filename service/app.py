"""The app factory: ``create_app(settings=None)`` (uvicorn runs it with ``factory=True``).

The lifespan limits torch's threads, sizes the worker-thread pool, loads every bundle set under
the model directory (in a background thread by default, so liveness answers at once and
readiness once loaded) and installs the SIGHUP handler that reloads every model.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio.to_thread
import torch
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from bucketfill.models.bundleset import ControllerBundle, load_prepared
from bucketfill.models.control import ControlSettings
from bucketfill.service.admission import Admission, LaneBounds
from bucketfill.service.errors import install_error_handlers
from bucketfill.service.examples import add_examples
from bucketfill.service.metrics import ServiceMetrics
from bucketfill.service.middleware import (
    BodySizeLimitMiddleware,
    MetricsMiddleware,
    RequestIDMiddleware,
    ShieldMiddleware,
    TimeoutMiddleware,
)
from bucketfill.service.offload import DecisionProcesses
from bucketfill.service.openapi import add_model_schemas
from bucketfill.service.registry import ModelRegistry
from bucketfill.service.routes import router
from bucketfill.service.settings import ServiceSettings, load_settings

logger = logging.getLogger("bucketfill.service")

API_VERSION = "1.0.0"
DESCRIPTION = (
    "The bucketfill model service: fill-factor and soil-state predictions, the optimal scoop and "
    "the drag-or-scoop decision of the trained controller bundle sets. Fill factor is a fraction "
    "(1.0 = struck capacity); lengths are metres. Every error is "
    '`{"error": {"code", "message", "field"}}`.'
)


def _install_sighup(registry: ModelRegistry) -> Any:
    """Reload every model on SIGHUP (main thread only); returns the previous handler."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(
        signal, "SIGHUP"
    ):
        return None

    def on_hup(signum: int, frame: Any) -> None:
        logger.info("SIGHUP: reloading every model")
        threading.Thread(target=registry.reload_all, name="bucketfill-reload", daemon=True).start()

    return signal.signal(signal.SIGHUP, on_hup)


def _drop_security(schema: dict[str, Any]) -> None:
    for item in schema.get("paths", {}).values():
        for operation in item.values():
            if isinstance(operation, dict):
                operation.pop("security", None)
                for code in ("401", "403"):
                    operation.get("responses", {}).pop(code, None)
    schema.get("components", {}).pop("securitySchemes", None)


def control_settings(settings: ServiceSettings) -> ControlSettings:
    """The controller settings every served bundle decides with: each ``decision_<field>``
    setting (``decision_sampler``, ``decision_hessian``) sets ``ControlSettings.<field>``, the
    rest keep their defaults."""
    return ControlSettings(**settings.decision_fields())


def bundle_loader(settings: ServiceSettings) -> Callable[[Path], ControllerBundle]:
    """The registry's loader: :meth:`ControllerBundle.load` with :func:`control_settings`, then
    the amortised starts of ``settings.prepare_targets`` solved (before the bundle serves)."""
    control = control_settings(settings)
    targets = list(settings.prepare_targets)

    def load(path: Path) -> ControllerBundle:
        return load_prepared(path, control, targets)

    return load


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """Build the service app; ``settings`` default to the ``BUCKETFILL_*`` environment."""
    settings = settings if settings is not None else load_settings()
    metrics = ServiceMetrics()

    def _activated(name: str, old_version: str | None, new_version: str) -> None:
        metrics.set_active(name, old_version, new_version)
        offload = app.state.offload
        if offload is not None:  # the children load a new version before they decide with it
            offload.warm([registry.root / name / new_version])

    registry = ModelRegistry(
        settings.model_dir,
        on_activate=_activated,
        on_load=lambda name, ok: metrics.reloads.labels(
            name=name, outcome="ok" if ok else "failed"
        ).inc(),
        loader=bundle_loader(settings),
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        torch.set_num_threads(settings.torch_threads)
        if settings.model_processes:
            app.state.offload = DecisionProcesses(
                settings.model_processes, settings.torch_threads, control_settings(settings),
                settings.prepare_targets)
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.thread_pool_size
        previous = _install_sighup(registry)
        loader: threading.Thread | None = None
        if settings.load_in_background:
            loader = threading.Thread(
                target=_load_then_refresh, name="bucketfill-load", daemon=True
            )
            loader.start()
        else:
            await anyio.to_thread.run_sync(_load_then_refresh)
        try:
            yield
        finally:
            if previous is not None:
                signal.signal(signal.SIGHUP, previous)
            if loader is not None:
                loader.join(timeout=60)
            if app.state.offload is not None:
                app.state.offload.close()
                app.state.offload = None

    app = FastAPI(
        title="bucketfill model service",
        version=API_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.registry = registry
    app.state.offload = None  # DecisionProcesses while serving, with model_processes > 0
    app.state.admission = Admission(
        settings.model_concurrency, settings.model_queue, settings.retry_after_s,
        max_wait_s=settings.model_queue_wait_s,
        light=LaneBounds(settings.light_concurrency, settings.light_queue,
                         settings.model_queue_wait_s),
    )
    install_error_handlers(app)
    app.include_router(router)

    # innermost first: FastAPI <- timeout <- body limit <- shield <- metrics <- request ID
    app.add_middleware(TimeoutMiddleware, timeout_s=settings.request_timeout_s)
    app.add_middleware(
        BodySizeLimitMiddleware,
        max_bytes=settings.max_body_bytes,
        read_timeout_s=settings.body_timeout_s,
    )
    app.add_middleware(ShieldMiddleware)
    app.add_middleware(
        MetricsMiddleware, metrics=metrics, templates=lambda: list(app.openapi()["paths"])
    )
    app.add_middleware(RequestIDMiddleware)

    cache: dict[str, Any] = {}
    lock = threading.Lock()

    def invalidate_openapi() -> None:
        with lock:
            cache.clear()

    def _load_then_refresh() -> None:
        registry.load_all()
        invalidate_openapi()

    def openapi() -> dict[str, Any]:
        active = registry.active_models()
        default = active[0] if active else None
        key = ",".join(f"{m.name}/{m.version}" for m in active)
        with lock:
            if key in cache:
                return dict(cache[key])
        schema = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
        )
        add_model_schemas(schema, active, settings)
        add_examples(schema, default, settings)
        if not settings.auth_enabled:  # document the service as it runs: no auth asked
            _drop_security(schema)
        with lock:
            cache.clear()
            cache[key] = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.state.invalidate_openapi = invalidate_openapi
    return app
