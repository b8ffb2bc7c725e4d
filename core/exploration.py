"""The random-exploration trial: how training data is collected, on any rig.

One procedure, used by ``bucketfill sim collect`` (the simulated rig's backends) and by
``bucketfill-edge collect`` (any backends; the dig loop logs each step), over the device
interfaces of :mod:`bucketfill.core.devices`::

    tare (empty bucket in the air) → penetrate to the trial's depth → observe →
    k × { drag one drag step → observe } → scoop with the trial's action → weigh

Its rules, each defined here once:

- **seeding** (:func:`plan_exploration`): trial ``i`` of a collection seeded ``S`` is drawn from
  ``trial_seed(S, i)`` alone, split into the draws of the trial and the seed of the world it
  runs in (``world_seed``: a simulator resets its world with it; a real rig ignores it), so a
  resumed collection produces exactly the trials an uninterrupted one would;
- **depth range and steps** (:class:`ExplorationSettings`): penetration depths in
  ``depth_range``, which must lie in the rig's allowed depths, stratified in ``depth_bins``
  equal bins; drag steps between ``min_steps`` and ``max_steps`` (at most what the rig's stroke
  allows); the scoop action uniform in the rig's scoop box, or with probability
  ``boundary_share`` on its boundary (a face, an edge or a corner);
- **weighing** (:func:`fill_factor_of`): the robot's tared weighing (kg) over the rig's mass per
  fill (struck capacity × density), not clipped (a weighing may read a little below its tare).

Units: metres, radians, kilograms; fill factor as a fraction. Numpy only (the edge runs it).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bucketfill.core.devices import Camera, Robot
from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketPose, DepthMapSpec, scoop_trajectory
from bucketfill.core.perception import depth_map
from bucketfill.core.rig import RigSpec
from bucketfill.core.trials import TrialRecord, trial_seed

#: The penetration depths (m) a collection draws from unless told otherwise.
DEFAULT_DEPTH_RANGE = (0.005, 0.05)

#: The share of a collection's trials drawn in its focus region unless told otherwise
#: (:class:`ExplorationSettings`, ``focus_share``).
DEFAULT_FOCUS_SHARE = 0.1


@dataclass(frozen=True)
class ExplorationSettings:
    """How random trials are drawn.

    - ``depth_range``: penetration depths (m), within the rig's allowed ``depth_range``.
    - ``min_steps``, ``max_steps``: number of drag steps (``max_steps=None``: as many as the
      stroke allows).
    - ``spec``: the depth-map grid.
    - ``depth_bins``: stratification (0: none, depth and steps drawn independently and uniformly):
      the depth range is cut into ``depth_bins`` equal bins and every block of
      ``depth_bins × (number of step counts)`` consecutive trials visits each (depth bin, step
      count) cell once, in a seeded order, the depth uniform within its bin. Early-drag states,
      the ones a controller scoops from at low targets, are then as well covered as late ones in
      every data set, not only on average.
    - ``boundary_share``: the probability (0 <= share <= 1) that a trial's scoop action lies on
      the boundary of the rig's scoop box rather than uniformly inside it (0, the default: every
      action uniform, the same trials as before for a given seed). A boundary action starts
      from the uniform draw and snaps a non-empty subset of its coordinates, each of the seven
      subsets equally likely (each coordinate snapped with probability ½, given at least one
      is), every snapped coordinate to its lower or upper bound with probability ½: of the
      boundary actions 3/7 lie inside a face, 3/7 on an edge and 1/7 at a corner, the free
      coordinates uniform. Why: uniform draws in a 3-D box almost never come near its faces,
      edges and corners, yet the deepest scoops (high targets) use its upper faces and the
      seed's heteroscedasticity groups sit at two of its corners; this puts a controlled share
      of the training scoops there and leaves the rest as they were (a trial's depth, steps,
      world and a non-boundary action do not depend on the share, so collections with and
      without it are paired trial by trial).
    - ``focus_share``: the probability (0 <= share <= 1; default :data:`DEFAULT_FOCUS_SHARE`)
      that a trial is drawn in the focus region instead of its stratum: its depth uniform in
      ``focus_depth_range`` (None: the deepest of the ``depth_bins`` bins of ``depth_range``, or
      its upper fifth without bins) and its drag steps uniform from ``min_steps`` to
      ``max(min_steps, focus_max_steps)`` (the scoop action as for any trial). Why: the
      per-state scores of the closed loop show where the fill model is wrong (by depth, by
      drag count), and the fix measured there is data at those states; the default region,
      scooping straight after a deep penetration, is where the fill spans its widest range
      over the scoop box, and a uniform design gives it one cell's share of the trials (1/65
      at 5 depth bins × 13 step counts; 0.1 gives it about 7 times that). Drawn after
      everything else of the trial: a trial not drawn into the focus is the one share 0 draws,
      so collections with and without a focus are paired trial by trial.
    """

    depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE
    min_steps: int = 0
    max_steps: int | None = None
    spec: DepthMapSpec = field(default_factory=DepthMapSpec)
    depth_bins: int = 5
    boundary_share: float = 0.0
    focus_share: float = DEFAULT_FOCUS_SHARE
    focus_depth_range: tuple[float, float] | None = None
    focus_max_steps: int = 0

    def __post_init__(self) -> None:
        try:
            lo, hi = (float(v) for v in self.depth_range)
        except (TypeError, ValueError):
            raise InputError(f"depth range must be (min, max) in metres, got "
                             f"{self.depth_range!r}", field="depth_range") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise InputError(f"depth range must be (min, max) with 0 <= min < max (m), got "
                             f"{self.depth_range!r}", field="depth_range")
        for name in ("min_steps", "depth_bins"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InputError(f"{name} must be an integer >= 0, got {v!r}", field=name)
        if self.max_steps is not None and (
                isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int)
                or self.max_steps < self.min_steps):
            raise InputError(f"max_steps must be an integer >= min_steps ({self.min_steps}), "
                             f"got {self.max_steps!r}", field="max_steps")
        if not isinstance(self.spec, DepthMapSpec):
            raise InputError("spec must be a DepthMapSpec", field="spec")
        for name in ("boundary_share", "focus_share"):
            share = getattr(self, name)
            if (isinstance(share, bool) or not isinstance(share, int | float)
                    or not 0.0 <= float(share) <= 1.0):
                raise InputError(f"{name} must be a probability in [0, 1], got {share!r}",
                                 field=name)
            object.__setattr__(self, name, float(share))
        if self.focus_depth_range is not None:
            try:
                flo, fhi = (float(v) for v in self.focus_depth_range)
            except (TypeError, ValueError):
                raise InputError(f"focus_depth_range must be (min, max) in metres, got "
                                 f"{self.focus_depth_range!r}", field="focus_depth_range") from None
            if not (math.isfinite(flo) and math.isfinite(fhi) and lo <= flo < fhi <= hi):
                raise InputError(f"focus_depth_range must be (min, max) with min < max inside the "
                                 f"depth range ({lo:g}, {hi:g}) m, got {self.focus_depth_range!r}",
                                 field="focus_depth_range")
            object.__setattr__(self, "focus_depth_range", (flo, fhi))
        v = self.focus_max_steps
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InputError(f"focus_max_steps must be an integer >= 0, got {v!r}",
                             field="focus_max_steps")

    def focus_region(self) -> tuple[float, float]:
        """The focus trials' depth range (m) (``focus_depth_range`` or its default)."""
        if self.focus_depth_range is not None:
            return self.focus_depth_range
        lo, hi = self.depth_range
        return hi - (hi - lo) / (self.depth_bins or 5), hi

    def design(self) -> dict[str, Any]:
        """The fields that differ from the design before the record existed (the depth-map grid
        aside: the data-set manifest records it as ``depth_map``), JSON-ready. A collection's
        manifest records them as ``exploration``, so a data set is never resumed with another
        design (the trial writer refuses a different manifest); empty for that design (today's
        defaults with ``focus_share`` 0), so data sets collected before the record resume as
        they did, and the focus share of today's default is recorded."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "spec" or f.default is dataclasses.MISSING:
                continue
            value = getattr(self, f.name)
            default = 0.0 if f.name == "focus_share" else f.default
            if value != default:
                out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    def step_range(self, rig: RigSpec) -> tuple[int, int]:
        """(fewest, most) drag steps of a trial on ``rig``; raises :class:`InputError` when
        ``min_steps`` exceeds what the rig's stroke allows."""
        n_max = rig.max_drag_steps
        hi = n_max if self.max_steps is None else min(n_max, self.max_steps)
        if self.min_steps > hi:
            raise InputError(f"min_steps {self.min_steps} exceeds the {n_max} drag steps the "
                             f"rig's stroke allows", field="min_steps")
        return self.min_steps, hi

    def check(self, rig: RigSpec) -> None:
        """Raise :class:`InputError` unless these settings fit ``rig`` (depth range inside its
        allowed depths, steps within its stroke)."""
        lo, hi = self.depth_range
        rlo, rhi = rig.depth_range
        if lo < rlo or hi > rhi:
            raise InputError(f"depth range ({lo:g}, {hi:g}) m must lie in the rig's allowed "
                             f"penetration depths [{rlo:g}, {rhi:g}] m", field="depth_range")
        _, most = self.step_range(rig)
        if self.focus_share > 0.0 and self.focus_max_steps > most:
            raise InputError(f"focus_max_steps {self.focus_max_steps} exceeds the {most} drag "
                             f"steps a trial may take", field="focus_max_steps")


@dataclass(frozen=True)
class ExplorationTrial:
    """One drawn trial: its id and seed (``trial_seed(collection seed, trial_id)``), the seed of
    the world it runs in, the penetration depth (m), the number of drag steps and the scoop
    action (3,) (m)."""

    trial_id: int
    seed: int
    world_seed: int
    depth: float
    steps: int
    action: np.ndarray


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


def _boundary_action(u: np.ndarray, box: np.ndarray, rng: np.random.Generator,
                     share: float) -> np.ndarray:
    """``u`` or, with probability ``share``, ``u`` with a non-empty subset of its coordinates
    (the seven equally likely) snapped each to its lower or upper bound (½ each) of ``box``
    (:class:`ExplorationSettings`, ``boundary_share``)."""
    if rng.uniform() >= share:
        return u
    mask = int(rng.integers(1, 8))
    upper = rng.integers(0, 2, size=3)
    out = u.copy()
    for j in range(3):
        if mask >> j & 1:
            out[j] = box[j, 1] if upper[j] else box[j, 0]
    return out


def collection_manifest(rig: RigSpec, seed: int | None,
                        settings: ExplorationSettings | None = None) -> dict[str, Any]:
    """The data-set manifest of an exploration collection on ``rig`` seeded ``seed``: the
    rig's (:meth:`RigSpec.manifest`) with the design's fields off their defaults as
    ``exploration`` (:meth:`ExplorationSettings.design`; absent at the defaults). The one
    manifest of ``bucketfill sim collect`` and ``bucketfill-edge collect``."""
    manifest = rig.manifest(seed)
    design = (settings or ExplorationSettings()).design()
    if design:  # a non-default design is part of the data set's identity
        manifest["exploration"] = design
    return manifest


def plan_exploration(trial_id: int, collection_seed: int | None, rig: RigSpec,
                     settings: ExplorationSettings | None = None, *,
                     seed: int | None = None) -> ExplorationTrial:
    """Draw trial ``trial_id`` of a collection seeded ``collection_seed`` on ``rig`` (see the
    module docstring). ``seed`` overrides the trial's seed (default ``trial_seed(collection_seed,
    trial_id)``); without a collection seed there is no stratification."""
    s = settings or ExplorationSettings()
    if seed is None:
        if collection_seed is None:
            raise InputError("give the collection seed or the trial's seed", field="seed")
        seed = trial_seed(collection_seed, trial_id)
    act, wseed = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act)
    lo_steps, hi_steps = s.step_range(rig)
    steps = int(rng.integers(lo_steps, hi_steps + 1))
    depth = float(rng.uniform(*s.depth_range))
    if s.depth_bins > 0 and collection_seed is not None:
        b, offset = _stratum(trial_id, collection_seed, s.depth_bins, hi_steps - lo_steps + 1)
        steps = lo_steps + offset
        lo, width = s.depth_range[0], (s.depth_range[1] - s.depth_range[0]) / s.depth_bins
        depth = float(lo + width * (b + rng.uniform()))
    box = rig.scoop_box_array
    u = rng.uniform(box[:, 0], box[:, 1])
    if s.boundary_share > 0.0:  # drawn after u: share 0 draws exactly what it always did
        u = _boundary_action(u, box, rng, s.boundary_share)
    if s.focus_share > 0.0 and rng.uniform() < s.focus_share:  # drawn last, likewise
        depth = float(rng.uniform(*s.focus_region()))
        steps = int(rng.integers(lo_steps, max(lo_steps, min(s.focus_max_steps, hi_steps)) + 1))
    return ExplorationTrial(trial_id=trial_id, seed=int(seed),
                            world_seed=int(wseed.generate_state(1, np.uint32)[0]), depth=depth,
                            steps=steps, action=u)


def fill_factor_of(mass_kg: float, rig: RigSpec) -> float:
    """The fill factor (fraction) of a tared weighing ``mass_kg`` on ``rig``; not clipped."""
    return float(mass_kg) / rig.mass_per_fill


StepReport = Callable[..., None]
"""``on_step(kind, started_at, **fields)``: called after each step of the trial completes;
``kind`` is ``weigh`` (tare and final), ``penetrate``, ``observe``, ``drag`` or ``scoop``,
``started_at`` its wall-clock start (s); fields ``action``, ``depth_map`` and ``data`` as the
trial log stores them."""


def run_exploration(robot: Robot, camera: Camera, rig: RigSpec, trial: ExplorationTrial, *,
                    spec: DepthMapSpec | None = None, start_pose: BucketPose | None = None,
                    scoop_samples: int = 50, scoop_duration_s: float = 3.0,
                    on_step: StepReport | None = None) -> TrialRecord:
    """Run ``trial`` on connected devices and return its record (see the module docstring).

    ``spec``: the depth-map grid (default the rig's); ``start_pose``: where the bucket goes first
    (a real arm; the simulator's reset puts it there). The scoop trajectory states its action, so
    a simulated arm runs exactly the drawn one. Errors propagate with the arm stopped (best
    effort); the caller logs them.
    """
    grid = spec or rig.spec
    report = on_step or (lambda *a, **k: None)
    try:
        t0 = time.time()
        if start_pose is not None:
            robot.move_to(start_pose)
        robot.tare()
        report("weigh", t0, data={"phase": "tare", "pose": robot.bucket_pose().as_array()})
        t0 = time.time()
        robot.penetrate(trial.depth)
        report("penetrate", t0, action=[trial.depth],
               data={"pose": robot.bucket_pose().as_array()})
        maps = [_observe(robot, camera, grid, report)]
        for _ in range(trial.steps):
            t0 = time.time()
            robot.drag(rig.drag_step)
            report("drag", t0, action=[rig.drag_step])
            maps.append(_observe(robot, camera, grid, report))
        t0 = time.time()
        pose = robot.bucket_pose()
        u = np.asarray(trial.action, dtype=float)
        traj = scoop_trajectory(u, (pose.x, pose.z), pose.theta, rig.theta_end, n=scoop_samples)
        done = robot.scoop(dataclasses.replace(traj, action=u.copy()), scoop_duration_s)
        report("scoop", t0, action=u,
               data={"samples": done.samples, "clamped": done.clamped,
                     "duration_s": done.duration_s, "elapsed_s": done.elapsed_s,
                     "controller": "random"})
        t0 = time.time()
        mass = float(robot.weigh())
        fill = fill_factor_of(mass, rig)
        report("weigh", t0, data={"phase": "final", "mass_kg": mass, "fill_factor": fill})
    except BaseException:
        try:
            robot.stop()
        except Exception:  # stop is best effort on a failed arm; the caller logs the fault
            pass
        raise
    return TrialRecord(trial_id=trial.trial_id, seed=trial.seed, drag_depth=trial.depth,
                       drag_lengths=np.full(trial.steps, rig.drag_step), maps=np.array(maps),
                       u=u, fill_factor=fill)


def _observe(robot: Robot, camera: Camera, grid: DepthMapSpec, report: StepReport) -> np.ndarray:
    t0 = time.time()
    capture = camera.capture()
    pose = robot.bucket_pose()
    dm = depth_map(capture.points, pose, grid)
    report("observe", t0, depth_map=dm, data={"pose": pose.as_array(),
                                               "points": len(capture.points)})
    return dm


def exploration_config(trial: ExplorationTrial) -> dict[str, Any]:
    """The JSON a trial log records of ``trial`` (its config's ``plan``)."""
    return {"seed": trial.seed, "world_seed": trial.world_seed, "depth": trial.depth,
            "steps": trial.steps, "action": np.asarray(trial.action, dtype=float).tolist()}
