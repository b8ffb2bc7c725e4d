"""Admission control: bounded model work per model, refused at once beyond the bound.

Each model has a lane: at most ``model_concurrency`` requests run its model work at once and at
most ``model_queue`` wait for a slot (per worker process). A request beyond both is refused at
once with 503 ``overloaded`` and ``Retry-After``; it is never queued until its timeout. The wait
in the queue is bounded too (``model_queue_wait_s``): a request is refused at once when the
lane's recent work time says its wait would be longer (the moving average of the time a slot
was held, times the requests ahead of it per slot), and a waiting request still without a slot
at the bound leaves with 503 ``overloaded`` and ``Retry-After``, or at its deadline, if that
comes first, with 503 ``timeout``. So under overload every request is answered within the wait
bound plus its own work time. The lanes live in the event loop (the admitting dependency is
``async``); a slot is held until the model work (which runs in a worker thread) has returned,
so the bound counts work that actually runs.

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
    """Per-model slots: ``concurrency`` running, ``queue`` waiting (each for ``max_wait_s`` at
    most), the rest refused."""

    EWMA_WEIGHT = 0.2
    """Weight of the newest work time in a lane's moving average."""

    def __init__(self, concurrency: int, queue: int, retry_after_s: int,
                 max_wait_s: float = math.inf) -> None:
        self.concurrency = concurrency
        self.queue = queue
        self.retry_after_s = retry_after_s
        self.max_wait_s = max_wait_s
        self._lanes: dict[str, _Lane] = {}
        self._work_s: dict[str, float] = {}
        self.refused = 0
        """Requests refused with 503 overloaded so far."""

    def load(self, key: str) -> tuple[int, int]:
        """(running, waiting) of the model ``key`` now."""
        lane = self._lanes.get(key)
        return (lane.running, len(lane.waiting)) if lane else (0, 0)

    def running_total(self) -> int:
        """Requests running model work now, over every model."""
        return sum(lane.running for lane in self._lanes.values())

    def work_seconds(self, key: str) -> float | None:
        """The moving average of the time (s) a slot of ``key`` was held; None before any."""
        return self._work_s.get(key)

    def record(self, key: str, seconds: float) -> None:
        """Count ``seconds`` of holding a slot of ``key`` into its moving average."""
        if not math.isfinite(seconds) or seconds < 0:
            return
        old = self._work_s.get(key)
        self._work_s[key] = seconds if old is None else (
            old + self.EWMA_WEIGHT * (seconds - old))

    def expected_wait(self, key: str) -> float:
        """The wait (s) of a request joining ``key``'s queue now: the requests ahead of it
        (the waiting ones and itself) per slot, times the lane's average work time (0 before
        any work was timed)."""
        lane = self._lanes.get(key)
        work = self._work_s.get(key)
        if lane is None or work is None:
            return 0.0
        return (len(lane.waiting) + 1) * work / self.concurrency

    def _refuse(self, key: str, why: str) -> ApiError:
        self.refused += 1
        return ApiError(
            503,
            "overloaded",
            f"model {key} is at its limit ({why}); try again in {self.retry_after_s} s",
            headers={"Retry-After": str(self.retry_after_s)},
        )

    async def acquire(self, key: str, deadline: float = math.inf) -> None:
        """Take a slot of ``key``'s lane, waiting in its queue until ``deadline`` and for
        ``max_wait_s`` at most.

        Raises :class:`ApiError` 503 ``overloaded`` at once when the queue is full or the
        expected wait is over ``max_wait_s``, and when the wait reaches ``max_wait_s``; 503
        ``timeout`` when ``deadline`` passes first.
        """
        lane = self._lanes.setdefault(key, _Lane())
        if lane.running < self.concurrency and not lane.waiting:
            lane.running += 1
            return
        if len(lane.waiting) >= self.queue:
            self._drop_if_idle(key, lane)
            raise self._refuse(key, f"{self.concurrency} running and {self.queue} waiting "
                                    "requests")
        expected = self.expected_wait(key)
        if expected > self.max_wait_s:
            self._drop_if_idle(key, lane)
            raise self._refuse(key, f"the wait for a slot would be about {expected:.2g} s, over "
                                    f"the bound of {self.max_wait_s:g} s")
        slot: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        lane.waiting.append(slot)
        now = time.monotonic()
        by_deadline = deadline - now <= self.max_wait_s
        remaining = min(deadline - now, self.max_wait_s)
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
            if not by_deadline:
                raise self._refuse(key, f"no slot within the wait bound of "
                                        f"{self.max_wait_s:g} s") from None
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
    start = time.monotonic()
    try:
        yield
    finally:
        admission.record(key, time.monotonic() - start)
        admission.release(key)


def stop_check(request: Request) -> Callable[[], bool] | None:
    """The ``should_stop`` hook of a request's model work: True once its deadline has passed
    (None when the request has no deadline)."""
    deadline = getattr(request.state, "deadline", None)
    if deadline is None or not math.isfinite(deadline):
        return None
    return lambda: time.monotonic() >= deadline
