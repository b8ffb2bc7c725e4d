"""How full the simulated world lets the bucket get from a penetration depth (``bucketfill sim
reach``).

A target fill is reachable from a depth only if some number of drag steps followed by some
scoop gives it in expectation. :func:`reach` measures that upper bound in the world itself, by
brute force: penetrate, and after every drag step of the stroke run each scoop of a grid over
the scoop box on copies of the world (each copy with its own random stream, ``replays`` per
scoop), and keep the largest mean fill. No model is involved: it is what any controller could
get at best from that depth, up to the grid's resolution. The controller's own figures (the
demo, the closed loop) can be read against it: a target above a depth's reach is missed by any
controller, and the model's 90 % interval says so (a "foreseen miss").
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bucketfill.core.errors import InputError, WorldError
from bucketfill.sim.params import WorldParams
from bucketfill.sim.world import World


@dataclass(frozen=True)
class DepthReach:
    """The reach of one penetration depth (m) over ``worlds`` seeded worlds.

    ``by_steps`` (worlds, steps + 1): the best mean fill over the scoop grid after 0, 1, …
    drag steps, per world; ``best`` (worlds,) its maximum per world and ``best_steps`` the drag
    steps where it lies; ``best_action`` (worlds, 3) the grid's scoop there (m)."""

    depth: float
    by_steps: np.ndarray
    best: np.ndarray
    best_steps: np.ndarray
    best_action: np.ndarray

    def reaches(self, target: float) -> bool:
        """Whether every world's reach is at least ``target``."""
        return bool(np.all(self.best >= target))

    def first_steps(self, target: float) -> int | None:
        """The fewest drag steps after which the world mean of the best fill reaches
        ``target`` (None: never)."""
        hit = np.nonzero(self.by_steps.mean(axis=0) >= target)[0]
        return int(hit[0]) if hit.size else None

    def to_dict(self) -> dict[str, object]:
        return {"depth": self.depth, "reach_mean": float(self.best.mean()),
                "reach_min": float(self.best.min()), "reach_max": float(self.best.max()),
                "best_steps": self.best_steps.tolist(),
                "best_action": self.best_action.tolist(),
                "mean_by_steps": self.by_steps.mean(axis=0).tolist()}


def scoop_grid(box: np.ndarray, points: int) -> np.ndarray:
    """The ``points``³ scoop actions (n, 3) of a regular grid over ``box`` (3, 2), corners
    included."""
    if isinstance(points, bool) or not isinstance(points, int) or points < 2:
        raise InputError(f"grid points per axis must be an integer >= 2, got {points!r}",
                         field="grid")
    axes = [np.linspace(lo, hi, points) for lo, hi in np.asarray(box, dtype=float)]
    return np.array(list(itertools.product(*axes)))


def _best_scoop(w: World, actions: np.ndarray, replays: int, key: Sequence[int]
                ) -> tuple[float, np.ndarray]:
    mean = np.full(len(actions), -np.inf)
    for i, u in enumerate(actions):
        fills = []
        for r in range(replays):
            c = w.copy()
            c.rng = np.random.default_rng([*key, i, r])
            try:
                fills.append(c.scoop(u, settle=False))
            except WorldError:  # this scoop would hit the floor or leave the bin
                break
        else:
            mean[i] = float(np.mean(fills))
    i = int(np.argmax(mean))
    return float(mean[i]), actions[i]


def reach(depths: Sequence[float], *, worlds: int = 2, replays: int = 2, grid: int = 3,
          seed: int = 0, params: WorldParams | None = None) -> list[DepthReach]:
    """The reach of each penetration depth in ``depths`` (m) (see the module docstring):
    ``worlds`` worlds per depth (seeds ``seed``, ``seed`` + 1, …; the same for every depth),
    ``replays`` random replays of each scoop, a ``grid``³ grid of scoops over the box."""
    p = params if params is not None else WorldParams()
    for name, v, low in (("worlds", worlds, 1), ("replays", replays, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise InputError(f"{name} must be an integer >= {low}, got {v!r}", field=name)
    try:
        if isinstance(depths, str):
            raise TypeError
        ds = [float(d) for d in depths]
    except (TypeError, ValueError):
        raise InputError(f"depths must be a sequence of numbers (m), got {depths!r}",
                         field="depths") from None
    if not ds:
        raise InputError("give at least one penetration depth (m)", field="depths")
    for d in ds:
        if not (math.isfinite(d) and p.depth_min <= d <= p.depth_max):
            raise InputError(f"penetration depth {d!r} m outside the world's "
                             f"[{p.depth_min}, {p.depth_max}] m", field="depths")
    actions = scoop_grid(p.scoop_box_array, grid)
    out = []
    for d in ds:
        rows, acts = [], []
        for wi in range(worlds):
            w = World(seed=seed + wi, params=p)
            w.penetrate(d)
            per_step = []
            best_u = []
            k = 0
            while True:
                f, u = _best_scoop(w, actions, replays, (seed + wi, round(d * 1e6), k))
                per_step.append(f)
                best_u.append(u)
                if w.remaining_stroke() < p.drag_step - 1e-9:
                    break
                w.drag(p.drag_step)
                k += 1
            rows.append(per_step)
            acts.append(best_u)
        n = min(len(r) for r in rows)  # every world has the same stroke; guard all the same
        by_steps = np.array([r[:n] for r in rows])
        steps = by_steps.argmax(axis=1)
        out.append(DepthReach(depth=d, by_steps=by_steps, best=by_steps.max(axis=1),
                              best_steps=steps,
                              best_action=np.array([acts[i][s] for i, s in enumerate(steps)])))
    return out


def reach_table(results: Sequence[DepthReach], targets: Sequence[float] = ()) -> str:
    """A text table: per depth the reach (mean and range over the worlds, fill fraction), the
    drag steps at the best, and per target the fewest drag steps that reach it ("-": none)."""
    head = f"{'depth mm':>8}  {'reach':>6}  {'range':>13}  {'steps':>8}"
    head += "".join(f"  {f'{t:.2f} at':>8}" for t in targets)
    lines = [head]
    for r in results:
        steps = "/".join(str(int(s)) for s in r.best_steps)
        row = (f"{1000 * r.depth:8.1f}  {r.best.mean():6.3f}  "
               f"[{r.best.min():.3f}, {r.best.max():.3f}]  {steps:>8}")
        for t in targets:
            k = r.first_steps(t)
            row += f"  {'-' if k is None else k:>8}"
        lines.append(row)
    return "\n".join(lines)
