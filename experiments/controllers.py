"""In-process controllers for the dig loop (:mod:`bucketfill.client.loop`) in experiments.

:class:`BundleController` drives :class:`~bucketfill.client.loop.DigLoop` from a loaded
:class:`~bucketfill.models.bundleset.ControllerBundle` directly (no HTTP service): the same
decisions the service sells — encode the depth map, ``decide_transition`` (scoop now or drag one
step), ``optimise_scoop`` when the stroke is spent. :class:`RecordingController` wraps any
controller and keeps every decision's log per trial, for the experiment's analysis.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from bucketfill.client.loop import ArmState, Controller, Decision, TrialPlan
from bucketfill.core.decision import decision_log, drag_option
from bucketfill.core.errors import InputError
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.models.control import ScoopResult


def _scoop_log(r: ScoopResult) -> dict[str, Any]:
    return {"action": r.action, "predicted_fill": r.mean, "predicted_var": r.var,
            "scoop_cost": r.cost, "status": r.status, "iterations": r.iterations}


def _arm(arm: ArmState | None) -> dict[str, float]:
    return {} if arm is None else {"depth": arm.depth, "dragged": arm.dragged}


INTERVAL = 0.9
"""Probability of the central predictive interval logged with each scoop."""


def _scoop_prediction(bundle: ControllerBundle, s: np.ndarray, action: Any,
                      arm: ArmState | None) -> dict[str, Any]:
    """What the fill model says of the scoop ``action`` from state ``s`` (1, n_s), for the
    log: ``interval_90``, its exact central ``INTERVAL`` predictive interval [lower, upper],
    and ``noise_var``, its expected noise variance E[exp(g)] (the world's scatter of that
    scoop as the model sees it, without the epistemic part)."""
    pred = bundle.predict_fill(s, np.asarray(action, dtype=float)[None], **_arm(arm))
    lo, hi = pred.interval(INTERVAL)
    return {"interval_90": [float(lo[0]), float(hi[0])],
            "noise_var": float(np.exp(pred.mu[0] + 0.5 * pred.s2[0]))}


class BundleController:
    """A :class:`~bucketfill.client.loop.Controller` over a loaded bundle set, in process.

    ``name`` is the controller's name in logs (``"vhgpr"``, ``"homoscedastic"``); ``samples``
    the importance samples per drag option (None: the bundle's settings).
    """

    def __init__(self, bundle: ControllerBundle, *, name: str | None = None,
                 samples: int | None = None) -> None:
        if not isinstance(bundle, ControllerBundle):
            raise InputError("bundle must be a ControllerBundle", field="bundle")
        if samples is not None and (isinstance(samples, bool) or not isinstance(samples, int)
                                    or samples < 1):
            raise InputError(f"samples must be a positive integer, got {samples!r}",
                             field="samples")
        self.bundle = bundle
        self.name = name or bundle.model_kind
        self.model_name: str | None = bundle.name
        self.model_version: str | None = bundle.version
        self.samples = samples

    def begin_trial(self, plan: TrialPlan) -> None:
        return None

    def _state(self, depth_map: np.ndarray) -> np.ndarray:
        return self.bundle.encode(np.asarray(depth_map, dtype=float)[None])

    def decide(self, depth_map: np.ndarray, target: float, remaining_stroke: float, *,
               arm: ArmState | None = None) -> Decision:
        t0 = time.perf_counter()
        s = self._state(depth_map)
        d = self.bundle.decide_transition(s, target, remaining_stroke, k=self.samples,
                                          **_arm(arm))
        log = decision_log(controller=self.name, decision=d.decision, **_scoop_log(d.scoop),
                           drag_options=[drag_option(o.length, o.cost, o.stderr, o.ess)
                                         for o in d.drag_options],
                           model_version=self.model_version, soil_state=s[0].tolist(),
                           latency_s=time.perf_counter() - t0)
        if d.decision == "scoop":
            log.update(_scoop_prediction(self.bundle, s, d.scoop.action, arm))
        return Decision(d.decision, np.asarray(d.scoop.action, dtype=float), d.drag_step, log)

    def scoop(self, depth_map: np.ndarray, target: float, *,
              arm: ArmState | None = None) -> Decision:
        t0 = time.perf_counter()
        s = self._state(depth_map)
        r = self.bundle.optimise_scoop(s, target, **_arm(arm))[0]
        log = decision_log(controller=self.name, decision="scoop", **_scoop_log(r),
                           model_version=self.model_version, soil_state=s[0].tolist(),
                           latency_s=time.perf_counter() - t0,
                           **_scoop_prediction(self.bundle, s, r.action, arm))
        return Decision("scoop", np.asarray(r.action, dtype=float), 0.0, log)


class RecordingController:
    """Wraps a controller and records each decision's log (``trials[-1]`` is the current
    trial's list)."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.name = inner.name
        self.trials: list[list[dict[str, Any]]] = []

    @property
    def model_name(self) -> str | None:
        return self.inner.model_name

    @property
    def model_version(self) -> str | None:
        return self.inner.model_version

    def begin_trial(self, plan: TrialPlan) -> None:
        self.trials.append([])
        self.inner.begin_trial(plan)

    def _keep(self, d: Decision) -> Decision:
        if not self.trials:
            self.trials.append([])
        self.trials[-1].append(dict(d.log))
        return d

    def decide(self, depth_map: np.ndarray, target: float, remaining_stroke: float, *,
               arm: ArmState | None = None) -> Decision:
        return self._keep(self.inner.decide(depth_map, target, remaining_stroke, arm=arm))

    def scoop(self, depth_map: np.ndarray, target: float, *,
              arm: ArmState | None = None) -> Decision:
        return self._keep(self.inner.scoop(depth_map, target, arm=arm))


def check_exploration(action_sd: Any, extra_drag: Any,
                      names: tuple[str, str] = ("action_sd", "extra_drag")
                      ) -> tuple[float, float]:
    """The exploration settings of :class:`ExploringController` as floats; raises
    :class:`InputError` (naming the field as ``names`` call them) unless each is a number in
    [0, 1]."""
    for field, v in zip(names, (action_sd, extra_drag), strict=True):
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise InputError(f"{field} must be a number in [0, 1], got {v!r}", field=field)
    return float(action_sd), float(extra_drag)


class ExploringController(BundleController):
    """A :class:`BundleController` that explores about its own choices, for collecting training
    data in the loop (the flywheel's collection rounds; never for evaluation).

    Where the controller would scoop, with probability ``extra_drag`` it drags one more step
    instead (while stroke remains), and the scoop it runs is its optimum plus a Gaussian step of
    ``action_sd`` times the scoop box's width per coordinate, clipped to the box. The logged
    prediction (``predicted_fill``, ``predicted_var``, ``interval_90``) is the fill model's for
    the action actually run; the optimum is kept as ``optimum_action`` and the reason as
    ``explored`` (``"action"`` or ``"drag"``). The draws are seeded by each trial's seed, so an
    episode explores alike whenever it is rerun. Both 0: the plain controller.
    """

    def __init__(self, bundle: ControllerBundle, *, action_sd: float = 0.0,
                 extra_drag: float = 0.0, name: str | None = None,
                 samples: int | None = None) -> None:
        super().__init__(bundle, name=name, samples=samples)
        self.action_sd, self.extra_drag = check_exploration(action_sd, extra_drag)
        self._rng = np.random.default_rng(0)

    def begin_trial(self, plan: TrialPlan) -> None:
        self._rng = np.random.default_rng(np.random.SeedSequence([int(plan.seed), 0xE8]))

    def _explore(self, d: Decision, arm: ArmState | None) -> Decision:
        if self.action_sd == 0.0:
            return d
        box = np.asarray(self.bundle.action_bounds, dtype=float)
        lo, hi = box[:, 0], box[:, 1]
        u = np.clip(d.action + self.action_sd * (hi - lo) * self._rng.standard_normal(lo.size),
                    lo, hi)
        s = np.asarray(d.log["soil_state"], dtype=float)[None]  # as the decision encoded it
        pred = self.bundle.predict_fill(s, u[None], **_arm(arm))
        log = {**d.log, "optimum_action": d.log["action"], "action": u.tolist(),
               "predicted_fill": float(pred.mean[0]), "predicted_var": float(pred.var[0]),
               **_scoop_prediction(self.bundle, s, u, arm), "explored": "action"}
        return Decision("scoop", u, d.drag_step, log)

    def decide(self, depth_map: np.ndarray, target: float, remaining_stroke: float, *,
               arm: ArmState | None = None) -> Decision:
        d = super().decide(depth_map, target, remaining_stroke, arm=arm)
        if d.decision != "scoop":
            return d
        # drawn at every scoop decision, so that the action draws do not depend on extra_drag
        more = self._rng.random() < self.extra_drag
        if more:  # decide is asked only while a step of stroke remains (DigLoop)
            log = {**d.log, "decision": "drag", "explored": "drag"}
            return Decision("drag", d.action, self.bundle.drag_step, log)
        return self._explore(d, arm)

    def scoop(self, depth_map: np.ndarray, target: float, *,
              arm: ArmState | None = None) -> Decision:
        return self._explore(super().scoop(depth_map, target, arm=arm), arm)
