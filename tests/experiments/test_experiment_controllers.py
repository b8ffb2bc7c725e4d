"""The in-process bundle controller of the experiments, the closed-loop command on trained
bundles, and the world replays of the cost trace."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bucketfill.cli import main
from bucketfill.client.loop import ArmState, TrialPlan
from bucketfill.core.errors import InputError
from bucketfill.experiments.controllers import BundleController, RecordingController
from bucketfill.experiments.cost_trace import replay_costs
from bucketfill.experiments.data import load_controllers
from bucketfill.sim.collector import observe
from bucketfill.sim.world import World

pytestmark = pytest.mark.slow
ARM = ArmState(depth=0.02, dragged=0.0)


@pytest.fixture(scope="module")
def bundles(suite_out):
    return load_controllers(suite_out / "models")


@pytest.fixture(scope="module")
def depth_map(bundles) -> np.ndarray:
    from bucketfill.core.geometry import DepthMapSpec

    w = World(seed=5)
    w.tare()
    w.penetrate(0.02)
    return observe(w, DepthMapSpec())


def test_bundle_controller_scoops_when_no_stroke_is_left(bundles, depth_map) -> None:
    ctrl = BundleController(bundles["vhgpr"], name="vhgpr", samples=8)
    d = ctrl.decide(depth_map, 0.65, 0.0, arm=ARM)
    assert d.decision == "scoop"
    assert d.log["drag_options"] == []
    box = bundles["vhgpr"].action_bounds
    assert np.all(d.action >= box[:, 0] - 1e-9) and np.all(d.action <= box[:, 1] + 1e-9)


def test_bundle_controller_weighs_every_drag_option_of_the_stroke(bundles, depth_map) -> None:
    ctrl = BundleController(bundles["homoscedastic"], name="homoscedastic", samples=8)
    d = ctrl.decide(depth_map, 0.95, 0.09, arm=ARM)
    assert [o["length"] for o in d.log["drag_options"]] == pytest.approx([0.03, 0.06, 0.09])
    assert d.decision in ("scoop", "drag")
    assert d.drag_step == pytest.approx(bundles["homoscedastic"].drag_step)


def test_bundle_controller_scoop_matches_the_bundle_optimiser(bundles, depth_map) -> None:
    b = bundles["vhgpr"]
    d = BundleController(b).scoop(depth_map, 0.4, arm=ARM)
    ref = b.optimise_scoop(b.encode(depth_map[None]), 0.4, depth=0.02, dragged=0.0)[0]
    assert d.action == pytest.approx(ref.action)
    assert d.log["predicted_fill"] == pytest.approx(ref.mean)


def test_bundle_controller_refuses_bad_samples(bundles) -> None:
    with pytest.raises(InputError, match="samples"):
        BundleController(bundles["vhgpr"], samples=0)


def test_recording_controller_keeps_each_trials_decisions(bundles, depth_map) -> None:
    rec = RecordingController(BundleController(bundles["vhgpr"], samples=8))
    for _ in range(2):
        rec.begin_trial(TrialPlan(0.65, 0.02, 1))
        rec.decide(depth_map, 0.65, 0.0, arm=ARM)
    rec.scoop(depth_map, 0.65, arm=ARM)
    assert [len(t) for t in rec.trials] == [1, 2]
    assert rec.model_version == bundles["vhgpr"].version


def test_replays_leave_the_world_unchanged_and_vary(depth_map) -> None:
    w = World(seed=9)
    w.tare()
    w.penetrate(0.03)
    w.drag(0.09)
    before, fill_before = w.heights(), w.fill_factor()
    fills = replay_costs(w, np.array([0.02, 0.04, 0.03]), 0.65, 4, seed=1)
    assert np.array_equal(w.heights(), before) and w.fill_factor() == fill_before
    assert fills.shape == (4,) and np.all(fills > 0)
    assert np.std(fills) > 0
    again = replay_costs(w, np.array([0.02, 0.04, 0.03]), 0.65, 4, seed=1)
    assert np.array_equal(fills, again)


def test_closed_loop_command_is_reproducible_from_its_seed(suite_out, tmp_path, capsys) -> None:
    args = ["experiment", "closed-loop", "--bundles", str(suite_out / "models"),
            "--data", str(suite_out / "trials"), "--episodes", "2", "--targets", "0.65",
            "--controllers", "vhgpr,heuristic", "--samples", "8", "--seed", "11",
            "--bootstrap", "50", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    printed = capsys.readouterr().out
    assert "RMSE [95% CI]" in printed and "vhgpr_rmse_below_heuristic_every_target" in printed
    assert "world-expected (16 reruns" in printed and "world RMSE" in printed
    assert "world_rmse_at_most_4_every_target" in printed
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "closed_loop.json").read_text())
    b = json.loads((tmp_path / "b" / "closed_loop.json").read_text())
    assert a == b
    assert set(a) == {"vhgpr", "heuristic", "bins"} and set(a["vhgpr"]) == {"65"}
    assert not (tmp_path / "a" / "trials").exists()  # used the given data, collected nothing


def test_heteroscedasticity_sets_each_fill_model_beside_the_groups_spread(suite_out,
                                                                           tmp_path) -> None:
    out = tmp_path / "het"
    code = main(["experiment", "heteroscedasticity", "--out", str(out), "--repeats", "3",
                 "--seed", "2", "--bundles", str(suite_out / "models"), "--replays", "3",
                 "--no-progress"])
    assert code == 0
    res = json.loads((out / "heteroscedasticity.json").read_text())
    fm = res["fill_models"]
    assert set(fm["models"]) == {"vhgpr", "homoscedastic"}
    for kind, per in fm["models"].items():
        assert set(per) == set(res["groups"])
        for g, v in per.items():
            assert v["measured_sd"] == pytest.approx(res["groups"][g]["sd"], rel=1e-12)
            assert v["ratio"] == pytest.approx(v["noise_sd"] / v["measured_sd"], rel=1e-12)
            assert 0 < v["noise_sd"] <= v["predictive_sd"]
            assert v["error_against"] == "true mean"
        n_within = sum(1 / 1.5 <= v["ratio"] <= 1.5 for v in per.values())
        assert fm["within_1_5"][kind] == n_within
    # a homoscedastic model's noise is one constant, so the same in every group
    homo = [v["noise_sd"] for v in fm["models"]["homoscedastic"].values()]
    assert max(homo) == pytest.approx(min(homo), rel=1e-9)
    assert set(fm["beds"]) == set(res["groups"])
    for bed in fm["beds"].values():
        assert bed["within_bed_sd"] > 0 and bed["between_bed_sd"] >= 0
    assert "noise per group" in (out / "report.md").read_text()


def test_heteroscedasticity_replays_need_bundles(tmp_path) -> None:
    code = main(["experiment", "heteroscedasticity", "--out", str(tmp_path / "h"),
                 "--repeats", "2", "--replays", "3", "--no-progress"])
    assert code != 0


def test_exploring_controller_without_exploration_is_the_bundle_controller(bundles, depth_map
                                                                           ) -> None:
    from bucketfill.experiments.controllers import ExploringController

    b = bundles["vhgpr"]
    plain, explorer = BundleController(b, samples=8), ExploringController(b, samples=8)
    explorer.begin_trial(TrialPlan(0.65, 0.02, 11))
    for remaining in (0.0, 0.09):
        a, e = plain.decide(depth_map, 0.65, remaining, arm=ARM), explorer.decide(
            depth_map, 0.65, remaining, arm=ARM)
        assert (e.decision, e.log.get("explored")) == (a.decision, None)
        np.testing.assert_array_equal(e.action, a.action)


def test_exploring_controller_runs_a_seeded_step_about_the_optimum_and_predicts_it(
        bundles, depth_map) -> None:
    from bucketfill.experiments.controllers import ExploringController

    b = bundles["vhgpr"]
    opt = BundleController(b).scoop(depth_map, 0.4, arm=ARM)
    ctrl = ExploringController(b, action_sd=0.2)
    runs = []
    for seed in (11, 11, 12):
        ctrl.begin_trial(TrialPlan(0.4, 0.02, seed))
        runs.append(ctrl.scoop(depth_map, 0.4, arm=ARM))
    d = runs[0]
    box = b.action_bounds
    assert d.log["explored"] == "action" and d.log["optimum_action"] == pytest.approx(opt.action)
    assert np.all(d.action >= box[:, 0]) and np.all(d.action <= box[:, 1])
    assert np.abs(d.action - opt.action).max() > 1e-4
    np.testing.assert_array_equal(runs[1].action, d.action)  # the same trial seed
    assert np.abs(runs[2].action - d.action).max() > 1e-6  # another one
    pred = b.predict_fill(b.encode(depth_map[None]), d.action[None], depth=0.02, dragged=0.0)
    assert d.log["predicted_fill"] == pytest.approx(float(pred.mean[0]))
    assert d.log["predicted_var"] == pytest.approx(float(pred.var[0]))
    lo, hi = d.log["interval_90"]
    assert lo < d.log["predicted_fill"] < hi
    assert d.log["predicted_fill"] != pytest.approx(opt.log["predicted_fill"], abs=1e-6)
    # the noise part of that variance: E[exp(g)], below the total (which adds f's variance)
    assert d.log["noise_var"] == pytest.approx(float(np.exp(pred.mu[0] + 0.5 * pred.s2[0])))
    assert 0.0 < d.log["noise_var"] < d.log["predicted_var"]
    assert d.log["predicted_var"] - d.log["noise_var"] == pytest.approx(float(pred.c2[0]))


def test_exploring_controller_drags_on_where_it_would_scoop(bundles, depth_map) -> None:
    from bucketfill.experiments.controllers import ExploringController

    b = bundles["vhgpr"]
    plain = BundleController(b, samples=8).decide(depth_map, 0.4, 0.09, arm=ARM)
    ctrl = ExploringController(b, extra_drag=1.0, samples=8)
    ctrl.begin_trial(TrialPlan(0.4, 0.02, 3))
    d = ctrl.decide(depth_map, 0.4, 0.09, arm=ARM)
    assert d.decision == "drag" and d.drag_step == pytest.approx(b.drag_step)
    assert d.log.get("explored") == ("drag" if plain.decision == "scoop" else None)
    # with no stroke left it cannot drag: the scoop is the plain controller's
    s = ctrl.scoop(depth_map, 0.4, arm=ARM)
    assert s.decision == "scoop" and "explored" not in s.log


@pytest.mark.parametrize("kw", [{"action_sd": -0.1}, {"action_sd": 1.5}, {"extra_drag": 2},
                                {"extra_drag": True}, {"action_sd": "0.1"}])
def test_exploring_controller_refuses_bad_settings(bundles, kw) -> None:
    from bucketfill.experiments.controllers import ExploringController

    with pytest.raises(InputError, match=next(iter(kw))):
        ExploringController(bundles["vhgpr"], **kw)
