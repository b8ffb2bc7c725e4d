"""Admission control: bounded model work per model, refused at once beyond the bound.

Each model has two lanes, each with bounds of its own (per worker process): the heavy lane of
its optimisations (``/v1/optimise-scoop``, ``/v1/decide-transition``: ``model_concurrency``
running, ``model_queue`` waiting) and the light lane of its predictions (``/v1/predict``, a few
ms of model work: ``light_concurrency`` running, ``light_queue`` waiting), so a predict never
waits behind, nor is refused because of, heavy work. A request beyond both bounds of its lane
is refused at once with 503 ``overloaded`` and ``Retry-After``; it is never queued until its
timeout. The wait in the queue is bounded too (``model_queue_wait_s``, both lanes): a request
is refused at once when its lane's recent work time says its wait would be longer (the moving
average of the time a slot of the lane was held, times the requests ahead of it per slot), and
a waiting request still without a slot at the bound leaves with 503 ``overloaded`` and
``Retry-After``, or at its deadline, if that comes first, with 503 ``timeout``. So under
overload every request is answered within the wait bound plus its own work time. The lanes live
in the event loop (the admitting dependencies are ``async``); a slot is held until the model
work (which runs in a worker thread) has returned, so the bound counts work that actually runs.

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
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

from fastapi import Request

from bucketfill.models.control import stop_at
from bucketfill.service.errors import ApiError

HEAVY = "heavy"
"""The lane of a model's optimisations (optimise-scoop, decide-transition)."""
LIGHT = "light"
"""The lane of a model's predictions (predict)."""


@dataclass(frozen=True)
class LaneBounds:
    """The bounds of one kind of lane: ``concurrency`` running, ``queue`` waiting, each for
    ``max_wait_s`` at most."""

    concurrency: int
    queue: int
    max_wait_s: float = math.inf


@dataclass
class _Lane:
    running: int = 0
    waiting: deque[asyncio.Future[None]] = field(default_factory=deque)


class Admission:
    """Per-model lanes of two kinds, :data:`HEAVY` and :data:`LIGHT`, each with its own slots:
    ``concurrency`` running, ``queue`` waiting (each for ``max_wait_s`` at most), the rest
    refused. The positional bounds are the heavy lane's; ``light`` gives the light lane's
    (the heavy lane's bounds when None). The methods take the lane's ``kind``, heavy unless
    given."""

    EWMA_WEIGHT = 0.2
    """Weight of the newest work time in a lane's moving average."""

    def __init__(self, concurrency: int, queue: int, retry_after_s: int,
                 max_wait_s: float = math.inf, light: LaneBounds | None = None) -> None:
        heavy = LaneBounds(concurrency, queue, max_wait_s)
        self.bounds: dict[str, LaneBounds] = {HEAVY: heavy,
                                              LIGHT: light if light is not None else heavy}
        """The bounds of each kind of lane."""
        self.retry_after_s = retry_after_s
        self._lanes: dict[tuple[str, str], _Lane] = {}
        self._work_s: dict[tuple[str, str], float] = {}
        self.refused = 0
        """Requests refused with 503 overloaded so far (both kinds of lane)."""

    def _bounds(self, kind: str) -> LaneBounds:
        try:
            return self.bounds[kind]
        except KeyError:
            raise ValueError(f"unknown lane kind {kind!r}; one of {', '.join(self.bounds)}"
                             ) from None

    def load(self, key: str, kind: str = HEAVY) -> tuple[int, int]:
        """(running, waiting) of the model ``key``'s lane of ``kind`` now."""
        self._bounds(kind)
        lane = self._lanes.get((kind, key))
        return (lane.running, len(lane.waiting)) if lane else (0, 0)

    def running_total(self) -> int:
        """Requests running model work now, over every model and both kinds of lane (a
        predict running beside a decision means the decision does not run alone)."""
        return sum(lane.running for lane in self._lanes.values())

    def work_seconds(self, key: str, kind: str = HEAVY) -> float | None:
        """The moving average of the time (s) a slot of ``key``'s lane of ``kind`` was held;
        None before any."""
        self._bounds(kind)
        return self._work_s.get((kind, key))

    def record(self, key: str, seconds: float, kind: str = HEAVY) -> None:
        """Count ``seconds`` of holding a slot of ``key``'s lane of ``kind`` into its moving
        average."""
        self._bounds(kind)
        if not math.isfinite(seconds) or seconds < 0:
            return
        old = self._work_s.get((kind, key))
        self._work_s[(kind, key)] = seconds if old is None else (
            old + self.EWMA_WEIGHT * (seconds - old))

    def expected_wait(self, key: str, kind: str = HEAVY) -> float:
        """The wait (s) of a request joining the queue of ``key``'s lane of ``kind`` now: the
        requests ahead of it (the waiting ones and itself) per slot, times the lane's average
        work time (0 before any work was timed)."""
        bounds = self._bounds(kind)
        lane = self._lanes.get((kind, key))
        work = self._work_s.get((kind, key))
        if lane is None or work is None:
            return 0.0
        return (len(lane.waiting) + 1) * work / bounds.concurrency

    def _refuse(self, key: str, kind: str, why: str) -> ApiError:
        self.refused += 1
        limit = "its limit" if kind == HEAVY else f"its limit of {kind} requests"
        return ApiError(
            503,
            "overloaded",
            f"model {key} is at {limit} ({why}); try again in {self.retry_after_s} s",
            headers={"Retry-After": str(self.retry_after_s)},
        )

    async def acquire(self, key: str, deadline: float = math.inf, kind: str = HEAVY) -> None:
        """Take a slot of ``key``'s lane of ``kind``, waiting in its queue until ``deadline``
        and for the lane's ``max_wait_s`` at most.

        Raises :class:`ApiError` 503 ``overloaded`` at once when the queue is full or the
        expected wait is over ``max_wait_s``, and when the wait reaches ``max_wait_s``; 503
        ``timeout`` when ``deadline`` passes first.
        """
        bounds = self._bounds(kind)
        lane = self._lanes.setdefault((kind, key), _Lane())
        if lane.running < bounds.concurrency and not lane.waiting:
            lane.running += 1
            return
        if len(lane.waiting) >= bounds.queue:
            self._drop_if_idle(kind, key, lane)
            raise self._refuse(key, kind, f"{bounds.concurrency} running and {bounds.queue} "
                                          "waiting requests")
        expected = self.expected_wait(key, kind)
        if expected > bounds.max_wait_s:
            self._drop_if_idle(kind, key, lane)
            raise self._refuse(key, kind, f"the wait for a slot would be about {expected:.2g} "
                                          f"s, over the bound of {bounds.max_wait_s:g} s")
        slot: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        lane.waiting.append(slot)
        now = time.monotonic()
        by_deadline = deadline - now <= bounds.max_wait_s
        remaining = min(deadline - now, bounds.max_wait_s)
        try:
            await asyncio.wait_for(asyncio.shield(slot), timeout=max(remaining, 0.0))
        except (TimeoutError, asyncio.CancelledError) as exc:
            if slot.done() and not slot.cancelled():  # handed over as the wait ended
                self.release(key, kind)
            else:
                slot.cancel()
                if slot in lane.waiting:
                    lane.waiting.remove(slot)
                self._drop_if_idle(kind, key, lane)
            if isinstance(exc, asyncio.CancelledError):
                raise
            if not by_deadline:
                raise self._refuse(key, kind, f"no slot within the wait bound of "
                                              f"{bounds.max_wait_s:g} s") from None
            raise ApiError(
                503,
                "timeout",
                f"the request waited for model {key} past its deadline; try again later",
            ) from None

    def release(self, key: str, kind: str = HEAVY) -> None:
        """Give back a slot of ``key``'s lane of ``kind``: to the first request waiting, else
        free it."""
        lane = self._lanes.get((kind, key))
        if lane is None:  # pragma: no cover - every release follows an acquire
            return
        while lane.waiting:
            slot = lane.waiting.popleft()
            if not slot.done():
                slot.set_result(None)  # the slot passes on; running stays the same
                return
        lane.running -= 1
        self._drop_if_idle(kind, key, lane)

    def _drop_if_idle(self, kind: str, key: str, lane: _Lane) -> None:
        if lane.running <= 0 and not lane.waiting:
            self._lanes.pop((kind, key), None)


def _model_key(request: Request, name: object) -> str:
    """The lane of a request: the model it names, or the default model's name."""
    registry = request.app.state.registry
    if isinstance(name, str):
        return name
    active = registry.active_models()
    return active[0].name if active else ""


@asynccontextmanager
async def _hold(request: Request, kind: str) -> AsyncIterator[None]:
    """Hold a slot of the lane of ``kind`` of the model the request names while it runs."""
    try:
        body = await request.json()
    except ValueError:  # FastAPI answers an unparseable body itself
        body = None
    name = body.get("model") if isinstance(body, dict) else None
    key = _model_key(request, name)
    admission: Admission = request.app.state.admission
    await admission.acquire(key, getattr(request.state, "deadline", math.inf), kind)
    start = time.monotonic()
    try:
        yield
    finally:
        admission.record(key, time.monotonic() - start, kind)
        admission.release(key, kind)


async def admit(request: Request) -> AsyncIterator[None]:
    """FastAPI dependency of the heavy model endpoints (optimise-scoop, decide-transition):
    hold a slot of the model's heavy lane while the endpoint runs (see :class:`Admission`)."""
    async with _hold(request, HEAVY):
        yield


async def admit_light(request: Request) -> AsyncIterator[None]:
    """FastAPI dependency of the light model endpoint (predict): hold a slot of the model's
    light lane while the endpoint runs, beside its heavy lane (see :class:`Admission`)."""
    async with _hold(request, LIGHT):
        yield


def stop_check(request: Request) -> Callable[[], bool] | None:
    """The ``should_stop`` hook of a request's model work: True once its deadline has passed
    (None when the request has no deadline)."""
    return stop_at(getattr(request.state, "deadline", None))
