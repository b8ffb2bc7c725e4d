"""The design study: scores from known runs, the paired differences, and a tiny run."""

import json

import numpy as np
import pytest

from bucketfill.cli import main
from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.experiments.designs import (
    DesignSettings,
    designs_table,
    max_bin_bias,
    run_scores,
    summarise,
)


def _run(rmse40, rmse65, worst, fresh, focus):
    return {"closed_loop": {"rmse": {"40": rmse40, "65": rmse65},
                            "pred_bias": {"40": -1.0, "65": 0.5},
                            "coverage_90": {"40": 0.9, "65": 0.9},
                            "mean_rmse": (rmse40 + rmse65) / 2, "max_bin_bias": worst,
                            "bins_within_goal": worst is not None and worst <= 2.5},
            "fresh": {"n": 10, "rmse": fresh, "bias": 0.0},
            "focus": {"n": 10, "rmse": focus, "bias": 0.0}}


def test_max_bin_bias_reads_only_bins_with_enough_episodes():
    bins = [{"depth_lo": 0, "depth_hi": 1, "n": 6, "bias": -1.2},
            {"depth_lo": 1, "depth_hi": 2, "n": 4, "bias": 9.0},  # too few episodes
            {"depth_lo": 2, "depth_hi": 3, "n": 5, "bias": 2.6},
            {"depth_lo": 3, "depth_hi": 4, "n": 0, "bias": None}]
    assert max_bin_bias(bins) == pytest.approx(2.6)
    assert max_bin_bias(bins[1:2]) is None


def test_run_scores_from_a_closed_loop_summary():
    per = {"rmse": 2.0, "pred_bias": -0.5, "coverage_90": 0.9}
    summary = {"vhgpr": {"40": per, "95": {**per, "rmse": 4.0}},
               "bins": {"vhgpr": [{"n": 10, "bias": 3.0}, {"n": 10, "bias": -1.0}]}}
    sc = run_scores(summary, (0.4, 0.95))
    assert sc["mean_rmse"] == pytest.approx(3.0) and sc["rmse"] == {"40": 2.0, "95": 4.0}
    assert sc["max_bin_bias"] == 3.0 and sc["bins_within_goal"] is False
    assert sc["mean_world_rmse"] is None and sc["world_rmse"] == {"40": None, "95": None}
    summary["vhgpr"]["40"]["world"] = {"rmse": 2.5}
    assert run_scores(summary, (0.4, 0.95))["mean_world_rmse"] is None  # one target without
    summary["vhgpr"]["95"]["world"] = {"rmse": 3.5}
    sc = run_scores(summary, (0.4, 0.95))
    assert sc["mean_world_rmse"] == pytest.approx(3.0)
    assert sc["world_rmse"] == {"40": 2.5, "95": 3.5}


def test_summarise_pairs_the_world_expected_rmse_by_seed():
    runs = {"focus 0": {0: _run(3.0, 2.0, 1.0, 4.0, 5.0), 1: _run(2.0, 2.0, 1.0, 3.5, 6.0)},
            "focus 0.1": {0: _run(2.0, 2.0, 1.0, 4.2, 4.0), 1: _run(2.0, 1.0, 1.5, 3.5, 4.5)}}
    for d, worlds in (("focus 0", (3.0, 2.5)), ("focus 0.1", (2.0, 2.7))):
        for seed, w in enumerate(worlds):
            runs[d][seed]["closed_loop"]["mean_world_rmse"] = w
    out = summarise(runs, (0.4, 0.65))
    assert out["focus 0"]["mean_world_rmse"] == pytest.approx(2.75)
    d = out["focus 0.1"]["vs_first"]["mean_world_rmse"]
    assert d["per_seed"] == pytest.approx([-1.0, 0.2]) and d["mean"] == pytest.approx(-0.4)
    text = designs_table({"settings": {"targets": [0.4, 0.65], "seeds": [0, 1]},
                          "summary": out})
    assert "mean_world_rmse -0.4 ± 0.60" in text and " 2.35 " in text


def test_summarise_pairs_the_designs_by_seed():
    runs = {"focus 0": {0: _run(3.0, 2.0, 3.6, 4.0, 5.0), 1: _run(2.0, 2.0, 1.0, 3.5, 6.0)},
            "focus 0.1": {0: _run(2.0, 2.0, 1.0, 4.2, 4.0), 1: _run(2.0, 1.0, 1.5, 3.5, 4.5),
                          2: _run(9.0, 9.0, 9.0, 9.0, 9.0)}}  # seed 2 has no pair
    out = summarise(runs, (0.4, 0.65))
    a, b = out["focus 0"], out["focus 0.1"]
    assert "vs_first" not in a and a["seeds_bins_within_goal"] == 1
    assert a["rmse"] == {"40": pytest.approx(2.5), "65": pytest.approx(2.0)}
    assert b["seeds"] == [0, 1, 2] and b["seeds_bins_within_goal"] == 2
    d = b["vs_first"]
    assert d["mean_rmse"]["per_seed"] == pytest.approx([-0.5, -0.5])
    assert d["max_bin_bias"]["per_seed"] == pytest.approx([-2.6, 0.5])
    assert d["max_bin_bias"]["mean"] == pytest.approx(-1.05)
    assert d["max_bin_bias"]["se"] == pytest.approx(np.std([-2.6, 0.5], ddof=1) / np.sqrt(2))
    assert d["focus_rmse"]["per_seed"] == pytest.approx([-1.0, -1.5])
    assert a["mean_world_rmse"] is None and d["mean_world_rmse"]["per_seed"] == []
    text = designs_table({"settings": {"targets": [0.4, 0.65], "seeds": [0, 1, 2]},
                          "summary": out})
    assert "focus 0.1 − focus 0" in text and "max_bin_bias -1.1 ± 1.55" in text


@pytest.mark.parametrize(("kw", "field"), [
    ({"focus_shares": ()}, "focus_shares"), ({"focus_shares": (0.1, 0.1)}, "focus_shares"),
    ({"focus_shares": (0.0, 1.5)}, "focus_share"), ({"seeds": ()}, "seeds"),
    ({"seeds": (0, 0)}, "seeds"), ({"seeds": (-1,)}, "seeds"), ({"trials": 3}, "trials"),
    ({"episodes": 0}, "episodes"), ({"targets": (1.7,)}, "target")])
def test_bad_design_settings_are_refused(kw, field):
    with pytest.raises(InputError, match=field):
        DesignSettings(**kw)


@pytest.mark.slow
def test_a_tiny_design_study_runs_every_design_at_every_seed(tmp_path):
    out = tmp_path / "d"
    code = main(["experiment", "designs", "--out", str(out), "--focus-shares", "0,0.5",
                 "--seeds", "0,1", "--trials", "12", "--fill-points", "20",
                 "--soil-points", "30", "--episodes", "1", "--targets", "0.4",
                 "--fresh-trials", "3", "--focus-trials", "3", "--no-progress"])
    assert code == 0
    res = json.loads((out / "designs.json").read_text())
    assert set(res["runs"]) == {"focus 0", "focus 0.5"}
    assert all(set(r) == {"0", "1"} for r in res["runs"].values())
    for rs in res["runs"].values():
        for r in rs.values():
            assert r["fresh"]["n"] == 3 and r["focus"]["n"] == 3
            assert np.isfinite(r["closed_loop"]["rmse"]["40"])
            assert np.isfinite(r["closed_loop"]["mean_world_rmse"])
    assert len(res["summary"]["focus 0.5"]["vs_first"]["mean_rmse"]["per_seed"]) == 2
    # the focus test set lies in the focus region; the collections carry their designs
    assert all(0.041 <= rec.drag_depth <= 0.05 and len(rec.drag_lengths) == 0
               for rec in TrialDataset(out / "test_focus"))
    assert TrialDataset(out / "s1_focus0.5" / "trials").manifest["exploration"] == {
        "focus_share": 0.5}
    assert "exploration" not in TrialDataset(out / "s1_focus0" / "trials").manifest
    assert "Per seed" in (out / "report.md").read_text()
