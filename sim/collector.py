"""Training-data collection in the simulated world, and the heteroscedasticity study.

A trial is the random-exploration trial of :mod:`bucketfill.core.exploration` (its seeding,
depth-range, stratification and weighing rules live there, shared with ``bucketfill-edge
collect``), run on the simulated rig's backends (:mod:`bucketfill.sim.devices`): a fresh world per
trial, tare the wrist sensor with the empty bucket in the air, penetrate, drag, a depth map after
penetration and after every step, scoop with a random action from the box, weigh once. Trial
``i`` of a collection seeded ``S`` is fully determined by ``trial_seed(S, i)``.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeAlias

import numpy as np
from scipy import stats

from bucketfill.core.errors import InputError
from bucketfill.core.exploration import (
    ExplorationSettings,
    collection_manifest,
    plan_exploration,
    run_exploration,
)
from bucketfill.core.geometry import DepthMapSpec
from bucketfill.core.perception import depth_map
from bucketfill.core.trials import TrialRecord, TrialWriter, trial_seed
from bucketfill.sim.devices import SimDepthCamera, SimRig, SimRobot, SimSettings
from bucketfill.sim.params import WorldParams
from bucketfill.sim.world import World

#: How random trials are drawn (:class:`bucketfill.core.exploration.ExplorationSettings`).
CollectSettings: TypeAlias = ExplorationSettings

#: Tared force readings per weighing of a simulated collection (one, as the data sets have
#: always been weighed; the dig loop's simulated arm averages ``SimSettings.weigh_samples``).
WEIGH_READINGS = 1


def manifest_for(params: WorldParams, spec: DepthMapSpec, seed: int | None) -> dict[str, object]:
    """The data-set manifest of a simulated collection (the rig's, :meth:`RigSpec.manifest`)."""
    return params.rig_spec(spec).manifest(seed)


def observe(world: World, spec: DepthMapSpec) -> np.ndarray:
    """Capture a point cloud and turn it into the depth map (rows, cols) at the bucket pose."""
    return depth_map(world.camera.capture(), world.bucket_pose(), spec)


def weigh(world: World, readings: int = 1) -> float:
    """Fill factor (fraction) measured by the tared wrist sensor (mean of ``readings``)."""
    p = world.params
    fz = np.mean([world.wrist_force()[2] for _ in range(readings)])
    return float(-fz / p.force.gravity / (p.density * p.struck_capacity))


class _SimCollector:
    """The simulated rig's devices, connected, reset per trial (one world at a time)."""

    def __init__(self, params: WorldParams, settings: ExplorationSettings) -> None:
        self.params = params
        self.settings = settings
        self.rig_spec = params.rig_spec(settings.spec)
        settings.check(self.rig_spec)
        self.sim = SimRig(seed=0, params=params)
        self.robot = SimRobot(rig=self.sim, settings=SimSettings(weigh_samples=WEIGH_READINGS))
        self.camera = SimDepthCamera(rig=self.sim)
        self.robot.connect()
        self.camera.connect()

    def trial(self, trial_id: int, seed: int, collection_seed: int | None) -> TrialRecord:
        plan = plan_exploration(trial_id, collection_seed, self.rig_spec, self.settings,
                                seed=seed)
        self.sim.reset(plan.world_seed)
        rec = run_exploration(self.robot, self.camera, self.rig_spec, plan,
                              spec=self.settings.spec)
        world = self.sim.world
        rec.meta = {"true_fill_factor": world.fill_factor(), "soil_mass_kg": world.soil_mass(),
                    "source": "sim"}
        return rec


def run_trial(trial_id: int, seed: int, params: WorldParams,
              settings: CollectSettings | None = None,
              collection_seed: int | None = None) -> TrialRecord:
    """One random trial (see the module docstring) as a TrialRecord. With
    ``settings.depth_bins`` > 0 and ``collection_seed`` given, its depth bin and step count
    come from the collection's stratification (:class:`CollectSettings`)."""
    return _SimCollector(params, settings or CollectSettings()).trial(trial_id, seed,
                                                                     collection_seed)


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
    sim = _SimCollector(p, s)
    writer = TrialWriter(out, collection_manifest(sim.rig_spec, seed, s))
    done = writer.completed_ids()
    todo = [i for i in range(trials) if i not in done]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=trials, initial=trials - len(todo), unit="trial", desc="collect")
    try:
        for i in todo:
            writer.append(sim.trial(i, trial_seed(seed, i), collection_seed=seed))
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


def hetero_groups(settings: HeteroSettings | None = None
                  ) -> dict[str, tuple[float, int, tuple[float, float, float]]]:
    """The four groups of the study: name -> (penetration depth (m), drag steps, scoop u)."""
    s = settings or HeteroSettings()
    return {
        "LD-DS": (s.long_depth, s.long_steps, s.deep_u),
        "LD-SS": (s.long_depth, s.long_steps, s.shallow_u),
        "SD-DS": (s.short_depth, s.short_steps, s.deep_u),
        "SD-SS": (s.short_depth, s.short_steps, s.shallow_u),
    }


def hetero_world(group_index: int, repeat: int, seed: int, params: WorldParams, depth: float,
                 steps: int) -> World:
    """The fresh world of repeat ``repeat`` of the ``group_index``-th group of a study seeded
    ``seed``, tared, penetrated to ``depth`` and dragged ``steps`` steps: the moment before its
    scoop (observing it leaves the physics' random stream alone)."""
    w = World(seed=trial_seed(seed, 1_000_000 * (group_index + 1) + repeat), params=params)
    w.tare()
    w.penetrate(depth)
    for _ in range(steps):
        w.drag(params.drag_step)
    return w


def hetero_study(repeats: int = 30, seed: int = 0, params: WorldParams | None = None,
                 settings: HeteroSettings | None = None,
                 progress: bool = False) -> HeteroResult:
    """Repeat each group ``repeats`` times in fresh seeded worlds; F-test every pair."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 2:
        raise InputError(f"repeats must be an integer >= 2, got {repeats!r}", field="repeats")
    p = params or WorldParams()
    groups = hetero_groups(settings)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=4 * repeats, unit="trial", desc="hetero")
    fills: dict[str, np.ndarray] = {}
    for g_i, (name, (depth, steps, u)) in enumerate(groups.items()):
        ys = []
        for r in range(repeats):
            w = hetero_world(g_i, r, seed, p, depth, steps)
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
    return HeteroResult(fills=fills, tests=tests, alpha=(settings or HeteroSettings()).alpha)


def world_before_scoop(record: TrialRecord, params: WorldParams,
                       settings: CollectSettings | None = None) -> World:
    """The world of a simulated trial ``record`` rebuilt up to the moment before its scoop:
    the trial's world seed (from ``record.seed``, as :func:`plan_exploration` draws it), tared,
    penetrated to ``record.drag_depth`` and dragged by ``record.drag_lengths``. Observing does
    not touch the physics' random stream, so this is the state the recorded scoop ran in;
    :func:`check_replay` confirms it against the record's true fill."""
    s = settings or CollectSettings()
    plan = plan_exploration(record.trial_id, None, params.rig_spec(s.spec), s, seed=record.seed)
    world = World(seed=plan.world_seed, params=params)
    world.tare()
    world.penetrate(record.drag_depth)
    for v in record.drag_lengths:
        world.drag(float(v))
    return world


def check_replay(record: TrialRecord, world: World, tol: float = 1e-9) -> None:
    """Raise ``InputError`` unless the recorded scoop, run in a copy of ``world`` with the
    world's own random stream, gives the record's true fill (``meta["true_fill_factor"]``):
    the record then comes from this simulator with these parameters."""
    true_fill = record.meta.get("true_fill_factor")
    if not isinstance(true_fill, int | float):
        raise InputError(f"trial {record.trial_id} has no true fill in its meta: not a "
                         "simulator trial", field="data")
    w = world.copy()
    w.scoop(np.asarray(record.u, dtype=float), settle=False)
    if abs(w.fill_factor() - float(true_fill)) > tol:
        raise InputError(
            f"trial {record.trial_id} does not replay in this simulator (fill "
            f"{w.fill_factor():.6f}, recorded {float(true_fill):.6f}): other world parameters "
            "or another simulator version", field="data")
