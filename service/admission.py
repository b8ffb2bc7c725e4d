"""Admission control: bounded model work per model, refused at once beyond the bound.

Each model has a lane: at most ``model_concurrency`` requests run its model work at once and at
most ``model_queue`` wait for a slot (per worker process). A request beyond both is refused at
once with 503 ``overloaded`` and ``Retry-After``; it is never queued until its timeout. A
waiting request leaves the queue at its deadline with 503 ``timeout``. The lanes live in the
event loop (the admitting dependency is ``async``); a slot is held until the model work
(which runs in a worker thread) has returned, so the bound counts work that actually runs.

The deadline of a request (``request.state.deadline``, monotonic seconds) is set by
:class:`~bucketfill.service.middleware.TimeoutMiddleware`; :func:`stop_check` turns it into the
``should_stop`` hook of the controller's batched loops, so a request that times out stops its
work within one optimiser iteration.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

from fastapi import Request

from bucketfill.service.errors import ApiError


@dataclass
class _Lane:
    running: int = 0
    waiting: deque[asyncio.Future[None]] = field(default_factory=deque)


class Admission:
    """Per-model slots: ``concurrency`` running, ``queue`` waiting, the rest refused."""

    def __init__(self, concurrency: int, queue: int, retry_after_s: int) -> None:
        self.concurrency = concurrency
        self.queue = queue
        self.retry_after_s = retry_after_s
        self._lanes: dict[str, _Lane] = {}
        self.refused = 0
        """Requests refused with 503 overloaded so far."""

    def load(self, key: str) -> tuple[int, int]:
        """(running, waiting) of the model ``key`` now."""
        lane = self._lanes.get(key)
        return (lane.running, len(lane.waiting)) if lane else (0, 0)

    def _refuse(self, key: str) -> ApiError:
        self.refused += 1
        return ApiError(
            503,
            "overloaded",
            f"model {key} is at its limit of {self.concurrency} running and {self.queue} "
            f"waiting requests; try again in {self.retry_after_s} s",
            headers={"Retry-After": str(self.retry_after_s)},
        )

    async def acquire(self, key: str, deadline: float = math.inf) -> None:
        """Take a slot of ``key``'s lane, waiting in its queue until ``deadline`` at most.

        Raises :class:`ApiError` 503 ``overloaded`` at once when the queue is full, 503
        ``timeout`` when the deadline passes in the queue.
        """
        lane = self._lanes.setdefault(key, _Lane())
        if lane.running < self.concurrency and not lane.waiting:
            lane.running += 1
            return
        if len(lane.waiting) >= self.queue:
            self._drop_if_idle(key, lane)
            raise self._refuse(key)
        slot: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        lane.waiting.append(slot)
        remaining = deadline - time.monotonic()
        try:
            await asyncio.wait_for(asyncio.shield(slot), timeout=max(remaining, 0.0))
        except (TimeoutError, asyncio.CancelledError) as exc:
            if slot.done() and not slot.cancelled():  # handed over as the wait ended
                self.release(key)
            else:
                slot.cancel()
                if slot in lane.waiting:
                    lane.waiting.remove(slot)
                self._drop_if_idle(key, lane)
            if isinstance(exc, asyncio.CancelledError):
                raise
            raise ApiError(
                503,
                "timeout",
                f"the request waited for model {key} past its deadline; try again later",
            ) from None

    def release(self, key: str) -> None:
        """Give back a slot of ``key``: to the first request waiting, else free it."""
        lane = self._lanes.get(key)
        if lane is None:  # pragma: no cover - every release follows an acquire
            return
        while lane.waiting:
            slot = lane.waiting.popleft()
            if not slot.done():
                slot.set_result(None)  # the slot passes on; running stays the same
                return
        lane.running -= 1
        self._drop_if_idle(key, lane)

    def _drop_if_idle(self, key: str, lane: _Lane) -> None:
        if lane.running <= 0 and not lane.waiting:
            self._lanes.pop(key, None)


def _model_key(request: Request, name: object) -> str:
    """The lane of a request: the model it names, or the default model's name."""
    registry = request.app.state.registry
    if isinstance(name, str):
        return name
    active = registry.active_models()
    return active[0].name if active else ""


async def admit(request: Request) -> AsyncIterator[None]:
    """FastAPI dependency of the model endpoints: hold a slot of the model's lane while the
    endpoint runs (see :class:`Admission`)."""
    try:
        body = await request.json()
    except ValueError:  # FastAPI answers an unparseable body itself
        body = None
    name = body.get("model") if isinstance(body, dict) else None
    key = _model_key(request, name)
    admission: Admission = request.app.state.admission
    await admission.acquire(key, getattr(request.state, "deadline", math.inf))
    try:
        yield
    finally:
        admission.release(key)


def stop_check(request: Request) -> Callable[[], bool] | None:
    """The ``should_stop`` hook of a request's model work: True once its deadline has passed
    (None when the request has no deadline)."""
    deadline = getattr(request.state, "deadline", None)
    if deadline is None or not math.isfinite(deadline):
        return None
    return lambda: time.monotonic() >= deadline
