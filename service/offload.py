"""Decide-transition in child processes (``decision_processes``), beside the worker's threads.

A decision is a few hundred small numpy and torch operations per Newton iteration, and each
holds the interpreter lock between them: two decisions on two threads of one worker contend for
it and together run about 1.3 times as fast as one (bench_service on 2 cores, concurrency 8:
34-37 decisions/s against 28 for one at a time). Several uvicorn workers do not share that lock,
but each keeps the connections it accepted, and keep-alive clients that connect at once land on
one worker (concurrency 4 on two workers ran at one worker's rate). Here the worker keeps its
one queue and admission (:mod:`bucketfill.service.admission`) and hands a decision that would
run beside other model work to a child process of its own, which answers with the same
:class:`~bucketfill.models.control.TransitionDecision` the bundle in the worker would give: each
child loads the bundle set from the path the registry loaded it from (the same files and
controller settings, so the same decision) and keeps the last few it used; a decision that runs
alone stays in the worker's thread (no hand-over on the dig loop's one-at-a-time path).

The deadline travels with the work: the child stops its loops at it (``time.monotonic`` is one
clock for every process of the machine) and the worker answers the ``timeout`` as for its own
threads; a child still at it ``OVERRUN_S`` past the deadline is taken to be stuck and stopped
with its pool, which is replaced. A child that dies (killed, out of memory) breaks the pool: it
is replaced and the decision runs in the worker's thread instead, so the request is still
answered.
"""

from __future__ import annotations

import functools
import logging
import math
import multiprocessing
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from bucketfill.core.errors import WorkCancelled
from bucketfill.models.control import ControlSettings, TransitionDecision, stop_at

T = TypeVar("T")

logger = logging.getLogger("bucketfill.service")

WATCH_S = 1.0
"""How often a child checks that its worker process is still there (s)."""

OVERRUN_S = 5.0
"""A child still working this long after its request's deadline is taken to be stuck."""

CHILD_BUNDLES = 4
"""Bundle sets a child keeps loaded (the most recently used; a reload's new version replaces
the oldest)."""

# ------------------------------------------------------------------------------------------
# in the child process

_control: ControlSettings | None = None
_targets: tuple[float, ...] = ()
_bundles: OrderedDict[str, Any] = OrderedDict()


def _child_init(torch_threads: int, control: ControlSettings, targets: Sequence[float],
                worker: int) -> None:
    import torch

    global _control, _targets
    torch.set_num_threads(torch_threads)
    _control, _targets = control, tuple(targets)
    threading.Thread(target=_watch, args=(worker,), name="bucketfill-watch", daemon=True).start()


def _watch(worker: int) -> None:
    """Exit once the worker process that owns this child is gone (killed: its pool can no
    longer stop the child; the child's parent is the fork server, not the worker)."""
    while True:
        time.sleep(WATCH_S)
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            os._exit(0)
        except PermissionError:  # pragma: no cover - a pid reused by another user's process
            os._exit(0)


def _bundle(path: str) -> Any:
    from bucketfill.models.bundleset import load_prepared

    bundle = _bundles.pop(path, None)
    if bundle is None:  # as the worker's registry loads it
        bundle = load_prepared(path, _control, _targets)
    _bundles[path] = bundle
    while len(_bundles) > CHILD_BUNDLES:
        _bundles.popitem(last=False)
    return bundle


def _child_load(path: str) -> int:
    """Load ``path`` ahead of its first decision (warm-up); the child's pid."""
    _bundle(path)
    return os.getpid()


def _child_decide(path: str, kwargs: dict[str, Any], deadline: float) -> TransitionDecision:
    return _bundle(path).decide_transition(  # type: ignore[no-any-return]
        should_stop=stop_at(deadline), **kwargs)


# ------------------------------------------------------------------------------------------
# in the worker


class DecisionProcesses:
    """``processes`` child processes that take decisions from the worker's threads."""

    def __init__(self, processes: int, torch_threads: int, control: ControlSettings,
                 targets: Sequence[float] = ()) -> None:
        if processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes}")
        self.processes = processes
        self._args = (torch_threads, control, tuple(targets), os.getpid())
        self._lock = threading.Lock()
        self._busy = 0
        self._loaded: dict[str, int] = {}  # bundle path: children that have loaded it
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        # forkserver: children forked from a clean server process that imported the model code
        # once (shared pages), never from this multi-threaded worker
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["bucketfill.models.bundleset"])
        return ProcessPoolExecutor(self.processes, mp_context=ctx, initializer=_child_init,
                                   initargs=self._args)

    def ready(self, path: Path) -> bool:
        """Whether every child has loaded the bundle set at ``path`` (:meth:`warm`): until then
        a decision with it stays in the worker (a child loading it would take seconds)."""
        with self._lock:
            return self._loaded.get(str(path), 0) >= self.processes

    @contextmanager
    def child(self) -> Iterator[bool]:
        """Take a free child for one decision: yields whether one was free (else the caller
        decides in its own thread)."""
        with self._lock:
            taken = self._busy < self.processes
            self._busy += taken
        try:
            yield taken
        finally:
            if taken:
                with self._lock:
                    self._busy -= 1

    def decide(self, path: Path, kwargs: dict[str, Any], deadline: float = math.inf
               ) -> TransitionDecision | None:
        """The decision of the bundle set at ``path`` (``ControllerBundle.decide_transition``'s
        arguments ``kwargs``) in a child, stopped at ``deadline`` (``time.monotonic``); None when
        the pool broke (a child died): it is replaced, and the caller decides itself."""
        return self.run(_child_decide, str(path), kwargs, deadline, deadline=deadline)

    def run(self, fn: Callable[..., T], *args: Any, deadline: float = math.inf) -> T | None:
        """``fn(*args)`` in a child (``fn`` importable by name there). A child still at it
        ``OVERRUN_S`` after ``deadline`` (its loops stop at the deadline; one that does not is
        stuck) is stopped with its pool, which is replaced, and ``WorkCancelled`` raised; None
        when the pool broke (a child died): it is replaced too."""
        pool = self._pool
        try:
            future = pool.submit(fn, *args)
        except BrokenProcessPool:  # broken since the last call (a subclass of RuntimeError)
            logger.warning("a decision process died; starting a new pool")
            self._replace(pool)
            return None
        except RuntimeError:  # the pool was shut down (the app is stopping): decide here
            return None
        try:
            wait = None if not math.isfinite(deadline) else \
                max(deadline - time.monotonic(), 0.0) + OVERRUN_S
            return future.result(timeout=wait)
        except BrokenProcessPool:
            logger.warning("a decision process died; starting a new pool")
            self._replace(pool)
            return None
        except FutureTimeout:
            logger.warning("a decision process ran %.0f s past its deadline; starting a new pool",
                           OVERRUN_S)
            self._replace(pool)
            raise WorkCancelled("the decision's work ran past its deadline") from None

    def _replace(self, pool: ProcessPoolExecutor) -> None:
        """Replace a broken or stuck ``pool`` (once, whoever notices first) and warm the new
        one with what the old had loaded."""
        with self._lock:
            if self._pool is pool:
                self._pool = self._new_pool()
                warm, self._loaded = list(self._loaded), {}
            else:
                warm = []
        _stop(pool)
        self.warm([Path(p) for p in warm])

    def warm(self, paths: Sequence[Path]) -> None:
        """Ask every child to load ``paths`` now; :meth:`ready` once each has. The pool gives
        each of the ``processes`` tasks per path to a free child; a child still loading takes
        no other, so they spread over the children (one that gets two loads it once)."""
        pool = self._pool
        for path in paths:
            key = str(path)
            with self._lock:
                if self._loaded.get(key, 0) >= self.processes:
                    continue
                self._loaded.setdefault(key, 0)
            for _ in range(self.processes):
                try:
                    future = pool.submit(_child_load, key)
                except RuntimeError as exc:  # broken (replaced, warmed anew) or shut down
                    logger.warning("decision processes not warmed with %s: %s", key, exc)
                    return
                future.add_done_callback(functools.partial(self._on_loaded, key=key, pool=pool))

    def _on_loaded(self, future: Future[int], *, key: str, pool: ProcessPoolExecutor) -> None:
        if future.cancelled() or future.exception() is not None:
            if not future.cancelled():
                logger.warning("a decision process could not load %s: %s", key,
                               future.exception())
            return
        with self._lock:
            if pool is self._pool and key in self._loaded:
                self._loaded[key] += 1
                ready = self._loaded[key] == self.processes
            else:
                ready = False
        if ready:
            logger.info("decision processes: %d loaded %s; decisions beside other work go to "
                        "them", self.processes, Path(key).name)

    def pids(self) -> list[int]:
        """The children's process ids (started so far)."""
        return sorted(getattr(self._pool, "_processes", {}) or {})

    def close(self) -> None:
        """Stop the children (a decision still running in one is cut off)."""
        _stop(self._pool)


def _stop(pool: ProcessPoolExecutor) -> None:
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(timeout=5)
    pool.shutdown(wait=True)  # the pool's manager thread then releases its queues
