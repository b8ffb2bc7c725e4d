"""Amortised starts of the scoop optimiser: ``u_opt`` solved once at anchor states, per target.

The scoop optimiser (:func:`bucketfill.models.control.optimise_scoop`) is a local Newton method;
where it starts decides how many of its sequential iterations a decision waits for. Started from
training samples' actions (the method's multi-start) it needs 4–11 evaluations per problem at the
default sizes; started from the optimum of the nearest state already solved for the same target,
2–8. A :class:`StartTable` holds that map ``(state, target) → u_opt``: the anchors are the fill
model's own training states (the non-action inputs of its training data, at most
``ControlSettings.amortised_anchors`` of them), the targets a grid of step
``ControlSettings.amortised_target_step``; each grid target's anchors are solved once, when a
problem at that target first asks (a few tenths of a second at the default sizes), multi-started
from the training samples as the method has it and then polished from the
``amortised_polish`` nearest anchors' solutions (the best kept), so one anchor's better local
optimum spreads to its neighbours. A problem then starts from the solutions of its nearest
anchors at the grid target nearest its own.

The table is a pure function of the fitted model, the action box and the settings (built lazily,
the same whatever the order of the requests that build it), so a decision stays a function of its
inputs. Tables are cached per model object (weakly) and dropped when the model's training data
change (a refit).
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError

Solve = Callable[[np.ndarray, float, "np.ndarray | None"], np.ndarray]
"""``solve(S, y_d, starts) -> U``: the optimal actions (b, 3) of the states ``S`` (b, n_x) for
target ``y_d``, from ``starts`` (b, m, 3) or, None, the method's training-sample starts."""


class StartTable:
    """``u_opt`` at ``anchors`` (n_a, n_x) for a grid of targets (see the module)."""

    def __init__(self, anchors: np.ndarray, target_step: float, polish: int) -> None:
        self.anchors = np.asarray(anchors, dtype=np.float64)
        scale = self.anchors.std(axis=0)
        scale[~(scale > 0)] = 1.0
        self.scale = scale
        self.target_step = float(target_step)
        self.polish = int(polish)
        self._solved: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()

    def grid_index(self, y_d: float) -> int:
        """The grid target nearest ``y_d``: index i of ``i · target_step`` (at least 1)."""
        return max(1, round(float(y_d) / self.target_step))

    @property
    def solved_targets(self) -> list[float]:
        """The grid targets solved so far."""
        return [i * self.target_step for i in sorted(self._solved)]

    def actions(self, index: int, solve: Solve) -> np.ndarray:
        """The anchors' optimal actions (n_a, 3) at grid target ``index · target_step``, solved
        by ``solve`` on first use (once: concurrent callers wait for the first). The table does
        not hold ``solve`` (it refers to the model, which holds the table)."""
        got = self._solved.get(index)
        if got is not None:
            return got
        with self._lock:
            got = self._solved.get(index)
            if got is None:
                got = self._build(index * self.target_step, solve)
                got.setflags(write=False)
                self._solved[index] = got
        return got

    def _build(self, y_d: float, solve: Solve) -> np.ndarray:
        U = solve(self.anchors, y_d, None)
        m = min(self.polish, self.anchors.shape[0] - 1)
        if m <= 0:
            return U
        z = self.anchors / self.scale
        d2 = ((z[:, None, :] - z[None, :, :]) ** 2).sum(-1)
        np.fill_diagonal(d2, -1.0)  # the anchor's own solution first
        near = np.argsort(d2, axis=1, kind="stable")[:, :m + 1]
        return solve(self.anchors, y_d, U[near])

    def starts(self, S: np.ndarray, y_d: float, m: int, solve: Solve) -> np.ndarray:
        """Starts (b, m, 3) of the states ``S`` (b, n_x) for target ``y_d``: the solutions of
        their ``m`` nearest anchors (normalised distance) at the nearest grid target."""
        U = self.actions(self.grid_index(y_d), solve)
        d2 = ((((S[:, None, :] - self.anchors[None, :, :]) / self.scale)) ** 2).sum(-1)
        return U[nearest(d2, m)]


def nearest(d2: np.ndarray, k: int) -> np.ndarray:
    """The indices (b, k) of each row's ``k`` smallest entries of ``d2`` (b, n), nearest first
    (``k`` clipped to [1, n])."""
    n = d2.shape[1]
    k = max(1, min(int(k), n))
    if k == n:
        return d2.argsort(axis=1, kind="stable")
    near = np.argpartition(d2, k - 1, axis=1)[:, :k]
    order = np.take_along_axis(d2, near, axis=1).argsort(axis=1, kind="stable")
    return np.take_along_axis(near, order, axis=1)


def anchor_states(train_X: Any, n_x: int, limit: int) -> np.ndarray:
    """The distinct non-action training inputs (n, n_x) of a fill model, at most ``limit`` of
    them (a seeded subset, the same for the same data)."""
    X = np.asarray(train_X, dtype=np.float64)[:, :n_x]
    S = np.unique(X, axis=0)
    if S.shape[0] > limit:
        pick = np.random.default_rng(0).choice(S.shape[0], size=limit, replace=False)
        S = S[np.sort(pick)]
    return S


_TABLES: weakref.WeakKeyDictionary[Any, tuple[Any, dict[Any, StartTable]]] = (
    weakref.WeakKeyDictionary())
_TABLES_LOCK = threading.Lock()


def start_table(model: Any, key: Any, make: Callable[[], StartTable]) -> StartTable:
    """The table of ``model`` under ``key`` (the box and settings it was solved for), made by
    ``make()`` the first time; a model whose ``train_X`` is no longer the array the tables were
    made from (a refit) starts afresh. ``InputError`` for a model that cannot be referenced
    weakly (the caller then starts from the training samples)."""
    data = getattr(model, "train_X", None)
    with _TABLES_LOCK:
        try:
            held = _TABLES.get(model)
        except TypeError as exc:
            raise InputError("this model cannot hold amortised starts", field="model") from exc
        if held is None or held[0] is not data:
            held = (data, {})
            try:
                _TABLES[model] = held
            except TypeError as exc:
                raise InputError("this model cannot hold amortised starts",
                                 field="model") from exc
        table = held[1].get(key)
        if table is None:
            table = held[1][key] = make()
    return table


def tables_of(model: Any) -> list[StartTable]:
    """The tables ``model`` holds now (for its current training data)."""
    with _TABLES_LOCK:
        try:
            held = _TABLES.get(model)
        except TypeError:
            return []
    if held is None or held[0] is not getattr(model, "train_X", None):
        return []
    return list(held[1].values())


def drop_tables(model: Any) -> None:
    """Forget ``model``'s tables (the next problem solves its target's table again)."""
    with _TABLES_LOCK:
        try:
            _TABLES.pop(model, None)
        except TypeError:
            pass
