"""Benchmark: optimise-scoop and decide-transition against a straightforward reference.

Fill model n = 250 (d = 5), two soil models n = 1000 (d = 3), decide-transition with k = 64
samples and 8 drag options (512 sampled soil states + the current one). The reference solves the
same problems with scipy's L-BFGS-B one start at a time in a Python loop (the obvious
implementation), from the training-sample starts; for decide-transition it is timed on a random
subset of the 513 states and scaled to all of them. Torch runs on one thread (set ``--threads``)
so that numbers from a shared machine are not dominated by thread contention.

Goals on 2 cores: optimise-scoop median <= 10 ms, decide-transition median <= 50 ms, >= 50x
faster than the reference.

The full-stroke decision (remaining stroke 0.36 m, 12 drag options, default samples) is timed
for both samplers in the same run, interleaved: the method's importance sampling (k = 64 per
option) and the Gauss–Hermite quadrature (``ControlSettings(sampler="quadrature")``, 5 × 5
nodes per option); the ratio and the largest cost difference per option (in units of the
importance sampler's standard error) are printed.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import scipy.optimize
import torch

from bucketfill.models import VHGPR
from bucketfill.models.control import (
    ControlSettings,
    _starts,
    decide_transition,
    optimise_scoop,
    scoop_cost,
    soil_predictive,
)
from bucketfill.sim import WorldParams

BOUNDS = WorldParams().scoop_box_array
DRAG_STEP = WorldParams().drag_step
REFERENCE_SUBSET = 48  # reference decide-transition: timed on this many states, scaled up


def _models(seed: int = 0) -> tuple[VHGPR, list[VHGPR]]:
    rng = np.random.default_rng(seed)
    n = 250
    S = np.column_stack([rng.uniform(0, 1.6, n), rng.normal(0, 0.3, n)])
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    y = S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0]
    y = y + (0.02 + 0.04 * S[:, 0]) * rng.normal(size=n)
    fill = VHGPR(seed=0).fit(np.hstack([S, U]), y)
    m = 1000
    S0 = np.column_stack([rng.uniform(0, 1.2, m), rng.normal(0, 0.3, m)])
    v = DRAG_STEP * rng.integers(1, 9, m)
    Xi = np.column_stack([S0, v])
    soil = [
        VHGPR(seed=1).fit(Xi, S0[:, 0] + 5 * v + (0.02 + 0.1 * v) * rng.normal(size=m)),
        VHGPR(seed=2).fit(Xi, S0[:, 1] + 0.03 * rng.normal(size=m)),
    ]
    return fill, soil


def _reference_optimise(
    fill: VHGPR, S: np.ndarray, y_d: float, settings: ControlSettings
) -> list[float]:
    """scipy L-BFGS-B per soil state and start, in a Python loop."""
    starts = _starts(fill, S, y_d, BOUNDS, settings)
    best = []
    for i, s in enumerate(S):
        s_t = torch.as_tensor(s[None])

        def fun(u: np.ndarray, s_t: torch.Tensor = s_t) -> tuple[float, np.ndarray]:
            ut = torch.as_tensor(u[None]).requires_grad_(True)
            c = scoop_cost(fill, s_t, ut, y_d)[0].sum()
            (g,) = torch.autograd.grad(c, ut)
            return float(c.detach()), g[0].numpy().astype(np.float64)

        costs = [
            scipy.optimize.minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=BOUNDS).fun
            for u0 in starts[i]
        ]
        best.append(min(costs))
    return best


def _reference_decide(
    fill: VHGPR, soil: list[VHGPR], s: np.ndarray, y_d: float, k: int, settings: ControlSettings
) -> float:
    lengths = DRAG_STEP * np.arange(1, 9)
    Xi = torch.as_tensor(np.column_stack([np.repeat(s[None], 8, 0), lengths]))
    with torch.no_grad():
        mean, var = soil_predictive(soil, Xi)
    rng = np.random.default_rng(0)
    draws = (
        mean.numpy()[:, None, :]
        + 1.5 * np.sqrt(var.numpy())[:, None, :] * rng.normal(size=(1, k, 2))
    ).reshape(-1, 2)
    states = np.vstack([s[None], draws])
    subset = states[np.random.default_rng(1).choice(len(states), REFERENCE_SUBSET, replace=False)]
    t = time.perf_counter()
    _reference_optimise(fill, subset, y_d, settings)
    return (time.perf_counter() - t) * len(states) / REFERENCE_SUBSET


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main(threads: int = 1) -> None:
    torch.set_num_threads(threads)
    print("bench_control: fitting fill (n=250, d=5) and 2 soil models (n=1000, d=3) ...")
    fill, soil = _models()
    settings = ControlSettings()
    s = np.array([0.6, 0.05])
    y_d = 0.65
    optimise_scoop(fill, s[None], y_d, BOUNDS)  # warm-up
    t_opt = _median_time(lambda: optimise_scoop(fill, s[None], y_d, BOUNDS), 30)
    t_ref_opt = _median_time(lambda: _reference_optimise(fill, s[None], y_d, settings), 5)
    decide_transition(fill, soil, s, y_d, 0.2, DRAG_STEP, BOUNDS, k=64)
    t_dec = _median_time(
        lambda: decide_transition(fill, soil, s, y_d, 0.2, DRAG_STEP, BOUNDS, k=64), 15
    )
    t_ref_dec = _reference_decide(fill, soil, s, y_d, 64, settings)
    full_stroke(fill, soil, s, y_d)
    rows = [
        ("optimise-scoop (1 state)", t_opt, t_ref_opt, 0.010),
        ("decide-transition (k=64, 8 options)", t_dec, t_ref_dec, 0.050),
    ]
    print(
        f"{'case':<38} {'median ms':>10} {'reference ms':>13} {'speed-up':>9} {'goal ms':>8}  met"
    )
    for name, t, ref, goal in rows:
        ok = t <= goal and ref / t >= 50
        print(
            f"{name:<38} {1e3 * t:>10.2f} {1e3 * ref:>13.1f} {ref / t:>8.1f}x {1e3 * goal:>8.0f}  "
            f"{'yes' if ok else 'NO'}"
        )


FULL_STROKE = 0.36


def full_stroke(fill: VHGPR, soil: list[VHGPR], s: np.ndarray, y_d: float,
                repeats: int = 9) -> None:
    """The full-stroke decision, importance sampling against quadrature, interleaved."""
    paths = {"importance": ControlSettings(sampler="importance"),
             "quadrature": ControlSettings(sampler="quadrature")}
    times: dict[str, list[float]] = {name: [] for name in paths}
    last = {}
    for name, st in paths.items():  # warm-up
        last[name] = decide_transition(fill, soil, s, y_d, FULL_STROKE, DRAG_STEP, BOUNDS,
                                       settings=st)
    for _ in range(repeats):
        for name, st in paths.items():
            t = time.perf_counter()
            decide_transition(fill, soil, s, y_d, FULL_STROKE, DRAG_STEP, BOUNDS, settings=st)
            times[name].append(time.perf_counter() - t)
    imp, quad = last["importance"], last["quadrature"]
    z = max(abs(q.cost - i.cost) / i.stderr
            for i, q in zip(imp.drag_options, quad.drag_options, strict=True))
    t_imp, t_quad = statistics.median(times["importance"]), statistics.median(times["quadrature"])
    print(f"full-stroke decide-transition ({FULL_STROKE} m, {len(imp.drag_options)} options), "
          f"same run:")
    print(f"  importance (k={imp.drag_options[0].n_samples}) median {1e3 * t_imp:.1f} ms, "
          f"quadrature ({quad.drag_options[0].n_samples} nodes) median {1e3 * t_quad:.1f} ms, "
          f"ratio {t_imp / t_quad:.2f}x; decisions {imp.decision} / {quad.decision}, "
          f"max |cost difference| {z:.2f} SE")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    main(ap.parse_args().threads)
