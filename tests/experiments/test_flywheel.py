"""The data flywheel: merged data sets and a tiny run read back."""

import json

import numpy as np
import pytest

from bucketfill.cli import main
from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.experiments.flywheel import FlywheelSettings, merge_datasets, target_scores
from bucketfill.sim.collector import collect


def test_merge_numbers_every_trial_of_every_source_in_order(tmp_path):
    collect(tmp_path / "a", 3, seed=1, progress=False)
    collect(tmp_path / "b", 2, seed=2, progress=False)
    n = merge_datasets([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    merged = sorted(TrialDataset(tmp_path / "m"), key=lambda r: r.trial_id)
    sources = [*TrialDataset(tmp_path / "a"), *TrialDataset(tmp_path / "b")]
    assert n == 5 and [r.trial_id for r in merged] == [0, 1, 2, 3, 4]
    assert sorted(r.fill_factor for r in merged) == sorted(r.fill_factor for r in sources)
    np.testing.assert_array_equal(merged[3].maps, sorted(
        TrialDataset(tmp_path / "b"), key=lambda r: r.trial_id)[0].maps)
    with pytest.raises(InputError, match="exists"):
        merge_datasets([tmp_path / "a"], tmp_path / "m")


def test_merge_of_a_boundary_design_set_drops_its_design_record(tmp_path):
    from bucketfill.sim.collector import CollectSettings

    collect(tmp_path / "a", 2, seed=1, settings=CollectSettings(boundary_share=0.5),
            progress=False)
    collect(tmp_path / "b", 1, seed=2, progress=False)
    assert merge_datasets([tmp_path / "a", tmp_path / "b"], tmp_path / "m") == 3
    merged = TrialDataset(tmp_path / "m").manifest
    assert "exploration" not in merged
    assert merged["scoop_box"] == TrialDataset(tmp_path / "a").manifest["scoop_box"]


def test_merge_refuses_data_of_another_rig(tmp_path):
    from bucketfill.sim.params import WorldParams

    collect(tmp_path / "a", 1, seed=1, progress=False)
    collect(tmp_path / "b", 1, seed=1, params=WorldParams(drag_step=0.02), progress=False)
    with pytest.raises(InputError, match="another rig"):
        merge_datasets([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_target_scores_in_points_per_target():
    eps = [{"target": 0.4, "fill": 0.42, "predicted_fill": 0.40, "interval_90": [0.35, 0.45]},
           {"target": 0.4, "fill": 0.38, "predicted_fill": 0.40, "interval_90": [0.39, 0.45]},
           {"target": 0.65, "fill": None, "predicted_fill": 0.6, "interval_90": None}]
    sc = target_scores(eps, (0.4, 0.65))
    assert sc["40"]["rmse"] == pytest.approx(2.0) and sc["40"]["mean"] == pytest.approx(40.0)
    assert sc["40"]["pred_bias"] == pytest.approx(0.0) and sc["40"]["coverage_90"] == 0.5
    assert sc["65"]["n"] == 0 and sc["65"]["rmse"] is None
    assert sc["40"]["world"] is None  # no reruns


def test_settings_refuse_zero_rounds():
    with pytest.raises(InputError, match="rounds"):
        FlywheelSettings(rounds=0)


@pytest.mark.parametrize("bad", [1, -2, 2.0, None])
def test_settings_refuse_a_bad_number_of_replays(bad):
    with pytest.raises(InputError, match="replays must be 0"):
        FlywheelSettings(replays=bad)


@pytest.mark.parametrize("bad", [1.0, -0.1, True, "0.2"])
def test_settings_refuse_a_bad_holdout(bad):
    with pytest.raises(InputError, match="holdout must be a share"):
        FlywheelSettings(holdout=bad)


@pytest.mark.slow
def test_a_tiny_flywheel_grows_its_data_by_the_exported_episodes(tmp_path):
    out = tmp_path / "fw"
    code = main(["experiment", "flywheel", "--out", str(out), "--rounds", "2", "--episodes", "1",
                 "--initial-trials", "12", "--reference-trials", "12", "--eval-episodes", "1",
                 "--fill-points", "20", "--soil-points", "30", "--samples", "8",
                 "--targets", "0.4,0.65", "--explore-sd", "0.1", "--explore-drag", "0.5",
                 "--replays", "3", "--no-progress"])
    assert code == 0
    res = json.loads((out / "flywheel.json").read_text())
    # every collected episode scoops once, about the optimum
    assert [r["explored"]["action"] for r in res["rounds"]] == [2, 2]
    assert res["settings"]["explore_sd"] == 0.1 and res["settings"]["explore_drag"] == 0.5
    assert [r["episodes"] for r in res["rounds"]] == [2, 2]  # 1 episode x 2 targets
    ev = res["evaluation"]
    assert set(ev) == {"round0", "round1", "round2", "reference"}
    assert [ev[k]["n_trials"] for k in ("round0", "round1", "round2")] == [
        12, 12 + res["rounds"][0]["exported"],
        12 + res["rounds"][0]["exported"] + res["rounds"][1]["exported"]]
    assert all(r["exported"] == 2 for r in res["rounds"])
    assert len(TrialDataset(out / "round2" / "data")) == ev["round2"]["n_trials"]
    for k in ev:  # every model trains on every trial it has (holdout 0)
        manifest = json.loads(next((out / "models" / k).glob("*/manifest.json")).read_text())
        assert manifest["training"]["n_holdout_trials"] == 0
        assert manifest["training"]["n_train_trials"] == ev[k]["n_trials"]
    for k in ev:
        assert set(ev[k]["scores"]) == {"40", "65"}
        for sc in ev[k]["scores"].values():  # the evaluation episode rerun 3 times
            assert sc["world"]["n"] == 1 and sc["world"]["replays"] == 3
            assert abs(sc["world"]["mean"] - sc["mean"]) < 15.0
    episodes = json.loads((out / "flywheel_episodes.json").read_text())
    assert all(e["replays"]["n"] == 3 for eps in episodes.values() for e in eps)
    paired = res["paired_rmse"]
    assert set(paired["vs_reference"]) == {"round0", "round1", "round2"}
    assert set(paired["vs_previous"]) == {"round1", "round2"}
    for k, by_target in paired["vs_reference"].items():
        for key, d in by_target.items():
            rmse, ref = ev[k]["scores"][key]["rmse"], ev["reference"]["scores"][key]["rmse"]
            if d is not None and d["n"] == ev[k]["scores"][key]["n"] == ev["reference"][
                    "scores"][key]["n"]:
                assert d["rmse_diff"] == pytest.approx(rmse - ref)
    assert "Paired RMSE differences" in (out / "report.md").read_text()
    assert (out / "flywheel.png").stat().st_size > 0 and (out / "report.md").is_file()


def test_paired_scores_pair_finished_episodes_and_give_a_verdict():
    from bucketfill.experiments.flywheel import paired_scores

    rng = np.random.default_rng(3)
    errs = rng.normal(0.0, 0.02, 30)
    # a: 1 point off each episode at 40 %; b: 4 points off (a resolvably better); at 65 % the
    # same fills (the same RMSE); episode 0 of b unfinished (left out of the pairs)
    a = [{"episode": i, "target": 0.4, "fill": 0.40 + 0.01 * np.sign(errs[i])}
         for i in range(30)]
    b = [{"episode": i, "target": 0.4, "fill": None if i == 0 else 0.40 + 0.04 * np.sign(errs[i])}
         for i in range(30)]
    a += [{"episode": 30 + i, "target": 0.65, "fill": 0.65 + errs[i]} for i in range(30)]
    b += [{"episode": 30 + i, "target": 0.65, "fill": 0.65 + errs[i]} for i in range(30)]
    sc = paired_scores(a, b, (0.4, 0.65, 0.95))
    assert sc["40"]["n"] == 29
    assert sc["40"]["rmse_diff"] == pytest.approx(1.0 - 4.0)
    assert sc["40"]["verdict"] == "better" and sc["40"]["ci"][1] < 0
    assert sc["65"]["rmse_diff"] == pytest.approx(0.0) and sc["65"]["verdict"] == "same"
    assert sc["95"] is None
    assert sc["40"]["world"] is None  # no reruns: no world-expected difference
    # the other way round the same difference is "worse"
    assert paired_scores(b, a, (0.4,))["40"]["verdict"] == "worse"


def test_paired_scores_of_the_world_expected_rmse():
    from bucketfill.experiments.flywheel import paired_scores

    # a's reruns 1 point off the target in every world, b's 3 points: a better, realised same
    a = [{"episode": i, "target": 0.4, "fill": 0.42, "replays": {"mse": 1e-4}}
         for i in range(10)]
    b = [{"episode": i, "target": 0.4, "fill": 0.42, "replays": {"mse": 9e-4}}
         for i in range(10)]
    sc = paired_scores(a, b, (0.4,))["40"]
    assert sc["rmse_diff"] == pytest.approx(0.0) and sc["verdict"] == "same"
    assert sc["world"]["rmse_diff"] == pytest.approx(1.0 - 3.0)
    assert sc["world"]["n"] == 10 and sc["world"]["verdict"] == "better"


@pytest.mark.parametrize("kw", [{"explore_sd": -0.01}, {"explore_sd": 1.01},
                                {"explore_drag": 1.5}, {"explore_drag": False}])
def test_flywheel_settings_refuse_bad_exploration(kw):
    with pytest.raises(InputError, match=next(iter(kw))):
        FlywheelSettings(**kw)
