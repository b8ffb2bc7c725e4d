"""The one place where errors become HTTP responses.

Every error the service returns has the shape ``{"error": {"code", "message", "field"}}``:
FastAPI's own validation errors (422), unknown routes (404), wrong methods (405), bucketfill
errors raised by the models (:data:`STATUS_BY_ERROR`), the service's own refusals
(:class:`ApiError`: 401/403/404/409/413/503), numerical failures of the math libraries on
extreme input (:data:`NUMERICAL_ERRORS`, 422 ``numerical_failure``) and, as a last resort that no
input should reach, unexpected exceptions (500). The raw ASGI middlewares and the HTTP protocol
(:mod:`bucketfill.service.edge`) write the same shape with :func:`error_bytes` (408/413/431/503).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from bucketfill.core.errors import (
    BucketfillError,
    BundleError,
    DeviceError,
    InputError,
    ModelFitError,
    ServiceError,
    WorkCancelled,
    WorldError,
)

logger = logging.getLogger("bucketfill.service")

# bucketfill error family -> (HTTP status, error code); the first matching class wins.
STATUS_BY_ERROR: tuple[tuple[type[BucketfillError], int, str], ...] = (
    (WorkCancelled, 503, "timeout"),  # the request's deadline stopped the model work
    (InputError, 422, "invalid_input"),
    (ModelFitError, 422, "numerical_failure"),
    (BundleError, 409, "bundle_error"),
    (ServiceError, 503, "unavailable"),
    (WorldError, 422, "invalid_input"),
    (DeviceError, 503, "unavailable"),
    (BucketfillError, 422, "invalid_input"),
)

# what the math libraries raise when an input, extreme but finite, breaks a computation (an
# eigendecomposition of a non-finite Hessian, an overflow): 422 numerical_failure, never a 500
NUMERICAL_ERRORS: tuple[type[Exception], ...] = (
    torch.linalg.LinAlgError,
    np.linalg.LinAlgError,
    FloatingPointError,
    OverflowError,
)

_CODE_BY_STATUS = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    408: "request_timeout",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "invalid_input",
    503: "unavailable",
}


class ApiError(Exception):
    """A refusal of the service itself: status, machine-readable code, message, field."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.headers = headers or {}


def error_body(code: str, message: str, field: str | None = None) -> dict[str, Any]:
    """The JSON body of every error response."""
    return {"error": {"code": code, "message": message, "field": field}}


def error_bytes(code: str, message: str, field: str | None = None) -> bytes:
    """:func:`error_body` serialised, for the raw ASGI middlewares."""
    return json.dumps(error_body(code, message, field)).encode()


def status_for(exc: BucketfillError) -> tuple[int, str]:
    """HTTP status and error code of a bucketfill error (see :data:`STATUS_BY_ERROR`)."""
    for cls, status, code in STATUS_BY_ERROR:
        if isinstance(exc, cls):
            return status, code
    return 422, "invalid_input"  # pragma: no cover - BucketfillError is the last row


def _model_headers(request: Request) -> dict[str, str]:
    ref = getattr(request.state, "model_ref", None)
    if ref is None:
        return {}
    return {"X-Model-Name": ref[0], "X-Model-Version": ref[1]}


def _loc_to_field(loc: Sequence[Any]) -> str | None:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:]
    # pydantic names the union/validator branch in the location; keep only data keys
    parts = [p for p in parts if not p.startswith("function-") and "[" not in p]
    return ".".join(parts) or None


def _respond(
    request: Request,
    status: int,
    code: str,
    message: str,
    field: str | None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    all_headers = {**_model_headers(request), **(headers or {})}
    return JSONResponse(error_body(code, message, field), status_code=status, headers=all_headers)


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the one shape."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return _respond(request, exc.status, exc.code, exc.message, exc.field, exc.headers)

    @app.exception_handler(BucketfillError)
    async def _bucketfill_error(request: Request, exc: BucketfillError) -> JSONResponse:
        status, code = status_for(exc)
        return _respond(request, status, code, exc.message, exc.field)

    async def _numerical_error(request: Request, exc: Exception) -> JSONResponse:
        logger.warning("numerical failure on %s %s: %r", request.method, request.url.path, exc)
        return _respond(
            request,
            422,
            "numerical_failure",
            f"the model could not evaluate this input ({type(exc).__name__})",
            None,
        )

    for cls in NUMERICAL_ERRORS:
        app.add_exception_handler(cls, _numerical_error)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
        field = _loc_to_field(first.get("loc", ()))
        msg = str(first.get("msg", "invalid request")).removeprefix("Value error, ")
        if first.get("type") == "json_invalid":
            msg = "request body is not valid JSON"
            field = None
        message = f"{field}: {msg}" if field else msg
        if len(errors) > 1:
            message += f" (and {len(errors) - 1} more)"
        return _respond(request, 422, "invalid_input", message, field)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400:  # an unparseable body (not UTF-8, not JSON) is invalid input
            return _respond(
                request, 422, "invalid_input", "request body is not valid UTF-8 JSON", None
            )
        code = _CODE_BY_STATUS.get(exc.status_code, "http_error")
        detail = exc.detail if isinstance(exc.detail, str) else "request refused"
        return _respond(request, exc.status_code, code, detail, None, dict(exc.headers or {}))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:  # pragma: no cover
        logger.exception("unexpected error on %s %s", request.method, request.url.path)
        return _respond(request, 500, "internal_error", "internal error", None)
