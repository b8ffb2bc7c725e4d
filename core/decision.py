"""One decision record for every controller (the GP controllers in process or over HTTP, the
heuristic): what the dig loop logs for each ``decide`` and ``scoop``.

:func:`decision_log` builds the JSON record with a fixed set of keys, ``None`` where a
controller has no value:

- ``controller``: its name; ``decision``: ``"scoop"`` or ``"drag"``;
- ``action``: the best scoop now [u1, u2, u3] (m) (the one run when ``decision == "scoop"``);
- ``predicted_fill``, ``predicted_var``: the controller's predicted mean and variance of that
  scoop's fill factor (fraction, fraction²; the heuristic is deterministic: variance ``None``);
- ``scoop_cost``: C_s of that scoop (fraction²); ``status``, ``iterations``: of its optimiser;
- ``drag_options``: [{``length`` (m), ``cost``, ``stderr``, ``ess``}] per drag option compared
  (empty for a scoop asked with no stroke left);
- ``model_version``: the model that answered (``None`` for the heuristic).

Extra keys a controller knows (latency, soil state, interval, endpoint) are added beside them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

Status = Literal["converged", "max_iter", "failed"]
"""How a scoop optimiser ended."""


@dataclass(frozen=True)
class ScoopResult:
    """The best scoop for one state, from any controller's optimiser (the GP controllers'
    projected Newton, the heuristic's candidate grid)."""

    action: np.ndarray
    """u, shape (3,), metres."""
    mean: float
    """Predicted mean fill factor E[y*] (fraction)."""
    var: float
    """Predicted variance V[y*] (0 for the deterministic heuristic)."""
    cost: float
    """The expected squared error to the target, C_s."""
    status: Status
    iterations: int


KEYS = ("controller", "decision", "action", "predicted_fill", "predicted_var", "scoop_cost",
        "status", "iterations", "drag_options", "model_version")
OPTION_KEYS = ("length", "cost", "stderr", "ess")


def _num(value: Any) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    v = float(value)
    return v if math.isfinite(v) else None


def drag_option(length: float, cost: float | None, stderr: float | None = None,
                ess: float | None = None) -> dict[str, float | None]:
    """One drag option of a record (non-finite numbers become ``None``)."""
    return {"length": float(length), "cost": _num(cost), "stderr": _num(stderr),
            "ess": _num(ess)}


def decision_log(*, controller: str, decision: str, action: Any,
                 predicted_fill: float | None, predicted_var: float | None,
                 scoop_cost: float | None, status: str | None = None,
                 iterations: int | None = None,
                 drag_options: Iterable[dict[str, float | None]] = (),
                 model_version: str | None = None, **extra: Any) -> dict[str, Any]:
    """The decision record (see the module docstring), JSON-ready."""
    if decision not in ("scoop", "drag"):
        raise ValueError(f"decision must be 'scoop' or 'drag', got {decision!r}")
    options = [dict(o) for o in drag_options]
    for o in options:
        if set(o) != set(OPTION_KEYS):
            raise ValueError(f"a drag option has the keys {OPTION_KEYS}, got {sorted(o)}")
    record = {
        "controller": controller, "decision": decision,
        "action": np.asarray(action, dtype=float).reshape(-1).tolist(),
        "predicted_fill": _num(predicted_fill), "predicted_var": _num(predicted_var),
        "scoop_cost": _num(scoop_cost), "status": status,
        "iterations": None if iterations is None else int(iterations),
        "drag_options": options, "model_version": model_version,
    }
    record.update(extra)
    return record
