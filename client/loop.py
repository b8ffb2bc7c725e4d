"""The dig loop of the edge client: one excavation trial after another, logged step by step.

One trial (METHOD.md §1, §3)::

    tare (empty bucket in the air) → penetrate to the trial's depth →
    repeat { observe (camera.capture → perception.depth_map at the bucket pose)
             → decide (scoop now, or drag one step) → drag one step }
    → scoop (the decision's action, or an optimal scoop when the stroke is spent)
    → weigh → end the trial with the measured fill factor.

Every step is committed to the :class:`~bucketfill.client.store.TrialStore` as it completes
(kinds ``weigh`` (tare), ``penetrate``, ``observe``, ``decide``, ``drag``, ``scoop``, ``weigh``),
so a crash loses at most the step in flight.

Who decides is a :class:`Controller`: :class:`ServiceController` asks the model service
(``decide-transition`` with the depth map, which the service encodes; ``optimise-scoop`` when no
drag is left), :class:`HeuristicController` runs the volume-swept heuristic of Singh & Simmons
locally (:class:`bucketfill.core.heuristic.SweptVolumeHeuristic`, numpy). Training data comes
from :meth:`DigLoop.run_exploration`: the random-exploration trial of
:mod:`bucketfill.core.exploration` (no decisions; the procedure ``bucketfill sim collect`` runs),
logged step by step like any other trial.

Safety and faults:

- The HTTP calls happen while the arm is at rest between motions (never inside the scoop's
  real-time stream), each with a deadline (:attr:`LoopSettings.service_deadline_s`).
- When the service fails (unreachable, slow, refusing, off-contract) the configured fallback takes
  over: ``"stop"`` stops the arm and aborts the trial (status ``aborted``) and the run;
  ``"heuristic"`` stops the arm, then finishes the trial with the local heuristic (status
  ``degraded``). Either way the fault is logged on the trial. Later trials of the run probe the
  service first and use it again once it is back (else, with ``"heuristic"``, they run degraded).
- The trial row's ``model_version`` is the version known when the trial starts (that of the
  previous decision; ``None`` before the first); every ``decide`` step records the version that
  answered it.
- Any other error (a robot fault, a perception failure) stops the arm, logs the fault, aborts the
  trial and ends the run. The arm is never left moving: every error path calls ``robot.stop()``.

Units: metres, radians, kilograms; fill factor as a fraction.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from bucketfill.client.service_client import ServiceClient, ServiceUnavailable
from bucketfill.client.store import TrialStore
from bucketfill.core.decision import decision_log, drag_option
from bucketfill.core.devices import Camera, Robot, check_pose
from bucketfill.core.errors import BucketfillError, InputError, ServiceError
from bucketfill.core.exploration import (
    ExplorationTrial,
    exploration_config,
    fill_factor_of,
    run_exploration,
)
from bucketfill.core.geometry import BucketPose, scoop_trajectory
from bucketfill.core.limits import MAX_TARGET_FILL
from bucketfill.core.perception import depth_map
from bucketfill.core.rig import RigSpec

Fallback = Literal["stop", "heuristic"]
#: The target a trial log records for an exploration trial (it has none; its config's
#: ``controller`` is ``"random"``).
EXPLORATION_TARGET = 0.5
#: The controller name a trial log records for an exploration trial.
EXPLORATION_CONTROLLER = "random"
FALLBACKS: tuple[str, ...] = ("stop", "heuristic")


def _is_number(v: Any) -> bool:
    return (not isinstance(v, bool) and isinstance(v, int | float | np.floating | np.integer)
            and math.isfinite(float(v)))


@dataclass(frozen=True)
class LoopSettings:
    """Numerical settings of the loop.

    - ``scoop_samples``: samples of the scoop parabola handed to the robot.
    - ``scoop_duration_s``: duration of the scoop (s).
    - ``service_deadline_s``: deadline of each service call (s), retries included.
    - ``reprobe_s``: how long a later trial waits for a service that failed earlier (s).
    - ``stroke_tolerance``: drag left below ``drag_step - stroke_tolerance`` (m) counts as spent.
    - ``box_tolerance``: an action this far (m) outside the scoop box is clipped onto it (round-off
      of the optimiser); farther outside it is refused.
    """

    scoop_samples: int = 50
    scoop_duration_s: float = 3.0
    service_deadline_s: float = 30.0
    reprobe_s: float = 2.0
    stroke_tolerance: float = 1e-6
    box_tolerance: float = 1e-6

    def __post_init__(self) -> None:
        if isinstance(self.scoop_samples, bool) or not isinstance(self.scoop_samples, int) \
                or self.scoop_samples < 2:
            raise InputError("scoop_samples must be an integer >= 2", field="scoop_samples")
        for name in ("scoop_duration_s", "service_deadline_s", "reprobe_s"):
            v = getattr(self, name)
            if not _is_number(v) or v <= 0:
                raise InputError(f"{name} must be a finite number > 0 (s)", field=name)
        for name in ("stroke_tolerance", "box_tolerance"):
            v = getattr(self, name)
            if not _is_number(v) or v < 0:
                raise InputError(f"{name} must be a finite number >= 0 (m)", field=name)


@dataclass(frozen=True)
class TrialPlan:
    """One trial to run: the target fill factor (fraction), penetration depth (m), and the
    trial's seed (used by the simulator's reset and the random controller)."""

    target: float
    depth: float
    seed: int = 0

    def __post_init__(self) -> None:
        if not _is_number(self.target) or not 0.0 < float(self.target) <= MAX_TARGET_FILL:
            raise InputError(f"target fill factor must be in (0, {MAX_TARGET_FILL:g}], got "
                             f"{self.target!r}",
                             field="target")
        if not _is_number(self.depth) or self.depth < 0:
            raise InputError(f"penetration depth must be a number >= 0 (m), got {self.depth!r}",
                             field="depth")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) \
                or self.seed < 0:
            raise InputError(f"seed must be a non-negative integer, got {self.seed!r}",
                             field="seed")


def make_plans(rig: RigSpec, target: float, trials: int, *, depth: float | None = None,
               depth_range: tuple[float, float] | None = None,
               seed: int = 0) -> list[TrialPlan]:
    """``trials`` plans at ``target``: depth ``depth`` (m) for all, or (``None``) drawn uniformly
    in ``depth_range`` (default the rig's whole depth range); seeds drawn from ``seed``. Raises
    :class:`InputError`."""
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 0:
        raise InputError(f"trials must be a non-negative integer, got {trials!r}",
                         field="trials")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}", field="seed")
    if depth is not None:
        lo, hi = rig.depth_range
        if not _is_number(depth) or not lo <= depth <= hi:
            raise InputError(f"penetration depth must be in [{lo}, {hi}] m, got {depth!r}",
                             field="depth")
    rlo, rhi = rig.depth_range if depth_range is None else depth_range
    if not (_is_number(rlo) and _is_number(rhi) and rig.depth_range[0] <= rlo < rhi
            <= rig.depth_range[1]):
        raise InputError(f"depth range must lie in [{rig.depth_range[0]}, {rig.depth_range[1]}]"
                         f" m with min < max, got {depth_range!r}", field="depth_range")
    if not _is_number(target) or not 0.0 < float(target) <= MAX_TARGET_FILL:
        raise InputError(f"target fill factor must be in (0, {MAX_TARGET_FILL:g}], got {target!r}",
                         field="target")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    plans = []
    for _ in range(trials):
        d = float(rng.uniform(rlo, rhi)) if depth is None else float(depth)
        plans.append(TrialPlan(target=float(target), depth=d,
                               seed=int(rng.integers(0, 2**62))))
    return plans


# ---------------------------------------------------------------------------------------------
# Controllers


@dataclass(frozen=True)
class Decision:
    """What a controller decided: ``"scoop"`` with ``action`` (3,) (m), or ``"drag"`` by
    ``drag_step`` (m) (``action`` is then the best scoop now); ``log`` is its JSON record
    (costs, model version, the controller's name)."""

    decision: str
    action: np.ndarray
    drag_step: float
    log: dict[str, Any]


@dataclass(frozen=True)
class ArmState:
    """What the arm knows of itself during a drag: the penetration depth it was commanded and
    the length it has dragged since penetrating (both metres, >= 0). A fill model trained with
    ``fill_inputs="proprio"`` reads both."""

    depth: float
    dragged: float


class Controller(Protocol):
    """Decides scoop-or-drag from a depth map (and the arm's state), and the scoop."""

    name: str
    model_name: str | None
    model_version: str | None

    def begin_trial(self, plan: TrialPlan) -> None:
        """Called before each trial."""

    def decide(self, depth_map: np.ndarray, target: float, remaining_stroke: float, *,
               arm: ArmState | None = None) -> Decision:
        """Scoop now or drag one step, from the depth map (H, W) (m)."""

    def scoop(self, depth_map: np.ndarray, target: float, *,
              arm: ArmState | None = None) -> Decision:
        """The scoop to run now (no drag left)."""


def _arm_fields(arm: ArmState | None) -> dict[str, float]:
    """The service's request fields for the arm's state (none when it is not known)."""
    if arm is None:
        return {}
    return {"penetration_depth": float(arm.depth), "dragged_length": float(arm.dragged)}


class ServiceController:
    """Asks the model service: ``decide-transition`` (sending the depth map) and
    ``optimise-scoop``. Raises :class:`~bucketfill.core.errors.ServiceError` on failure."""

    name = "vhgpr"

    def __init__(self, client: ServiceClient, *, samples: int | None = None,
                 deadline_s: float | None = None) -> None:
        self.client = client
        self.samples = samples
        self.deadline_s = deadline_s
        self.model_name: str | None = client.model
        self.model_version: str | None = None

    def begin_trial(self, plan: TrialPlan) -> None:
        return None

    def decide(self, depth_map: np.ndarray, target: float, remaining_stroke: float, *,
               arm: ArmState | None = None) -> Decision:
        ans = self.client.decide_transition(depth_map=depth_map, target_fill=target,
                                            remaining_stroke=remaining_stroke,
                                            samples=self.samples, deadline_s=self.deadline_s,
                                            **_arm_fields(arm))
        self.model_version = ans.model_version
        log = decision_log(controller=self.name, decision=ans.decision, action=ans.action,
                           predicted_fill=ans.predicted_fill, predicted_var=ans.predicted_var,
                           scoop_cost=ans.scoop_cost,
                           drag_options=[drag_option(v, c) for v, c in ans.drag_costs],
                           model_version=ans.model_version, endpoint="decide-transition",
                           drag_step=ans.drag_step, latency_s=self.client.last_latency_s)
        return Decision(ans.decision, ans.action, ans.drag_step, log)

    def scoop(self, depth_map: np.ndarray, target: float, *,
              arm: ArmState | None = None) -> Decision:
        ans = self.client.optimise_scoop(depth_map=depth_map, target_fill=target,
                                         deadline_s=self.deadline_s, **_arm_fields(arm))
        self.model_version = ans.model_version
        log = decision_log(controller=self.name, decision="scoop", action=ans.action,
                           predicted_fill=ans.mean, predicted_var=ans.variance,
                           scoop_cost=(ans.mean - target) ** 2 + ans.variance, status=ans.status,
                           model_version=ans.model_version, endpoint="optimise-scoop",
                           latency_s=self.client.last_latency_s)
        return Decision("scoop", ans.action, 0.0, log)


class HeuristicController:
    """The volume-swept heuristic (Singh & Simmons), run locally and without torch
    (:class:`bucketfill.core.heuristic.SweptVolumeHeuristic`): by default it compares the cost of
    scooping now with the cost after each drag option, predicted by its own soil model
    (``HeuristicSettings.decision = "transition"``, METHOD §3–4); ``"greedy"`` scoops once some
    scoop is predicted within its tolerance of the target. ``settings`` is a
    :class:`~bucketfill.core.heuristic.HeuristicSettings` (None: the defaults). Extra keyword
    arguments of :meth:`decide` and :meth:`scoop` (the arm's state) are accepted and unused."""

    name = "heuristic"
    model_name: str | None = None
    model_version: str | None = None

    def __init__(self, rig: RigSpec, settings: Any = None) -> None:
        from bucketfill.core.heuristic import SweptVolumeHeuristic

        self.rig = rig
        self.heuristic = SweptVolumeHeuristic(rig.bucket, rig.spec, rig.theta_end,
                                              theta_start=rig.theta_start, settings=settings)

    def begin_trial(self, plan: TrialPlan) -> None:
        return None

    def decide(self, depth_map: np.ndarray, target: float, remaining_stroke: float,
               **_: Any) -> Decision:
        t0 = time.monotonic()
        d = self.heuristic.decide(depth_map, target, remaining_stroke, self.rig.drag_step,
                                  self.rig.scoop_box_array)
        log = d.to_log(self.name, latency_s=time.monotonic() - t0)
        return Decision(d.decision, np.asarray(d.scoop.action, dtype=float), self.rig.drag_step,
                        log)

    def scoop(self, depth_map: np.ndarray, target: float, **_: Any) -> Decision:
        t0 = time.monotonic()
        best = self.heuristic.optimise_scoop(depth_map, target, self.rig.scoop_box_array)[0]
        log = decision_log(controller=self.name, decision="scoop", action=best.action,
                           predicted_fill=best.mean, predicted_var=None, scoop_cost=best.cost,
                           status=best.status, iterations=best.iterations,
                           latency_s=time.monotonic() - t0)
        return Decision("scoop", np.asarray(best.action, dtype=float), 0.0, log)


# ---------------------------------------------------------------------------------------------
# The loop


Z90 = 1.6449
"""z of the central 90 % interval of a normal distribution."""


def outside_interval(value: float, mean: float | None, var: float | None,
                     z: float = Z90) -> bool | None:
    """Whether ``value`` lies outside ``mean`` ± ``z`` sd of a normal predictive distribution
    (default its central 90 % interval); None without a mean or a variance (a deterministic
    model such as the heuristic)."""
    if mean is None or var is None or not (math.isfinite(mean) and math.isfinite(var)) \
            or var < 0:
        return None
    return bool(abs(value - mean) > z * math.sqrt(var))


@dataclass(frozen=True)
class TrialOutcome:
    """What one trial did: its log id, target and measured fill (fractions; ``None`` when
    aborted), status (``ok | degraded | aborted``), drag steps, decisions asked, the controller
    that chose the scoop, the faults, the wall time (s), the penetration depth (m), and the
    controller's predicted mean and variance of the fill of the scoop it ran (None where it
    gave none: the heuristic, or no scoop).

    :meth:`foreseen_miss` says whether the model expected to miss: the target outside the
    central 90 % interval of that scoop (normal approximation), a target it thinks out of reach
    from that state (e.g. 0.95 after a whole stroke at a few millimetres)."""

    trial_id: int
    target: float
    status: str
    fill_factor: float | None
    drags: int
    decisions: int
    controller: str
    faults: list[str]
    elapsed_s: float
    depth: float
    predicted_fill: float | None = None
    predicted_var: float | None = None

    def foreseen_miss(self) -> bool | None:
        """Target outside the 90 % interval of the scoop run (None: no prediction)."""
        return outside_interval(self.target, self.predicted_fill, self.predicted_var)


class _Abort(Exception):
    """Internal: the trial is aborted (the fault is already logged)."""


@dataclass
class _Trial:
    """Internal: the state of the trial in progress (its log id, the controller deciding now,
    the one that chose the scoop, counts, the length dragged (m), the fill, the faults)."""

    controller: Controller | None
    chosen_by: str
    t_start: float
    tid: int
    faults: list[str] = field(default_factory=list)
    degraded: bool = False
    drags: int = 0
    decisions: int = 0
    dragged: float = 0.0
    fill: float | None = None
    predicted: tuple[float | None, float | None] = (None, None)


StepHook = Callable[[int, int, str], None]


class DigLoop:
    """Runs trials on ``robot`` and ``camera`` (connected), deciding with ``controller`` and
    logging to ``store``: :meth:`run_trial` (decided trials; ``controller`` ``None``: a loop that
    runs only :meth:`run_exploration`, the random-exploration trials of training data).

    ``fallback``: ``"stop"`` or ``"heuristic"`` (see the module docstring). ``prepare_trial``:
    called with each plan before its trial (the simulator resets its world there; on the rig it
    may wait for the operator). ``on_step(trial_id, index, kind)``: called after each step is
    committed. ``run_config``: extra JSON stored in every trial's config (the command line);
    ``run_seed``: the seed recorded in the data-set manifest; ``dataset``: that manifest
    (default the rig's, :meth:`RigSpec.manifest`; an exploration collection passes
    :func:`~bucketfill.core.exploration.collection_manifest`). ``start_pose``: where the bucket
    goes (``robot.move_to``) at the start of every trial, its cutting edge on the soil surface
    (the real rig; the simulator's reset puts the bucket at its start pose itself).
    """

    def __init__(
        self,
        robot: Robot,
        camera: Camera,
        store: TrialStore,
        controller: Controller | None,
        rig: RigSpec,
        *,
        fallback: str = "stop",
        settings: LoopSettings | None = None,
        prepare_trial: Callable[[TrialPlan], None] | None = None,
        on_step: StepHook | None = None,
        run_config: dict[str, Any] | None = None,
        run_seed: int | None = None,
        start_pose: BucketPose | None = None,
        dataset: dict[str, Any] | None = None,
    ) -> None:
        if fallback not in FALLBACKS:
            raise InputError(f"fallback must be one of {FALLBACKS}, got {fallback!r}",
                             field="fallback")
        if not isinstance(rig, RigSpec):
            raise InputError("rig must be a RigSpec", field="rig")
        self.robot = robot
        self.camera = camera
        self.store = store
        self.primary = controller
        self.rig = rig
        self.fallback = fallback
        self.settings = settings or LoopSettings()
        self.prepare_trial = prepare_trial
        self.on_step = on_step
        self.run_config = dict(run_config or {})
        self.run_seed = run_seed
        self.dataset = dataset
        self.start_pose = None if start_pose is None else check_pose(start_pose, "start_pose")
        self._heuristic: HeuristicController | None = None
        if fallback == "heuristic":  # built now: a problem with it shows before the arm moves
            self._heuristic = HeuristicController(rig)
        self._service_failed = False

    # -- helpers ----------------------------------------------------------------------------

    def _fallback_controller(self) -> HeuristicController:
        if self._heuristic is None:
            self._heuristic = HeuristicController(self.rig)
        return self._heuristic

    def _step(self, tid: int, kind: str, t0: float, **kw: Any) -> None:
        idx = self.store.add_step(tid, kind, started_at=t0,
                                  duration_s=max(0.0, time.time() - t0), **kw)
        if self.on_step is not None:
            self.on_step(tid, idx, kind)

    def _service_back(self) -> bool:
        """After an earlier service failure: is the service ready again?"""
        client = getattr(self.primary, "client", None)
        if not isinstance(client, ServiceClient):
            return True
        try:
            client.probe(timeout_s=self.settings.reprobe_s)
        except ServiceError:
            return False
        return True

    def _config(self, plan: TrialPlan) -> dict[str, Any]:
        return {
            **self.run_config,
            "plan": {"target": plan.target, "depth": plan.depth, "seed": plan.seed},
            "controller": self.primary.name if self.primary is not None else None,
            "fallback": self.fallback,
            "robot": self.robot.name,
            "camera": self.camera.name,
            "settings": {k: getattr(self.settings, k) for k in
                         self.settings.__dataclass_fields__},
            "dataset": self.dataset if self.dataset is not None
            else self.rig.manifest(self.run_seed),
        }

    # -- one trial --------------------------------------------------------------------------

    def run_trial(self, plan: TrialPlan) -> TrialOutcome:
        """Run one trial (see the module docstring) and return its outcome.

        Faults of bucketfill's own kinds end the trial (logged, arm stopped) and come back in
        the outcome. Raises :class:`ServiceUnavailable` before starting when the service failed
        earlier, is still down and the fallback is ``"stop"``; anything else (a bug, Ctrl-C) is
        re-raised after the arm is stopped and the trial is logged as aborted."""
        if not isinstance(plan, TrialPlan):
            raise InputError("plan must be a TrialPlan", field="plan")
        self._check_depth(plan.depth)
        if self.primary is None:
            raise InputError("this loop has no controller: it runs exploration trials only",
                             field="controller")
        if self.prepare_trial is not None:
            self.prepare_trial(plan)
        trial = self._begin_trial(plan)

        def steps() -> float:
            self._tare_and_penetrate(trial, plan.depth)
            dec = self._drag_until_scoop(trial, plan)
            trial.predicted = (_number(dec.log.get("predicted_fill")),
                               _number(dec.log.get("predicted_var")))
            self._scoop(trial, dec.action)
            return self._weigh(trial)

        return self._outcome(trial, plan, self._run_guarded(trial, steps))

    def run_exploration(self, explore: ExplorationTrial,
                        target: float = EXPLORATION_TARGET) -> TrialOutcome:
        """Run one random-exploration trial (:func:`bucketfill.core.exploration.run_exploration`,
        the procedure ``bucketfill sim collect`` runs too), each step committed to the store as
        it completes, its faults handled as in :meth:`run_trial`. ``prepare_trial`` gets a plan
        whose seed is the trial's world seed; the log records ``target`` (nominal: an
        exploration trial has none) and the drawn trial under the config's ``plan``."""
        if not isinstance(explore, ExplorationTrial):
            raise InputError("explore must be an ExplorationTrial", field="explore")
        self._check_depth(explore.depth)
        plan = TrialPlan(target=target, depth=explore.depth, seed=explore.world_seed)
        if self.prepare_trial is not None:
            self.prepare_trial(plan)
        config = {**self._config(plan), "controller": EXPLORATION_CONTROLLER,
                  "plan": {"target": plan.target, **exploration_config(explore)}}
        trial = _Trial(controller=None, chosen_by=EXPLORATION_CONTROLLER, t_start=time.monotonic(),
                       tid=self.store.begin_trial(config=config, target=plan.target,
                                                  model_name=None, model_version=None))

        def report(kind: str, t0: float, **kw: Any) -> None:
            if kind == "drag":
                trial.drags += 1
            self._step(trial.tid, kind, t0, **kw)

        def steps() -> float:
            rec = run_exploration(self.robot, self.camera, self.rig, explore,
                                  start_pose=self.start_pose,
                                  scoop_samples=self.settings.scoop_samples,
                                  scoop_duration_s=self.settings.scoop_duration_s,
                                  on_step=report)
            return max(0.0, rec.fill_factor)

        return self._outcome(trial, plan, self._run_guarded(trial, steps))

    # -- the named steps of a trial ---------------------------------------------------------

    def _check_depth(self, depth: float) -> None:
        lo, hi = self.rig.depth_range
        if not lo <= depth <= hi:
            raise InputError(f"penetration depth {depth} m outside [{lo}, {hi}] m",
                             field="depth")

    def _begin_trial(self, plan: TrialPlan) -> _Trial:
        """Choose the controller (the service again once it is back after a failure, else the
        fallback), then open the trial in the store with the faults found so far."""
        assert self.primary is not None
        controller: Controller = self.primary
        faults: list[str] = []
        degraded = False
        if self._service_failed and isinstance(self.primary, ServiceController):
            if self._service_back():
                self._service_failed = False
            elif self.fallback == "heuristic":
                controller = self._fallback_controller()
                degraded = True
                faults.append("service still unavailable at the start of the trial: "
                              "heuristic fallback from the start")
            else:
                raise ServiceUnavailable("the service is still unavailable; fallback 'stop' "
                                         "ends the run")
        controller.begin_trial(plan)
        t_start = time.monotonic()
        tid = self.store.begin_trial(config=self._config(plan), target=plan.target,
                                     model_name=self.primary.model_name,
                                     model_version=self.primary.model_version)
        for f in faults:
            self.store.add_fault(tid, f)
        return _Trial(controller=controller, chosen_by=controller.name, t_start=t_start, tid=tid,
                      faults=faults, degraded=degraded)

    def _tare_and_penetrate(self, trial: _Trial, depth: float) -> None:
        """Go to the start pose (a real arm), tare the empty bucket, penetrate to ``depth``."""
        t0 = time.time()
        if self.start_pose is not None:
            self.robot.move_to(self.start_pose)
        self.robot.tare()
        self._step(trial.tid, "weigh", t0, data={"phase": "tare",
                                                 "pose": self.robot.bucket_pose().as_array()})
        t0 = time.time()
        self.robot.penetrate(depth)
        self._step(trial.tid, "penetrate", t0, action=[depth],
                   data={"pose": self.robot.bucket_pose().as_array()})

    def _drag_until_scoop(self, trial: _Trial, plan: TrialPlan) -> Decision:
        """Observe → decide → drag one step, until the controller scoops or the stroke is
        spent; returns the decision to scoop with."""
        while True:
            dm = self._observe(trial)
            remaining = max(0.0, self.rig.stroke - trial.dragged)
            spent = remaining < self.rig.drag_step - self.settings.stroke_tolerance
            t0 = time.time()
            dec = self._decide(trial, plan, dm, remaining, spent)
            trial.decisions += 1
            self._step(trial.tid, "decide", t0, decision={**dec.log, "remaining_stroke": remaining,
                                                          "spent": spent})
            if dec.decision == "scoop" or spent:
                assert trial.controller is not None
                trial.chosen_by = trial.controller.name
                return dec
            self._drag(trial, min(float(dec.drag_step), remaining), dec.drag_step)

    def _observe(self, trial: _Trial) -> np.ndarray:
        """Capture, and the depth map at the bucket pose (logged)."""
        t0 = time.time()
        capture = self.camera.capture()
        pose = self.robot.bucket_pose()
        dm = depth_map(capture.points, pose, self.rig.spec)
        self._step(trial.tid, "observe", t0, depth_map=dm,
                   data={"pose": pose.as_array(), "points": len(capture.points)})
        return dm

    def _decide(self, trial: _Trial, plan: TrialPlan, dm: np.ndarray, remaining: float,
                spent: bool) -> Decision:
        """Ask the trial's controller (the scoop when the stroke is spent); a service failure
        stops the arm and either aborts the trial (fallback ``"stop"``) or asks again with the
        heuristic (``"heuristic"``, the trial is then degraded)."""
        while True:
            assert trial.controller is not None
            try:
                arm = ArmState(depth=plan.depth, dragged=trial.dragged)
                return (trial.controller.scoop(dm, plan.target, arm=arm) if spent else
                        trial.controller.decide(dm, plan.target, remaining, arm=arm))
            except ServiceError as err:
                self.robot.stop()
                self._service_failed = True
                msg = f"service failed ({type(err).__name__}): {err.message}"
                trial.faults.append(msg)
                if self.fallback == "stop":
                    self.store.add_fault(trial.tid, f"{msg}; fallback stop: arm stopped, "
                                         "trial aborted")
                    raise _Abort(msg) from None
                self.store.add_fault(trial.tid, f"{msg}; fallback heuristic: arm stopped, "
                                     "trial finished by the heuristic")
                trial.controller = self._fallback_controller()
                trial.degraded = True

    def _drag(self, trial: _Trial, step: float, asked: Any) -> None:
        """Drag one step of ``step`` m (the controller's step, cut to the remaining stroke)."""
        if not step > 0:
            raise InputError(f"controller asked for a drag of {asked!r} m", field="drag_step")
        t0 = time.time()
        self.robot.drag(step)
        trial.dragged += step
        trial.drags += 1
        self._step(trial.tid, "drag", t0, action=[step])

    def _scoop(self, trial: _Trial, action: Any) -> None:
        """Scoop with ``action`` (inside the rig's box) from the current pose."""
        u = self._in_box(action)
        t0 = time.time()
        pose = self.robot.bucket_pose()
        traj = scoop_trajectory(u, (pose.x, pose.z), pose.theta, self.rig.theta_end,
                                n=self.settings.scoop_samples)
        report = self.robot.scoop(traj, self.settings.scoop_duration_s)
        self._step(trial.tid, "scoop", t0, action=u,
                   data={"samples": report.samples, "clamped": report.clamped,
                         "duration_s": report.duration_s, "elapsed_s": report.elapsed_s,
                         "controller": trial.chosen_by})

    def _weigh(self, trial: _Trial) -> float:
        """The final weighing (logged unclipped); returns the fill factor clipped at 0."""
        t0 = time.time()
        mass = float(self.robot.weigh())
        raw_fill = fill_factor_of(mass, self.rig)
        self._step(trial.tid, "weigh", t0, data={"phase": "final", "mass_kg": mass,
                                                 "fill_factor": raw_fill})
        return max(0.0, raw_fill)

    def _run_guarded(self, trial: _Trial, steps: Callable[[], float]) -> str:
        """Run ``steps`` (they return the fill) and end the trial in the store: ``ok`` or
        ``degraded``; on a fault of bucketfill's own kinds ``aborted`` (arm stopped, fault
        logged); anything else is re-raised after the arm is stopped and the trial logged as
        aborted. Returns the status; the fill is left in ``trial.fill``."""
        finished = False
        try:
            trial.fill = steps()
            status = "degraded" if trial.degraded else "ok"
            self.store.end_trial(trial.tid, status, fill_factor=trial.fill)
            finished = True
        except _Abort:
            status = "aborted"
        except BucketfillError as err:
            status = "aborted"
            msg = f"{type(err).__name__}: {err.message}"
            trial.faults.append(msg)
            self._safe_stop()
            self.store.add_fault(trial.tid, f"{msg}; arm stopped, trial aborted")
        except BaseException as err:
            self._safe_stop()
            try:
                self.store.end_trial(trial.tid, "aborted",
                                     faults=[f"interrupted: {type(err).__name__}: {err}"[:500]])
            finally:
                finished = True
            raise
        finally:
            if not finished:
                self._safe_stop()
                self.store.end_trial(trial.tid, "aborted")
        return status

    def _outcome(self, trial: _Trial, plan: TrialPlan, status: str) -> TrialOutcome:
        return TrialOutcome(trial_id=trial.tid, target=plan.target, status=status,
                            fill_factor=trial.fill if status != "aborted" else None,
                            drags=trial.drags, decisions=trial.decisions,
                            controller=trial.chosen_by, faults=trial.faults,
                            elapsed_s=time.monotonic() - trial.t_start, depth=plan.depth,
                            predicted_fill=trial.predicted[0],
                            predicted_var=trial.predicted[1])

    def _safe_stop(self) -> None:
        try:
            self.robot.stop()
        except Exception:  # stop is best effort on a failed arm; the fault is logged already
            pass

    def _in_box(self, action: Any) -> np.ndarray:
        u = np.asarray(action, dtype=float).reshape(-1)
        box = self.rig.scoop_box_array
        tol = self.settings.box_tolerance
        if u.shape != (3,) or not np.all(np.isfinite(u)) or np.any(u < box[:, 0] - tol) \
                or np.any(u > box[:, 1] + tol):
            raise InputError(f"scoop action {u.tolist()} is outside the rig's box "
                             f"{box.tolist()}", field="action")
        return np.clip(u, box[:, 0], box[:, 1])

    # -- a run ------------------------------------------------------------------------------

    def run(self, plans: Sequence[TrialPlan], *, progress: bool = False,
            desc: str = "trials",
            on_trial: Callable[[TrialPlan, TrialOutcome], None] | None = None
            ) -> list[TrialOutcome]:
        """Run ``plans`` in order; stop after an aborted trial (the arm or the service needs
        attention). ``progress`` shows a tqdm bar on stderr; ``on_trial(plan, outcome)`` is
        called after each trial, before the next one starts (while the rig still holds that
        trial's bucket)."""
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(plans), unit="trial", desc=desc)
        out: list[TrialOutcome] = []
        try:
            for plan in plans:
                try:
                    outcome = self.run_trial(plan)
                except ServiceUnavailable:
                    break
                out.append(outcome)
                if on_trial is not None:
                    on_trial(plan, outcome)
                if bar is not None:
                    bar.update(1)
                    if outcome.fill_factor is not None:
                        bar.set_postfix(fill=f"{outcome.fill_factor:.3f}", status=outcome.status)
                if outcome.status == "aborted":
                    break
        finally:
            if bar is not None:
                bar.close()
        return out


# ---------------------------------------------------------------------------------------------
# Summary


def _number(v: Any) -> float | None:
    """A logged number as a float (None when absent or not a finite number)."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


def _count_foreseen(group: Sequence[TrialOutcome]) -> int | None:
    """How many finished trials of ``group`` the model expected to miss (None: none of them
    had a prediction)."""
    seen = [o.foreseen_miss() for o in group if o.fill_factor is not None]
    judged = [s for s in seen if s is not None]
    return sum(judged) if judged else None


def summary_rows(outcomes: Sequence[TrialOutcome]) -> list[dict[str, Any]]:
    """One row per target: trials, ok/degraded/aborted counts, mean / std / RMSE of the fill
    factor against the target (fractions), mean drag steps and decisions, faults, and
    ``foreseen``: the finished trials whose model expected to miss
    (:meth:`TrialOutcome.foreseen_miss`; None when none of them had a prediction)."""
    rows = []
    for target in sorted({o.target for o in outcomes}):
        group = [o for o in outcomes if o.target == target]
        fills = np.array([o.fill_factor for o in group if o.fill_factor is not None], dtype=float)
        rows.append({
            "target": target,
            "trials": len(group),
            "ok": sum(o.status == "ok" for o in group),
            "degraded": sum(o.status == "degraded" for o in group),
            "aborted": sum(o.status == "aborted" for o in group),
            "mean": float(fills.mean()) if fills.size else math.nan,
            "std": float(fills.std(ddof=1)) if fills.size > 1 else math.nan,
            "rmse": float(np.sqrt(np.mean((fills - target) ** 2))) if fills.size else math.nan,
            "drags": float(np.mean([o.drags for o in group])) if group else math.nan,
            "decisions": float(np.mean([o.decisions for o in group])) if group else math.nan,
            "faults": sum(len(o.faults) for o in group),
            "foreseen": _count_foreseen(group),
        })
    return rows


def summary_table(outcomes: Sequence[TrialOutcome]) -> str:
    """The end-of-run table (text): fill achieved against target, decisions, faults, the
    trials the model expected to miss (``forsn``; listed below the table with what it
    expected)."""
    head = (f"{'target':>6} {'trials':>6} {'ok':>4} {'degr':>4} {'abort':>5} {'mean fill':>9} "
            f"{'std':>7} {'RMSE':>7} {'drags':>6} {'decis.':>6} {'faults':>6} {'forsn':>5}")
    lines = [head, "-" * len(head)]

    def num(v: float, width: int, digits: int) -> str:
        """A number, or ``-`` where there is none (no fill; one fill has no spread)."""
        return f"{'-':>{width}}" if not math.isfinite(v) else f"{v:{width}.{digits}f}"

    for r in summary_rows(outcomes):
        lines.append(
            f"{r['target']:6.3f} {r['trials']:6d} {r['ok']:4d} {r['degraded']:4d} "
            f"{r['aborted']:5d} {num(r['mean'], 9, 3)} {num(r['std'], 7, 3)} "
            f"{num(r['rmse'], 7, 3)} {num(r['drags'], 6, 1)} {num(r['decisions'], 6, 1)} "
            f"{r['faults']:6d} {'-' if r['foreseen'] is None else r['foreseen']:>5}")
    faults = [f"  trial {o.trial_id}: {f}" for o in outcomes for f in o.faults]
    if faults:
        lines += ["faults:", *faults]
    seen = [o for o in outcomes if o.fill_factor is not None and o.foreseen_miss()]
    if seen:
        lines.append("foreseen misses (the target outside the model's 90 % interval of the scoop "
                     "it ran: out of reach from that state):")
        for o in seen:
            assert o.predicted_fill is not None and o.predicted_var is not None
            half = Z90 * math.sqrt(o.predicted_var)
            side = "above" if o.target > o.predicted_fill else "below"
            lines.append(f"  trial {o.trial_id}: target {o.target:.3f} at {1000 * o.depth:.1f} mm"
                         f", expected {o.predicted_fill:.3f} [{o.predicted_fill - half:.3f}, "
                         f"{o.predicted_fill + half:.3f}] after {o.drags} drags, got "
                         f"{o.fill_factor:.3f}: the target lies {side} what the model expects "
                         f"from that state")
    return "\n".join(lines)
