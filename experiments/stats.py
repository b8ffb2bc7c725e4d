"""Per-target statistics of achieved fill factors, with bootstrap intervals.

Definitions (fills y_1..y_n and target y_d, all converted to **percent** of struck capacity):

- ``mean`` = (1/n) Σ y_i;
- ``std`` = sample standard deviation with n − 1 in the denominator (0 when n = 1);
- ``rmse`` = sqrt((1/n) Σ (y_i − y_d)²), so that rmse² = std²·(n − 1)/n + (mean − y_d)²;
- ``within_10`` = share (a fraction in [0, 1]) of episodes with |y_i − y_d| <= 10 points.

Intervals are bootstrap percentile intervals over episodes (resampled with replacement). For
two controllers run on the same worlds, :func:`paired_difference` resamples the episodes jointly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.experiments.settings import StatsSettings

STAT_NAMES: tuple[str, ...] = ("mean", "std", "rmse", "within_10")


def _fills(values: Any, name: str = "fills") -> np.ndarray:
    y = np.asarray(values, dtype=float).reshape(-1)
    if not np.all(np.isfinite(y)):
        raise InputError(f"{name} contain NaN or infinite values", field=name)
    return y


def _stats_rows(Y: np.ndarray, target_pct: float, tol_pct: float) -> dict[str, np.ndarray]:
    """The statistics of each row of Y (b, n) (percent)."""
    n = Y.shape[1]
    mean = Y.mean(axis=1)
    std = Y.std(axis=1, ddof=1) if n > 1 else np.zeros(Y.shape[0])
    err = Y - target_pct
    rmse = np.sqrt(np.mean(err**2, axis=1))
    within = np.mean(np.abs(err) <= tol_pct + 1e-9, axis=1)
    return {"mean": mean, "std": std, "rmse": rmse, "within_10": within}


def summarise(fills: Any, target: float, settings: StatsSettings | None = None,
              ) -> dict[str, Any]:
    """Statistics of fills (fractions) against ``target`` (fraction), in percent.

    Returns ``{"n", "mean", "std", "rmse", "within_10", "ci": {stat: [lo, hi]}}``; with no
    fills every statistic is NaN.
    """
    s = settings or StatsSettings()
    y = 100.0 * _fills(fills)
    t = 100.0 * float(target)
    tol = 100.0 * s.tolerance
    if y.size == 0:
        nan = math.nan
        return {"n": 0, **{k: nan for k in STAT_NAMES}, "ci": {k: [nan, nan] for k in STAT_NAMES}}
    point = {k: float(v[0]) for k, v in _stats_rows(y[None], t, tol).items()}
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, y.size, 0xB007]))
    idx = rng.integers(0, y.size, size=(s.resamples, y.size))
    boot = _stats_rows(y[idx], t, tol)
    a = 100.0 * (1.0 - s.level) / 2.0
    ci = {k: [float(np.percentile(v, a)), float(np.percentile(v, 100.0 - a))]
          for k, v in boot.items()}
    return {"n": int(y.size), **point, "ci": ci}


def paired_difference(fills_a: Any, fills_b: Any, target: float,
                      settings: StatsSettings | None = None) -> dict[str, Any]:
    """RMSE(a) − RMSE(b) (percent points) on paired episodes (same worlds, same order), with
    a bootstrap percentile interval and the bootstrap share of resamples where a is better."""
    a = 100.0 * _fills(fills_a, "fills_a")
    b = 100.0 * _fills(fills_b, "fills_b")
    if a.size != b.size or a.size == 0:
        raise InputError(f"paired fills must have the same non-zero length, got {a.size} and "
                         f"{b.size}", field="fills_b")
    t = 100.0 * float(target)
    return paired_rmse_difference((a - t) ** 2, (b - t) ** 2, settings)


def paired_rmse_difference(sq_a: Any, sq_b: Any,
                           settings: StatsSettings | None = None) -> dict[str, Any]:
    """sqrt(mean(sq_a)) − sqrt(mean(sq_b)) for paired per-episode squared errors (points²; e.g.
    expected squared errors over replays), with the bootstrap interval and P(a better) of
    :func:`paired_difference`."""
    s = settings or StatsSettings()
    a = _fills(sq_a, "sq_a")
    b = _fills(sq_b, "sq_b")
    if a.size != b.size or a.size == 0 or (a < 0).any() or (b < 0).any():
        raise InputError(f"paired squared errors must be >= 0 with the same non-zero length, "
                         f"got {a.size} and {b.size}", field="sq_b")

    def rmse(sq: np.ndarray) -> np.ndarray:
        return np.sqrt(np.mean(sq, axis=-1))

    diff = float(rmse(a) - rmse(b))
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, a.size, 0xD1FF]))
    idx = rng.integers(0, a.size, size=(s.resamples, a.size))
    boot = rmse(a[idx]) - rmse(b[idx])
    q = 100.0 * (1.0 - s.level) / 2.0
    return {"n": int(a.size), "rmse_diff": diff,
            "ci": [float(np.percentile(boot, q)), float(np.percentile(boot, 100.0 - q))],
            "p_better": float(np.mean(boot < 0))}


def mean_interval(values: Any, level: float = 0.95) -> list[float]:
    """The Student-t interval of the mean of ``values`` (n >= 2) at ``level``."""
    from scipy import stats

    x = _fills(values, "values")
    if x.size < 2:
        raise InputError("an interval of the mean needs at least 2 values", field="values")
    half = float(stats.t.ppf(0.5 + level / 2, x.size - 1)) * float(x.std(ddof=1)) \
        / math.sqrt(x.size)
    return [float(x.mean()) - half, float(x.mean()) + half]


def sd_interval(values: Any, level: float = 0.95) -> list[float]:
    """The chi-square interval of the standard deviation of ``values`` (n >= 2) at ``level``
    (exact for normal values)."""
    from scipy import stats

    x = _fills(values, "values")
    if x.size < 2:
        raise InputError("an interval of the sd needs at least 2 values", field="values")
    dof = x.size - 1
    ss = float(((x - x.mean()) ** 2).sum())
    return [math.sqrt(ss / float(stats.chi2.ppf(0.5 + level / 2, dof))),
            math.sqrt(ss / float(stats.chi2.ppf(0.5 - level / 2, dof)))]


def proportion_interval(k: int, n: int, level: float = 0.95) -> list[float]:
    """The Wilson score interval of a binomial share ``k / n`` at ``level`` (scipy's
    ``binomtest``; it keeps its coverage near the level for shares near 0 or 1, where the
    normal approximation does not)."""
    from scipy import stats

    if isinstance(k, bool) or isinstance(n, bool) or not 0 <= int(k) <= int(n) or int(n) < 1:
        raise InputError(f"a share needs 0 <= k <= n and n >= 1, got k={k!r}, n={n!r}",
                         field="n")
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="wilson")
    return [float(ci.low), float(ci.high)]
