"""``bucketfill serve``: run the model service under uvicorn.

The options override the ``BUCKETFILL_*`` environment; the merged settings are validated here and
passed to the worker processes through the environment, where the app factory
(:func:`bucketfill.service.app.create_app`) reads them again.
"""

from __future__ import annotations

import os
from pathlib import Path

import click

from bucketfill.core.errors import InputError
from bucketfill.service.settings import load_settings

APP_FACTORY = "bucketfill.service.app:create_app"


@click.command("serve")
@click.option(
    "--model-dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Bundle root MODEL_DIR/<name>/<version>/ (env BUCKETFILL_MODEL_DIR).",
)
@click.option("--host", default=None, help="Interface to bind (env BUCKETFILL_HOST; 127.0.0.1).")
@click.option("--port", type=int, default=None, help="TCP port (env BUCKETFILL_PORT; 8000).")
@click.option("--workers", type=int, default=None, help="Worker processes (BUCKETFILL_WORKERS).")
@click.option(
    "--log-level",
    default=None,
    type=click.Choice(["critical", "error", "warning", "info", "debug", "trace"]),
    help="Log level (env BUCKETFILL_LOG_LEVEL; info).",
)
def serve(
    model_dir: Path | None,
    host: str | None,
    port: int | None,
    workers: int | None,
    log_level: str | None,
) -> None:
    """Serve the controller bundle sets under MODEL_DIR over HTTP."""
    overrides = {
        "model_dir": model_dir,
        "host": host,
        "port": port,
        "workers": workers,
        "log_level": log_level,
    }
    given = {k: v for k, v in overrides.items() if v is not None}
    if "model_dir" not in given and "BUCKETFILL_MODEL_DIR" not in os.environ:
        raise InputError("give --model-dir or set BUCKETFILL_MODEL_DIR", field="model_dir")
    settings = load_settings(**given)
    if not settings.model_dir.is_dir():
        raise InputError(f"model directory {settings.model_dir} does not exist", field="model_dir")
    # OpenMP reads these when torch loads, in every worker process and thread
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(settings.torch_threads))
    for key, value in given.items():
        text = str(settings.model_dir.resolve()) if key == "model_dir" else str(value)
        os.environ[f"BUCKETFILL_{key.upper()}"] = text

    import uvicorn

    from bucketfill.service.edge import EDGE_PROTOCOL

    uvicorn.run(
        APP_FACTORY,
        factory=True,
        http=EDGE_PROTOCOL,  # head size and deadline, connection cap (service/edge.py)
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_level=settings.log_level,
        timeout_keep_alive=settings.keep_alive_s,
        access_log=settings.log_level in ("debug", "trace"),
    )
