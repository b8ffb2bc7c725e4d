"""The dig loop on the simulated rig: steps logged, fallbacks, faults, the arm always stopped.

The controllers here are the real local ones (the volume-swept heuristic; the exploration trial
of training data) and the service controller pointed at a port nobody listens on (the service
is down). The loop against the real service under uvicorn is in tests/e2e/.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bucketfill.client.loop import (
    Decision,
    DigLoop,
    HeuristicController,
    LoopSettings,
    ServiceController,
    TrialOutcome,
    TrialPlan,
    make_plans,
    summary_rows,
    summary_table,
)
from bucketfill.client.service_client import ServiceClient, ServiceClientSettings
from bucketfill.client.store import TrialStore
from bucketfill.core.errors import DeviceError, InputError
from bucketfill.core.exploration import ExplorationSettings, ExplorationTrial, plan_exploration
from bucketfill.core.trials import TrialDataset
from bucketfill.sim.devices import SimDepthCamera, SimRig, SimRobot


class Rig:
    """A connected sim robot and camera on one rig, a log and the rig spec."""

    def __init__(self, tmp: Path, robot_cls: type[SimRobot] = SimRobot) -> None:
        self.sim = SimRig(seed=0)
        self.robot = robot_cls(rig=self.sim)
        self.camera = SimDepthCamera(rig=self.sim)
        self.robot.connect()
        self.camera.connect()
        self.spec = self.sim.rig_spec()
        self.store = TrialStore(tmp / "log.sqlite")

    def loop(self, controller: Any, **kw: Any) -> DigLoop:
        return DigLoop(self.robot, self.camera, self.store, controller, self.spec,
                       prepare_trial=lambda plan: self.sim.reset(plan.seed) and None, **kw)


@pytest.fixture()
def rig(tmp_path: Path) -> Rig:
    return Rig(tmp_path)


def _dead_service() -> ServiceClient:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = ServiceClientSettings(connect_timeout_s=0.5, deadline_s=1.0, retries=1,
                                     backoff_s=0.01, probe_timeout_s=0.5)
    return ServiceClient(f"http://127.0.0.1:{port}", settings=settings)


class AlwaysDrag:
    """A controller that always asks to drag one step (the loop must cap it at the stroke)."""

    name = "always-drag"
    model_name = None
    model_version = None

    def __init__(self, action: np.ndarray, step: float = 0.03) -> None:
        self.action = action
        self.step = step
        self.scoops = 0

    def begin_trial(self, plan: TrialPlan) -> None:
        return None

    def decide(self, depth_map: np.ndarray, target: float, remaining: float,
               **_: object) -> Decision:
        return Decision("drag", self.action, self.step, {"controller": self.name})

    def scoop(self, depth_map: np.ndarray, target: float, **_: object) -> Decision:
        self.scoops += 1
        return Decision("scoop", self.action, 0.0, {"controller": self.name})


def test_heuristic_trial_logs_every_step_in_order_and_the_measured_fill(rig: Rig) -> None:
    out = rig.loop(HeuristicController(rig.spec)).run_trial(TrialPlan(0.65, 0.03, seed=5))
    assert out.status == "ok" and out.faults == []
    kinds = [s.kind for s in rig.store.steps(out.trial_id)]
    assert kinds[:2] == ["weigh", "penetrate"]
    assert kinds[-2:] == ["scoop", "weigh"]
    middle = kinds[2:-2]
    assert middle == ["observe", "decide", "drag"] * out.drags + ["observe", "decide"]
    row = rig.store.trial(out.trial_id)
    assert row.status == "ok" and row.fill_factor == pytest.approx(out.fill_factor)
    # the weighing through the force sensor matches the world's fill within sensor noise
    assert out.fill_factor == pytest.approx(rig.sim.world.fill_factor(), abs=0.01)


def test_the_observe_step_holds_the_depth_map_of_the_spec_grid(rig: Rig) -> None:
    out = rig.loop(HeuristicController(rig.spec)).run_trial(TrialPlan(0.65, 0.03, seed=5))
    observed = [s for s in rig.store.steps(out.trial_id) if s.kind == "observe"]
    assert observed and all(s.depth_map is not None and s.depth_map.shape == (24, 32)
                            for s in observed)
    decide = [s for s in rig.store.steps(out.trial_id) if s.kind == "decide"][-1]
    assert decide.decision is not None and decide.decision["controller"] == "heuristic"


def _explore(rig: Rig, n: int, seed: int, max_steps: int | None = None
             ) -> list[ExplorationTrial]:
    settings = ExplorationSettings(depth_range=(0.01, 0.04), max_steps=max_steps)
    return [plan_exploration(i, seed, rig.spec, settings) for i in range(n)]


def test_an_exploration_trial_logs_its_steps_and_runs_exactly_its_drawn_trial(rig: Rig) -> None:
    trial = _explore(rig, 3, seed=11)[2]
    out = rig.loop(None).run_exploration(trial)
    assert out.status == "ok" and out.drags == trial.steps and out.decisions == 0
    steps = rig.store.steps(out.trial_id)
    assert [s.kind for s in steps] == (["weigh", "penetrate", "observe"]
                                       + ["drag", "observe"] * trial.steps + ["scoop", "weigh"])
    assert next(s for s in steps if s.kind == "scoop").action == trial.action.tolist()
    assert rig.sim.seed == trial.world_seed  # the world of the drawn trial
    assert [m for m in rig.sim.motions if m[0] == "penetrate"] == [("penetrate", trial.depth)]
    assert next(m for m in rig.sim.motions if m[0] == "scoop")[1] == trial.action.tolist()
    row = rig.store.trial(out.trial_id)
    assert row.config["controller"] == "random" and row.config["plan"]["seed"] == trial.seed
    final = steps[-1].data or {}
    assert final["fill_factor"] == pytest.approx(final["mass_kg"] / rig.spec.mass_per_fill)
    assert out.fill_factor == pytest.approx(rig.sim.world.fill_factor(), abs=0.01)


def test_a_loop_without_a_controller_runs_no_decided_trial(rig: Rig) -> None:
    with pytest.raises(InputError, match="no controller"):
        rig.loop(None).run_trial(TrialPlan(0.5, 0.02))
    assert rig.sim.motions == [] and rig.store.trials() == []


def test_a_controller_that_never_scoops_is_capped_at_the_stroke(rig: Rig) -> None:
    ctrl = AlwaysDrag(np.array([0.01, 0.02, 0.02]))
    out = rig.loop(ctrl).run_trial(TrialPlan(0.65, 0.02, seed=3))
    assert out.status == "ok"
    assert out.drags == rig.spec.max_drag_steps
    assert ctrl.scoops == 1
    assert rig.sim.world.remaining_stroke() < rig.spec.drag_step


def test_service_down_with_heuristic_fallback_finishes_degraded_and_stops_the_arm(
        rig: Rig) -> None:
    client = _dead_service()
    loop = rig.loop(ServiceController(client), fallback="heuristic",
                    settings=LoopSettings(reprobe_s=0.3))
    out = loop.run_trial(TrialPlan(0.65, 0.03, seed=2))
    assert out.status == "degraded" and out.controller == "heuristic"
    assert out.fill_factor is not None and out.fill_factor > 0.1
    assert rig.robot.stop_calls >= 1
    row = rig.store.trial(out.trial_id)
    assert row.status == "degraded"
    assert any("service failed" in f and "heuristic" in f for f in row.faults)
    # the next trial starts degraded at once (the service is still down)
    second = loop.run_trial(TrialPlan(0.65, 0.03, seed=3))
    assert second.status == "degraded"
    assert any("still unavailable" in f for f in rig.store.trial(second.trial_id).faults)
    client.close()


def test_service_down_with_stop_fallback_aborts_before_the_scoop_and_ends_the_run(
        rig: Rig) -> None:
    client = _dead_service()
    loop = rig.loop(ServiceController(client), fallback="stop")
    outcomes = loop.run([TrialPlan(0.65, 0.03, seed=2), TrialPlan(0.65, 0.03, seed=3)])
    assert [o.status for o in outcomes] == ["aborted"]
    assert rig.robot.stop_calls >= 1
    kinds = [s.kind for s in rig.store.steps(outcomes[0].trial_id)]
    assert "scoop" not in kinds and "decide" not in kinds
    assert [m[0] for m in rig.sim.motions] == ["penetrate"]
    row = rig.store.trial(outcomes[0].trial_id)
    assert row.status == "aborted" and any("fallback stop" in f for f in row.faults)
    assert len(rig.store.trials()) == 1
    client.close()


def test_run_calls_on_trial_after_each_trial_while_the_rig_holds_its_bucket(rig: Rig) -> None:
    loop = rig.loop(HeuristicController(rig.spec))
    plans = [TrialPlan(0.4, 0.02, seed=5), TrialPlan(0.65, 0.03, seed=6)]
    seen: list[tuple[TrialPlan, TrialOutcome, float]] = []
    outcomes = loop.run(plans, on_trial=lambda plan, outcome: seen.append(
        (plan, outcome, rig.sim.world.fill_factor())))
    assert [p for p, _, _ in seen] == plans
    assert [o for _, o, _ in seen] == outcomes
    for _, o, held in seen:  # the hook sees that trial's bucket, not the next one's
        assert o.fill_factor == pytest.approx(held, abs=0.02)


def test_run_stops_calling_on_trial_after_an_aborted_trial(rig: Rig) -> None:
    client = _dead_service()
    loop = rig.loop(ServiceController(client), fallback="stop")
    seen: list[str] = []
    loop.run([TrialPlan(0.65, 0.03, seed=2), TrialPlan(0.65, 0.03, seed=3)],
             on_trial=lambda plan, outcome: seen.append(outcome.status))
    assert seen == ["aborted"]
    client.close()


class FailingDrag(SimRobot):
    """A sim arm whose second drag faults (as a protective stop would)."""

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.drags = 0

    def drag(self, length: float) -> None:
        self.drags += 1
        if self.drags == 2:
            raise DeviceError("sim: protective stop during drag")
        super().drag(length)


def test_a_robot_fault_stops_the_arm_aborts_the_trial_and_ends_the_run(tmp_path: Path) -> None:
    r = Rig(tmp_path, robot_cls=FailingDrag)
    ctrl = AlwaysDrag(np.array([0.01, 0.02, 0.02]))
    outcomes = r.loop(ctrl).run([TrialPlan(0.65, 0.03, seed=1), TrialPlan(0.65, 0.03, seed=2)])
    assert [o.status for o in outcomes] == ["aborted"]
    assert r.robot.stop_calls >= 1
    row = r.store.trial(outcomes[0].trial_id)
    assert row.status == "aborted" and any("protective stop" in f for f in row.faults)
    assert [s.kind for s in r.store.steps(row.id)].count("drag") == 1


class InterruptedCamera(SimDepthCamera):
    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.frames = 0

    def capture(self):  # type: ignore[no-untyped-def]
        self.frames += 1
        if self.frames == 3:
            raise KeyboardInterrupt
        return super().capture()


def test_an_interrupt_stops_the_arm_logs_the_trial_aborted_and_propagates(rig: Rig) -> None:
    rig.camera = InterruptedCamera(rig=rig.sim)
    rig.camera.connect()
    loop = rig.loop(AlwaysDrag(np.zeros(3)))
    with pytest.raises(KeyboardInterrupt):
        loop.run_trial(TrialPlan(0.65, 0.03, seed=1))
    (row,) = rig.store.trials()
    assert row.status == "aborted" and any("interrupted" in f for f in row.faults)
    assert rig.robot.stop_calls >= 1
    assert [s.kind for s in rig.store.steps(row.id)].count("drag") == 2


def test_an_action_outside_the_box_is_refused_without_scooping(rig: Rig) -> None:
    out = rig.loop(AlwaysDrag(np.array([0.5, 0.0, 0.0]))).run_trial(TrialPlan(0.65, 0.03))
    assert out.status == "aborted"
    assert any("outside the rig's box" in f for f in out.faults)
    assert "scoop" not in [m[0] for m in rig.sim.motions]
    assert rig.robot.stop_calls >= 1


def test_a_depth_outside_the_rig_range_is_refused_before_moving(rig: Rig) -> None:
    with pytest.raises(InputError, match="depth"):
        rig.loop(HeuristicController(rig.spec)).run_trial(TrialPlan(0.65, 0.5))
    assert rig.sim.motions == [] and rig.store.trials() == []


def test_export_writes_the_trials_as_a_data_set_that_training_reads(rig: Rig,
                                                                    tmp_path: Path) -> None:
    loop = rig.loop(None)
    trials = _explore(rig, 3, seed=7, max_steps=4)
    outcomes = [loop.run_exploration(t) for t in trials]
    res = rig.store.export(tmp_path / "data")
    assert (res.written, res.present, res.skipped) == (3, 0, [])
    ds = TrialDataset(tmp_path / "data")
    assert [r.trial_id for r in ds] == [o.trial_id for o in outcomes]
    for rec, o in zip(ds, outcomes, strict=True):
        steps = rig.store.steps(o.trial_id)
        assert rec.n_steps == o.drags
        maps = [s.depth_map for s in steps if s.kind == "observe"]
        np.testing.assert_allclose(rec.maps, np.stack(maps))
        assert rec.fill_factor == pytest.approx(o.fill_factor)
        assert rec.drag_depth == pytest.approx(o.depth)
    assert [r.seed for r in ds] == [t.seed for t in trials]
    assert [r.u.tolist() for r in ds] == [t.action.tolist() for t in trials]
    maps, U, y = ds.to_scoop_data()
    assert maps.shape == (3, 24, 32) and U.shape == (3, 3) and y.shape == (3,)
    assert ds.drag_step == rig.spec.drag_step
    again = rig.store.export(tmp_path / "data")
    assert (again.written, again.present) == (0, 3)


def test_export_skips_aborted_trials(rig: Rig, tmp_path: Path) -> None:
    rig.loop(None).run_exploration(_explore(rig, 1, seed=1, max_steps=2)[0])
    rig.loop(AlwaysDrag(np.array([0.5, 0.0, 0.0]))).run_trial(TrialPlan(0.5, 0.02, seed=2))
    res = rig.store.export(tmp_path / "data")
    assert res.written == 1 and len(TrialDataset(tmp_path / "data")) == 1


def test_export_of_a_log_without_finished_trials_raises_input_error(rig: Rig,
                                                                   tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no exportable trial"):
        rig.store.export(tmp_path / "data")
    assert not (tmp_path / "data").exists()


def test_make_plans_fixed_and_random_depths(rig: Rig) -> None:
    fixed = make_plans(rig.spec, 0.4, 3, depth=0.02, seed=1)
    assert [p.depth for p in fixed] == [0.02] * 3 and len({p.seed for p in fixed}) == 3
    rand = make_plans(rig.spec, 0.4, 50, depth_range=(0.01, 0.03), seed=1)
    depths = np.array([p.depth for p in rand])
    assert depths.min() >= 0.01 and depths.max() <= 0.03 and depths.std() > 0.003
    assert make_plans(rig.spec, 0.4, 50, depth_range=(0.01, 0.03), seed=1) == rand


@pytest.mark.parametrize("target", [0.0, -0.2, 1.6, float("nan")])
def test_make_plans_refuses_targets_out_of_range(rig: Rig, target: float) -> None:
    with pytest.raises(InputError, match="target"):
        make_plans(rig.spec, target, 1)


def test_summary_rows_compute_mean_std_and_rmse_to_target() -> None:
    def o(tid: int, target: float, fill: float | None, status: str = "ok") -> TrialOutcome:
        return TrialOutcome(tid, target, status, fill, 2, 3, "vhgpr", [], 1.0, 0.03)

    rows = summary_rows([o(1, 0.4, 0.3), o(2, 0.4, 0.5), o(3, 0.65, 0.65),
                         o(4, 0.65, None, "aborted")])
    r40, r65 = rows
    assert (r40["trials"], r40["ok"], r40["mean"]) == (2, 2, pytest.approx(0.4))
    assert r40["std"] == pytest.approx(np.std([0.3, 0.5], ddof=1))
    assert r40["rmse"] == pytest.approx(0.1)
    assert (r65["trials"], r65["aborted"], r65["rmse"]) == (2, 1, pytest.approx(0.0))
    assert "0.400" in summary_table([o(1, 0.4, 0.3)])


def test_every_controller_logs_the_one_decision_record(rig: Rig) -> None:
    from bucketfill.core.decision import KEYS

    for ctrl in (HeuristicController(rig.spec),):
        out = rig.loop(ctrl).run_trial(TrialPlan(0.5, 0.03, seed=2))
        logs = [s.decision for s in rig.store.steps(out.trial_id) if s.kind == "decide"]
        assert logs and all(set(KEYS) <= set(log) for log in logs)
        assert all(log["controller"] == ctrl.name for log in logs)
        assert all(log["decision"] in ("scoop", "drag") and len(log["action"]) == 3
                   for log in logs)


def test_summary_table_shows_a_dash_where_there_is_no_spread_or_no_fill() -> None:
    def o(tid: int, fill: float | None, status: str = "ok") -> TrialOutcome:
        return TrialOutcome(tid, 0.4, status, fill, 2, 3, "vhgpr", [], 1.0, 0.03)

    one = summary_table([o(1, 0.3)]).splitlines()[2].split()
    assert one[5:8] == ["0.300", "-", "0.100"] and "nan" not in " ".join(one)
    none = summary_table([o(1, None, "aborted")]).splitlines()[2].split()
    assert none[5:8] == ["-", "-", "-"]


class Predicting(AlwaysDrag):
    """Always drags, and logs a predicted fill (mean, variance) with the scoop it asks for."""

    name = "predicting"

    def __init__(self, action: np.ndarray, mean: float, var: float | None) -> None:
        super().__init__(action)
        self.mean, self.var = mean, var

    def scoop(self, depth_map: np.ndarray, target: float, **_: object) -> Decision:
        self.scoops += 1
        return Decision("scoop", self.action, 0.0, {"controller": self.name,
                                                    "predicted_fill": self.mean,
                                                    "predicted_var": self.var})


def test_outside_interval_of_a_normal_prediction() -> None:
    from bucketfill.client.loop import outside_interval

    sd = 0.02  # the 90 % interval is mean +- 0.0329
    assert outside_interval(0.95, 0.90, sd**2) is True
    assert outside_interval(0.95, 0.93, sd**2) is False
    assert outside_interval(0.86, 0.90, sd**2) is True  # below it, too
    assert outside_interval(0.95, 0.90, None) is None and outside_interval(0.95, None, 0.1) is None
    assert outside_interval(0.95, 0.90, -1.0) is None
    assert outside_interval(0.95, 0.90, float("nan")) is None


def test_a_trial_keeps_the_prediction_of_the_scoop_it_ran_and_the_table_names_a_foreseen_miss(
        rig: Rig) -> None:
    box = rig.spec.scoop_box_array
    u = box.mean(axis=1)
    out = rig.loop(Predicting(u, 0.80, 0.02**2)).run_trial(TrialPlan(0.95, 0.006, seed=3))
    assert out.status == "ok" and (out.predicted_fill, out.predicted_var) == (0.80, 0.02**2)
    assert out.foreseen_miss() is True
    table = summary_table([out])
    assert table.splitlines()[2].split()[-1] == "1"
    assert "foreseen misses" in table
    assert f"trial {out.trial_id}: target 0.950 at 6.0 mm, expected 0.800 [0.767, 0.833]" in table
    assert "lies above what the model expects" in table
    # a prediction that holds the target: counted 0, nothing listed
    near = rig.loop(Predicting(u, 0.94, 0.02**2)).run_trial(TrialPlan(0.95, 0.006, seed=3))
    assert near.foreseen_miss() is False
    assert summary_rows([near])[0]["foreseen"] == 0 and "foreseen misses" not in summary_table(
        [near])


def test_without_a_predictive_variance_nothing_is_foreseen(rig: Rig) -> None:
    out = rig.loop(HeuristicController(rig.spec)).run_trial(TrialPlan(0.65, 0.03, seed=5))
    assert out.predicted_var is None and out.foreseen_miss() is None
    assert summary_rows([out])[0]["foreseen"] is None
    assert summary_table([out]).splitlines()[2].split()[-1] == "-"
    det = rig.loop(Predicting(rig.spec.scoop_box_array.mean(axis=1), 0.5, None)).run_trial(
        TrialPlan(0.65, 0.03, seed=5))
    assert det.predicted_fill == 0.5 and det.foreseen_miss() is None
