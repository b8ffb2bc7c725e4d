"""The hardened HTTP/1.1 edge: uvicorn's httptools protocol with the limits it lacks.

uvicorn (``bucketfill serve`` runs it with ``http=EDGE_PROTOCOL``) bounds the keep-alive idle
time but not the request head: it buffers a head of any size and waits for it forever, and the
ASGI app only sees a request once its head is complete. :class:`EdgeProtocol` adds, per
connection:

- **head size**: a request line and headers over ``max_header_bytes`` get 431
  ``header_too_large`` and the connection is closed, whether the head is still arriving (counted
  as the bytes come, so nothing beyond the limit and one read is buffered) or complete;
- **head deadline**: a head not complete within ``header_timeout_s`` of the connection's
  opening (first request) or of the request's first byte (later requests) gets 408
  ``request_timeout`` and the connection is closed (this also closes connections that never
  send anything);
- **connection cap**: a connection opened while ``max_connections`` are open gets 503
  ``overloaded`` with ``Retry-After`` on its first request, and is closed.

The body deadline (``body_timeout_s``, 408) lives in the ASGI layer
(:class:`~bucketfill.service.middleware.BodySizeLimitMiddleware`), which reads every body. The
refusals carry the service's one error shape (:func:`~bucketfill.service.errors.error_bytes`).
The limits come from the service settings (``BUCKETFILL_*``), read once per worker process.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any, ClassVar

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from bucketfill.service.errors import error_bytes

EDGE_PROTOCOL = "bucketfill.service.edge:EdgeProtocol"
"""The import string uvicorn's ``http`` option takes."""


@dataclass(frozen=True)
class EdgeLimits:
    """The limits :class:`EdgeProtocol` enforces (see the module docstring)."""

    max_header_bytes: int = 32_768
    header_timeout_s: float = 10.0
    max_connections: int = 512
    retry_after_s: int = 1

    @classmethod
    def from_settings(cls) -> EdgeLimits:
        """The limits of the ``BUCKETFILL_*`` settings of this process."""
        from bucketfill.service.settings import load_settings

        s = load_settings()
        return cls(s.max_header_bytes, s.header_timeout_s, s.max_connections, s.retry_after_s)


def refusal(
    status: int, code: str, message: str, headers: dict[str, str] | None = None
) -> bytes:
    """A complete HTTP/1.1 error response in the one error shape that closes the connection."""
    body = error_bytes(code, message)
    lines = [
        f"HTTP/1.1 {status} {HTTPStatus(status).phrase}",
        "content-type: application/json",
        f"content-length: {len(body)}",
        "connection: close",
        *(f"{k}: {v}" for k, v in (headers or {}).items()),
    ]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body


class EdgeProtocol(HttpToolsProtocol):
    """uvicorn's httptools HTTP/1.1 protocol with head-size, head-deadline and connection
    limits (see the module docstring)."""

    limits: ClassVar[EdgeLimits | None] = None
    """The limits of this process (read from the settings at the first connection)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if EdgeProtocol.limits is None:
            EdgeProtocol.limits = EdgeLimits.from_settings()
        self._limits: EdgeLimits = EdgeProtocol.limits
        self._reading_head = True
        self._head_bytes = 0
        self._head_timer: asyncio.TimerHandle | None = None
        self._over_cap = False
        self._refused = False

    # -- refusals ---------------------------------------------------------------------------

    def _busy(self) -> bool:
        """A response of an earlier request on this connection is still being made."""
        return self.cycle is not None and not self.cycle.response_complete

    def _refuse(
        self, status: int, code: str, message: str, headers: dict[str, str] | None = None
    ) -> None:
        self._refused = True
        self._cancel_head_timer()
        if self.transport.is_closing():
            return
        if not self._busy():  # never write into another request's response
            self.transport.write(refusal(status, code, message, headers))
        self.transport.close()

    def _head_too_large(self) -> None:
        self._refuse(
            431,
            "header_too_large",
            f"the request head is over the limit of {self._limits.max_header_bytes} bytes",
        )

    # -- the head deadline ------------------------------------------------------------------

    def _arm_head_timer(self) -> None:
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(
                self._limits.header_timeout_s, self._head_timed_out
            )

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self._refused or not self._reading_head:
            return
        if self._busy():  # a pipelined head waits for the response before it: look again
            self._arm_head_timer()
            return
        self._refuse(
            408,
            "request_timeout",
            f"the request head did not arrive within {self._limits.header_timeout_s:g} s",
        )

    # -- protocol and parser callbacks --------------------------------------------------------

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._over_cap = len(self.connections) > self._limits.max_connections
        self._arm_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return
        if self._reading_head:
            self._head_bytes += len(data)
        super().data_received(data)
        if (
            not self._refused
            and self._reading_head
            and self._head_bytes > self._limits.max_header_bytes
        ):
            self._head_too_large()

    def on_message_begin(self) -> None:
        if self._refused:
            return
        self._reading_head = True
        self._arm_head_timer()
        super().on_message_begin()

    def on_url(self, url: bytes) -> None:
        if not self._refused:
            super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        if not self._refused:
            super().on_header(name, value)

    def on_headers_complete(self) -> None:
        if self._refused:
            return
        self._reading_head = False
        self._cancel_head_timer()
        size = len(self.url) + sum(len(k) + len(v) + 4 for k, v in self.headers)
        if size > self._limits.max_header_bytes:
            self._head_too_large()
            return
        if self._over_cap:
            self._refuse(
                503,
                "overloaded",
                f"the service has its limit of {self._limits.max_connections} connections "
                f"open; try again in {self._limits.retry_after_s} s",
                {"Retry-After": str(self._limits.retry_after_s)},
            )
            return
        super().on_headers_complete()

    def on_body(self, body: bytes) -> None:
        if not self._refused:
            super().on_body(body)

    def on_message_complete(self) -> None:
        if self._refused:
            return
        super().on_message_complete()
        self._reading_head = True
        self._head_bytes = 0
