"""Raw ASGI middlewares: request ID, metrics, last-resort error shield, body limits, timeout.

They are plain ASGI (no ``BaseHTTPMiddleware``) so that they see every response, including the
ones the others make, and so that streaming (chunked) request bodies are counted as they arrive.
Order, outermost first (see :func:`bucketfill.service.app.create_app`): request ID → metrics →
shield → body limit → timeout → FastAPI.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import time
import uuid
from collections.abc import Callable

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from bucketfill.service.errors import error_bytes
from bucketfill.service.metrics import ServiceMetrics

logger = logging.getLogger("bucketfill.service")

REQUEST_ID_HEADER = "X-Request-ID"
# an incoming ID is echoed only when it is short, visible ASCII (no header injection)
_VALID_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:/+=@-]{1,128}$")


async def _send_error(
    send: Send,
    status: int,
    code: str,
    message: str,
    field: str | None = None,
    close: bool = False,
) -> None:
    body = error_bytes(code, message, field)
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
    ]
    if close:  # the rest of the request was not read: the connection cannot carry another
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def request_id_of(scope: Scope) -> str | None:
    """The request ID the middleware assigned to this request (None outside a request)."""
    state = scope.get("state") or {}
    value = state.get("request_id")
    return value if isinstance(value, str) else None


class RequestIDMiddleware:
    """Echo a sane incoming ``X-Request-ID`` or make one (uuid4 hex); put it on every response."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = None
        for key, value in scope.get("headers", []):
            if key.lower() == b"x-request-id":
                incoming = value.decode("latin-1")
                break
        rid = incoming if incoming and _VALID_REQUEST_ID.match(incoming) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message)[REQUEST_ID_HEADER] = rid
            await send(message)

        await self.app(scope, receive, send_with_id)


class MetricsMiddleware:
    """Request-duration histogram by route template and status; requests-in-flight gauge.

    The template is the one the router matched (``scope["route"]``); a request answered before
    routing (413) is matched against ``templates()`` (the documented paths), else "unmatched",
    so that labels never carry raw paths.
    """

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics, templates: Callable[[], list[str]]):
        self.app = app
        self.metrics = metrics
        self.templates = templates
        self._patterns: list[tuple[re.Pattern[str], str]] | None = None

    def _fallback(self, path: str) -> str:
        if self._patterns is None:
            self._patterns = [
                (re.compile("^" + re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(t)) + "$"), t)
                for t in self.templates()
            ]
        for pattern, template in self._patterns:
            if pattern.match(path):
                return template
        return "unmatched"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = {"code": 500}

        async def send_recording(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        start = time.perf_counter()
        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_recording)
        finally:
            self.metrics.in_flight.dec()
            route = scope.get("route")
            template = getattr(route, "path", None) or self._fallback(scope.get("path", ""))
            self.metrics.request_duration.labels(
                method=scope["method"], route=template, status=str(status["code"])
            ).observe(time.perf_counter() - start)


class ShieldMiddleware:
    """Last resort: an unexpected exception becomes a 500 in the error shape, never a crash.

    No input is meant to get here (the contract tests check that no request gets a 5xx); it
    exists so that a bug answers in the contract's shape and the server keeps serving.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = {"value": False}

        async def send_tracking(message: Message) -> None:
            if message["type"] == "http.response.start":
                started["value"] = True
            await send(message)

        try:
            await self.app(scope, receive, send_tracking)
        except Exception:
            logger.exception(
                "unexpected error on %s %s (request %s)",
                scope.get("method"),
                scope.get("path"),
                request_id_of(scope),
            )
            if not started["value"]:
                await _send_error(send, 500, "internal_error", "internal error")


class BodySizeLimitMiddleware:
    """Refuse request bodies over ``max_bytes`` with 413, whether sized or chunked, and bodies
    that do not arrive in full within ``read_timeout_s`` of the request head with 408.

    A declared ``Content-Length`` over the limit is refused before anything is read; otherwise
    the body is read (counting chunks as they come, so a chunked body is cut off at the limit,
    never buffered beyond it) and replayed to the application. A 408 closes the connection
    (``Connection: close``): its unread rest cannot carry another request.
    """

    def __init__(self, app: ASGIApp, max_bytes: int, read_timeout_s: float = math.inf) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.read_timeout_s = read_timeout_s

    def _too_large(self) -> str:
        return f"request body is over the limit of {self.max_bytes} bytes"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        for key, value in scope.get("headers", []):
            if key.lower() == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > self.max_bytes:
                    await _send_error(send, 413, "payload_too_large", self._too_large())
                    return
        messages: list[Message] = []
        total = 0
        too_large = False
        try:
            async with asyncio.timeout(
                self.read_timeout_s if math.isfinite(self.read_timeout_s) else None
            ):
                while True:
                    message = await receive()
                    messages.append(message)
                    if message["type"] != "http.request":
                        break
                    total += len(message.get("body", b""))
                    if total > self.max_bytes:
                        too_large = True
                        break
                    if not message.get("more_body", False):
                        break
        except TimeoutError:
            await _send_error(
                send,
                408,
                "request_timeout",
                f"the request body did not arrive within {self.read_timeout_s:g} s",
                close=True,
            )
            return
        if too_large:
            await _send_error(send, 413, "payload_too_large", self._too_large())
            return
        body = b"".join(m.get("body", b"") for m in messages if m["type"] == "http.request")
        replay: list[Message] = [{"type": "http.request", "body": body, "more_body": False}]
        replay += [m for m in messages if m["type"] != "http.request"]

        async def replaying_receive() -> Message:
            if replay:
                return replay.pop(0)
            return await receive()

        await self.app(scope, replaying_receive, send)


class TimeoutMiddleware:
    """Answer 503 ``timeout`` when a request runs longer than ``timeout_s`` seconds.

    The request's deadline (``time.monotonic()`` seconds) is put in ``scope["state"]
    ["deadline"]``: admission stops waiting for a slot at it and the model work, which runs in
    a worker thread and cannot be interrupted, checks it once per optimiser iteration and stops
    (:func:`bucketfill.service.admission.stop_check`). The request's task is left to finish
    that way in the background and its late response is dropped, so the client gets its
    answer in time and the server keeps its threads accounted for.
    """

    def __init__(self, app: ASGIApp, timeout_s: float) -> None:
        self.app = app
        self.timeout_s = timeout_s
        self._background: set[asyncio.Future[None]] = set()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        scope.setdefault("state", {})["deadline"] = time.monotonic() + self.timeout_s
        state = {"started": False, "timed_out": False}

        async def guarded_send(message: Message) -> None:
            if state["timed_out"]:
                return
            if message["type"] == "http.response.start":
                state["started"] = True
            await send(message)

        task = asyncio.ensure_future(self.app(scope, receive, guarded_send))
        done, _ = await asyncio.wait({task}, timeout=self.timeout_s)
        if task in done:
            task.result()
            return
        if state["started"]:  # already answering: let it finish
            await task
            return
        state["timed_out"] = True
        self._background.add(task)
        task.add_done_callback(self._finished_late)
        await _send_error(
            send,
            503,
            "timeout",
            f"the request ran over the limit of {self.timeout_s:g} s; try again later",
        )

    def _finished_late(self, task: asyncio.Future[None]) -> None:
        self._background.discard(task)
        if not task.cancelled() and task.exception() is not None:
            logger.error("a timed-out request failed later: %r", task.exception())
