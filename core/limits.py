"""Limits and checks several parts share, each defined once (numpy only: the edge uses them).

- :data:`MAX_TARGET_FILL`: the largest target fill factor anyone may ask for (fraction of the
  struck capacity; a heaped bucket holds at most about 1.23 in the simulator, the margin leaves
  room for other buckets and soils).
- :func:`check_target`, :func:`check_targets`, :func:`check_bounds` (an action box),
  :func:`drag_options` (the drag lengths a remaining stroke allows, METHOD [2.1]).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError

MAX_TARGET_FILL = 1.5
"""Targets are fill factors in (0, MAX_TARGET_FILL]."""


def check_target(y_d: Any, field: str = "target_fill") -> float:
    """A target fill factor (fraction) in (0, :data:`MAX_TARGET_FILL`]; raises
    :class:`InputError` naming ``field`` otherwise."""
    if isinstance(y_d, bool):
        raise InputError(f"target fill must be a number, got {y_d!r}", field=field)
    try:
        y = float(y_d)
    except (TypeError, ValueError) as exc:
        raise InputError(f"target fill must be a number, got {y_d!r}", field=field) from exc
    if not math.isfinite(y) or not 0.0 < y <= MAX_TARGET_FILL:
        raise InputError(f"target fill must be in (0, {MAX_TARGET_FILL:g}], got {y_d}",
                         field=field)
    return y


def check_targets(values: Any, field: str = "targets") -> tuple[float, ...]:
    """A non-empty sequence of target fill factors, each in (0, :data:`MAX_TARGET_FILL`]."""
    try:
        targets = tuple(values)
    except TypeError:
        raise InputError(f"targets must be a sequence of fill fractions, got {values!r}",
                         field=field) from None
    if not targets:
        raise InputError("targets must not be empty", field=field)
    try:
        return tuple(check_target(t, field) for t in targets)
    except InputError:
        raise InputError(f"targets must be fill fractions in (0, {MAX_TARGET_FILL:g}], got "
                         f"{values}", field=field) from None


def check_bounds(bounds: Any, n: int = 3) -> np.ndarray:
    """An action box (n, 2) (m), finite, min <= max per row; raises :class:`InputError`."""
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (n, 2):
        raise InputError(f"bounds must have shape ({n}, 2), got {b.shape}", field="bounds")
    if not np.all(np.isfinite(b)):
        raise InputError("bounds must be finite", field="bounds")
    if np.any(b[:, 0] > b[:, 1]):
        raise InputError("bounds need min <= max in every row", field="bounds")
    return b


def drag_options(remaining_stroke: float, drag_step: float) -> np.ndarray:
    """The drag lengths ``{d, 2d, …, n d}`` with ``n d <= L`` [2.1] (metres), shape (n,)."""
    L = float(remaining_stroke)
    d = float(drag_step)
    if not math.isfinite(L) or L < 0:
        raise InputError(f"remaining stroke must be finite and >= 0, got {remaining_stroke}",
                         field="remaining_stroke")
    if not math.isfinite(d) or d <= 0:
        raise InputError(f"drag step must be > 0, got {drag_step}", field="drag_step")
    n = math.floor(L / d + 1e-9)
    return d * np.arange(1, n + 1, dtype=np.float64)
