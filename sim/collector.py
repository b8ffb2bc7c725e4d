"""Training-data collection in the simulated world, and the heteroscedasticity study.

A trial (as in the seed's data collection, uniform random actions): a fresh world, tare the
wrist sensor with the empty bucket in the air, penetrate to a random depth, drag a random number
of steps of ``drag_step`` (a depth map after penetration and after every step, through
``core.perception``), scoop with a random action from the box, weigh with the F/T sensor.
Trial ``i`` of a collection seeded ``S`` is fully determined by ``trial_seed(S, i)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import DepthMapSpec
from bucketfill.core.perception import depth_map
from bucketfill.core.trials import TrialRecord, TrialWriter, make_manifest, trial_seed
from bucketfill.sim.params import WorldParams
from bucketfill.sim.world import World


@dataclass(frozen=True)
class CollectSettings:
    """How random trials are drawn.

    - ``depth_range``: uniform penetration depth (m).
    - ``min_steps``, ``max_steps``: uniform number of drag steps (``max_steps=None``: as many as
      the stroke allows).
    - ``spec``: the depth-map grid.
    """

    depth_range: tuple[float, float] = (0.005, 0.05)
    min_steps: int = 0
    max_steps: int | None = None
    spec: DepthMapSpec = field(default_factory=DepthMapSpec)
    depth_bins: int = 5
    """Stratification (0: none, depth and steps drawn independently): the depth range is cut
    into ``depth_bins`` equal bins and every block of ``depth_bins × (number of step counts)``
    consecutive trials visits each (depth bin, step count) cell once, in a seeded order, the
    depth uniform within its bin. Early-drag states, the ones a controller scoops from at low
    targets, are then as well covered as late ones in every data set, not only on average."""


def _stratum(trial_id: int, seed: int, n_bins: int, n_steps: int) -> tuple[int, int]:
    """(depth bin, step offset) of trial ``trial_id`` of a stratified collection seeded ``seed``:
    block ``trial_id // cells`` is a seeded permutation of the ``cells = n_bins * n_steps``
    cells."""
    cells = n_bins * n_steps
    block, pos = divmod(trial_id, cells)
    order = np.random.default_rng(np.random.SeedSequence([seed, block, 0x57A7])).permutation(
        cells)
    cell = int(order[pos])
    return cell // n_steps, cell % n_steps


def manifest_for(params: WorldParams, spec: DepthMapSpec, seed: int | None) -> dict[str, object]:
    """The data-set manifest of a simulated collection."""
    return make_manifest(world=params.to_dict(), scoop_box=params.scoop_box_array,
                         drag_step=params.drag_step, depth_map=spec.to_dict(),
                         bucket=params.bucket.to_dict(), seed=seed)


def observe(world: World, spec: DepthMapSpec) -> np.ndarray:
    """Capture a point cloud and turn it into the depth map (rows, cols) at the bucket pose."""
    return depth_map(world.camera.capture(), world.bucket_pose(), spec)


def weigh(world: World, readings: int = 1) -> float:
    """Fill factor (fraction) measured by the tared wrist sensor (mean of ``readings``)."""
    p = world.params
    fz = np.mean([world.wrist_force()[2] for _ in range(readings)])
    return float(-fz / p.force.gravity / (p.density * p.struck_capacity))


def run_trial(trial_id: int, seed: int, params: WorldParams,
              settings: CollectSettings | None = None,
              collection_seed: int | None = None) -> TrialRecord:
    """One random trial (see the module docstring) as a TrialRecord. With
    ``settings.depth_bins`` > 0 and ``collection_seed`` given, its depth bin and step count
    come from the collection's stratification (:class:`CollectSettings`)."""
    s = settings or CollectSettings()
    act, wseed = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act)
    world = World(seed=int(wseed.generate_state(1, np.uint32)[0]), params=params)
    n_max = math.floor(params.stroke / params.drag_step + 1e-9)
    hi = n_max if s.max_steps is None else min(n_max, s.max_steps)
    steps = int(rng.integers(s.min_steps, hi + 1))
    depth = float(rng.uniform(*s.depth_range))
    if s.depth_bins > 0 and collection_seed is not None:
        b, offset = _stratum(trial_id, collection_seed, s.depth_bins, hi - s.min_steps + 1)
        steps = s.min_steps + offset
        lo, width = s.depth_range[0], (s.depth_range[1] - s.depth_range[0]) / s.depth_bins
        depth = float(lo + width * (b + rng.uniform()))
    box = params.scoop_box_array
    u = rng.uniform(box[:, 0], box[:, 1])
    world.tare()
    world.penetrate(depth)
    maps = [observe(world, s.spec)]
    for _ in range(steps):
        world.drag(params.drag_step)
        maps.append(observe(world, s.spec))
    world.scoop(u, settle=False)
    measured = weigh(world)
    return TrialRecord(
        trial_id=trial_id, seed=seed, drag_depth=depth,
        drag_lengths=np.full(steps, params.drag_step), maps=np.array(maps), u=u,
        fill_factor=measured,
        meta={"true_fill_factor": world.fill_factor(), "soil_mass_kg": world.soil_mass(),
              "source": "sim"})


@dataclass
class CollectResult:
    """What a collection did: trials written now, trials found already done."""

    written: int
    skipped: int
    path: Path


def collect(out: str | Path, trials: int, seed: int, params: WorldParams | None = None,
            settings: CollectSettings | None = None, progress: bool = True,
            on_trial: Callable[[int], None] | None = None) -> CollectResult:
    """Run trials ``0..trials-1`` into the data set ``out``, skipping those already there.

    Resumable: rerun after an interruption and it completes the same data set. ``on_trial(i)``
    is called after trial ``i`` is stored.
    """
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 0:
        raise InputError(f"trials must be a non-negative integer, got {trials!r}", field="trials")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}", field="seed")
    p = params or WorldParams()
    s = settings or CollectSettings()
    writer = TrialWriter(out, manifest_for(p, s.spec, seed))
    done = writer.completed_ids()
    todo = [i for i in range(trials) if i not in done]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=trials, initial=trials - len(todo), unit="trial", desc="collect")
    try:
        for i in todo:
            writer.append(run_trial(i, trial_seed(seed, i), p, s, collection_seed=seed))
            if bar is not None:
                bar.update(1)
            if on_trial is not None:
                on_trial(i)
    finally:
        if bar is not None:
            bar.close()
    return CollectResult(written=len(todo), skipped=trials - len(todo), path=Path(out))


def explained_variance_ratio(maps: np.ndarray) -> np.ndarray:
    """Fraction of the variance of ``maps`` (n, H, W) along each principal direction (numpy)."""
    x = np.asarray(maps, dtype=float).reshape(len(maps), -1)
    s = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    var = s**2
    return var / var.sum()


# ---------------------------------------------------------------- heteroscedasticity study
@dataclass(frozen=True)
class HeteroSettings:
    """The seed's four groups (Chapter 4.2): long/short drag x deep/shallow scoop.

    Long drag: ``long_depth`` (m) for ``long_steps`` drag steps; short drag likewise. Deep scoop
    ``deep_u`` (m); shallow scoop ``shallow_u`` (pure rotation). ``alpha``: significance level.
    """

    long_depth: float = 0.04
    long_steps: int = 10
    short_depth: float = 0.01
    short_steps: int = 2
    deep_u: tuple[float, float, float] = (0.03, 0.06, 0.04)
    shallow_u: tuple[float, float, float] = (0.0, 0.0, 0.0)
    alpha: float = 0.05


@dataclass
class HeteroResult:
    """Fill factors per group and the pairwise F-tests ``(a, b, F = var_a / var_b, p)``."""

    fills: dict[str, np.ndarray]
    tests: list[tuple[str, str, float, float]]
    alpha: float

    @property
    def significant(self) -> int:
        """How many pairwise tests reject equal variances at ``alpha``."""
        return sum(1 for *_, p in self.tests if p < self.alpha)

    def table(self) -> str:
        """The group summary and the F-test table as text."""
        lines = ["group    n   mean fill   sd fill", "-----  ---  ----------  --------"]
        for g, y in self.fills.items():
            lines.append(f"{g:5s}  {len(y):3d}  {y.mean():10.3f}  {y.std(ddof=1):8.4f}")
        lines += ["", "pair             F (var ratio)   p-value (two-sided)",
                  "---------------  -------------   -------------------"]
        for a, b, f, p in self.tests:
            mark = " *" if p < self.alpha else ""
            lines.append(f"{a} vs {b}  {f:13.3f}   {p:19.3g}{mark}")
        lines.append(f"\n{self.significant} of {len(self.tests)} pairs differ at "
                     f"p < {self.alpha} (* marks them)")
        return "\n".join(lines)


def hetero_study(repeats: int = 30, seed: int = 0, params: WorldParams | None = None,
                 settings: HeteroSettings | None = None,
                 progress: bool = False) -> HeteroResult:
    """Repeat each group ``repeats`` times in fresh seeded worlds; F-test every pair."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 2:
        raise InputError(f"repeats must be an integer >= 2, got {repeats!r}", field="repeats")
    p = params or WorldParams()
    s = settings or HeteroSettings()
    groups = {
        "LD-DS": (s.long_depth, s.long_steps, s.deep_u),
        "LD-SS": (s.long_depth, s.long_steps, s.shallow_u),
        "SD-DS": (s.short_depth, s.short_steps, s.deep_u),
        "SD-SS": (s.short_depth, s.short_steps, s.shallow_u),
    }
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=4 * repeats, unit="trial", desc="hetero")
    fills: dict[str, np.ndarray] = {}
    for g_i, (name, (depth, steps, u)) in enumerate(groups.items()):
        ys = []
        for r in range(repeats):
            w = World(seed=trial_seed(seed, 1_000_000 * (g_i + 1) + r), params=p)
            w.tare()
            w.penetrate(depth)
            for _ in range(steps):
                w.drag(p.drag_step)
            w.scoop(np.asarray(u, dtype=float), settle=False)
            ys.append(weigh(w))
            if bar is not None:
                bar.update(1)
        fills[name] = np.array(ys)
    if bar is not None:
        bar.close()
    tests = []
    for a, b in itertools.combinations(fills, 2):
        va, vb = fills[a].var(ddof=1), fills[b].var(ddof=1)
        f = float(va / vb)
        da, db = len(fills[a]) - 1, len(fills[b]) - 1
        pval = float(2 * min(stats.f.cdf(f, da, db), stats.f.sf(f, da, db)))
        tests.append((a, b, f, min(1.0, pval)))
    return HeteroResult(fills=fills, tests=tests, alpha=s.alpha)
