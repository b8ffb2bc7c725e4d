"""``bucketfill experiment all`` with tiny sizes: every report folder, its JSON and figures.

The session fixture (conftest) runs the whole suite once (about a minute on two cores)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bucketfill.client.store import TrialStore
from bucketfill.experiments.settings import CONTROLLERS

pytestmark = pytest.mark.slow
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TARGETS = {"40": 40.0, "65": 65.0, "95": 95.0}
EPISODES = 2  # as in conftest.SUITE_ARGS


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def test_all_writes_every_report_folder(suite_out) -> None:
    for sub in ("heteroscedasticity", "learning-curves", "closed-loop", "cost-trace"):
        md = (suite_out / sub / "report.md").read_text()
        assert md.startswith("# ")
        for png in (suite_out / sub).glob("*.png"):
            assert png.read_bytes()[:8] == PNG_MAGIC
            assert f"]({png.name})" in md
    index = _json(suite_out / "all.json")
    assert index["seed"] == 3
    assert set(index["times_s"]) >= {"heteroscedasticity", "learning_curves", "closed_loop",
                                     "cost_trace", "total"}


def test_closed_loop_json_has_the_documented_schema(suite_out) -> None:
    summary = _json(suite_out / "closed-loop" / "closed_loop.json")
    bins = summary.pop("bins")
    assert set(summary) == set(CONTROLLERS) == set(bins)
    for ctrl, per in summary.items():
        assert set(per) == set(TARGETS)
        for st in per.values():
            assert set(st) == {"n", "mean", "std", "rmse", "within_10", "pred_bias",
                               "pred_err_sd", "coverage_90", "pred_bias_ci", "pred_err_sd_ci",
                               "coverage_90_ci", "foreseen_miss", "rmse_unforeseen", "world"}
            w = st["world"]  # every executed scoop rerun 16 times (the default)
            assert w["n"] == EPISODES and w["replays"] == 16
            assert 0.0 < w["scatter_sd"] < 10.0 and math.isfinite(w["rmse"])
            assert w["err_sd"] >= w["scatter_sd"] * (1 - 1e-12)  # scatter is part of it
            lo, hi = st["pred_bias_ci"]
            assert lo <= st["pred_bias"] <= hi
            lo, hi = st["pred_err_sd_ci"]
            assert lo <= st["pred_err_sd"] <= hi
            assert st["n"] == EPISODES
            assert all(math.isfinite(st[k]) for k in ("mean", "std", "rmse", "pred_bias"))
            assert 0.0 <= st["within_10"] <= 1.0
            if ctrl == "heuristic":
                assert st["coverage_90"] is None  # deterministic: no interval
                assert w["coverage_90"] is None
                assert st["coverage_90_ci"] is None
                assert st["foreseen_miss"] is None and st["rmse_unforeseen"] is None
            else:
                assert 0.0 <= st["coverage_90"] <= 1.0
                assert 0.0 <= w["coverage_90"] <= 1.0
                lo, hi = st["coverage_90_ci"]
                assert 0.0 <= lo <= st["coverage_90"] <= hi <= 1.0
                assert 0 <= st["foreseen_miss"] <= st["n"]
                if st["foreseen_miss"] == 0:
                    assert st["rmse_unforeseen"] == pytest.approx(st["rmse"])
        assert len(bins[ctrl]) == 5
        assert all((b["world_bias"] is None) == (b["n"] == 0) for b in bins[ctrl])
        assert sum(b["n"] for b in bins[ctrl]) == EPISODES * len(TARGETS)


def test_closed_loop_rmse_is_consistent_with_mean_and_std(suite_out) -> None:
    summary = _json(suite_out / "closed-loop" / "closed_loop.json")
    summary.pop("bins")
    for per in summary.values():
        for key, st in per.items():
            n = st["n"]
            expected = st["std"] ** 2 * (n - 1) / n + (st["mean"] - TARGETS[key]) ** 2
            assert st["rmse"] ** 2 == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_closed_loop_intervals_contain_the_point_estimates(suite_out) -> None:
    stats = _json(suite_out / "closed-loop" / "closed_loop_details.json")["stats"]
    for per in stats.values():
        for st in per.values():
            for k in ("mean", "std", "rmse", "within_10"):
                lo, hi = st["ci"][k]
                assert lo - 1e-9 <= st[k] <= hi + 1e-9


def test_closed_loop_statistics_come_from_the_logged_fills(suite_out) -> None:
    cl = suite_out / "closed-loop"
    details = _json(cl / "closed_loop_details.json")
    with TrialStore(cl / "closed_loop_log.sqlite") as store:
        logged = [t.fill_factor for t in store.trials()]
    fills = [e["fill"] for e in details["episodes"]]
    assert len(logged) == len(fills) == len(CONTROLLERS) * len(TARGETS) * EPISODES
    assert sorted(logged) == pytest.approx(sorted(fills))
    summary = _json(cl / "closed_loop.json")
    summary.pop("bins")
    for ctrl, per in summary.items():
        for key, st in per.items():
            y = [100 * e["fill"] for e in details["episodes"]
                 if e["controller"] == ctrl and str(round(100 * e["target"])) == key]
            assert st["mean"] == pytest.approx(float(np.mean(y)))


def test_closed_loop_runs_every_controller_on_the_same_worlds(suite_out) -> None:
    eps = _json(suite_out / "closed-loop" / "closed_loop_details.json")["episodes"]
    plans = {c: [(e["depth"], e["seed"]) for e in eps if e["controller"] == c]
             for c in CONTROLLERS}
    assert plans["vhgpr"] == plans["homoscedastic"] == plans["heuristic"]
    depths = {d for d, _ in plans["vhgpr"]}
    assert len(depths) == EPISODES  # varied depths, repeated for each target
    assert all(0.005 <= d <= 0.05 for d in depths)


def test_closed_loop_world_expected_scores_come_from_each_episodes_reruns(suite_out) -> None:
    details = _json(suite_out / "closed-loop" / "closed_loop_details.json")
    eps = details["episodes"]
    assert all(e["replays"]["n"] == 16 for e in eps)
    for e in eps:  # the reruns of one world scatter around its realised fill
        assert abs(e["replays"]["mean"] - e["fill"]) < 0.15
        assert e["replays"]["mse"] >= (e["replays"]["mean"] - e["target"]) ** 2 - 1e-12
    for ctrl, per in details["stats"].items():
        for key, st in per.items():
            mine = [e for e in eps if e["controller"] == ctrl
                    and str(round(100 * e["target"])) == key]
            rmse = 100 * float(np.sqrt(np.mean([e["replays"]["mse"] for e in mine])))
            assert st["world"]["rmse"] == pytest.approx(rmse)
    tracking = details["noise_tracking"]
    assert set(tracking) == set(CONTROLLERS)
    assert tracking["heuristic"] is None  # no predicted sd
    for kind in ("vhgpr", "homoscedastic"):
        assert tracking[kind]["n"] == EPISODES * len(TARGETS)
        assert tracking[kind]["corr"] is None or -1.0 <= tracking[kind]["corr"] <= 1.0
        assert tracking[kind]["n_noise"] == EPISODES * len(TARGETS)  # every scoop logs it
        assert 0.0 <= tracking[kind]["within_1_5"] <= 1.0
    for e in eps:  # the noise part of the predicted variance, never more than all of it
        if e["controller"] != "heuristic":
            assert 0.0 < e["noise_sd"] <= e["predicted_sd"] * (1 + 1e-9)
    goals = details["goals"]  # the per-state goals, realised and world-expected
    for key in ("rmse_at_most_4_every_target", "world_rmse_at_most_4_every_target",
                "world_coverage_90_within_0.85_0.95_every_target",
                "world_vhgpr_below_homoscedastic_every_target"):
        assert isinstance(goals[key], bool)
    paired = details["paired_world_rmse_vs_vhgpr"]
    assert set(paired) == {"homoscedastic", "heuristic"}
    for per in paired.values():
        for d in per.values():
            assert d["n"] == EPISODES and d["ci"][0] <= d["rmse_diff"] <= d["ci"][1]


def test_closed_loop_histogram_and_table_are_in_the_report(suite_out) -> None:
    md = (suite_out / "closed-loop" / "report.md").read_text()
    assert "closed_loop_hist.png" in md and "RMSE [95% CI]" in md
    assert "World-expected scores" in md and "world RMSE" in md
    for ctrl in CONTROLLERS:
        assert ctrl in md


def test_learning_curves_cover_each_size_for_both_kinds(suite_out) -> None:
    lc = _json(suite_out / "learning-curves" / "learning_curves.json")
    assert set(lc["curves"]) == {"fill", "pc1", "pc2"}
    for model, per in lc["curves"].items():
        sizes = [10, 25] if model == "fill" else [20, 50]
        for kind in ("vhgpr", "homoscedastic"):
            assert per[kind]["n"] == sizes
            assert all(math.isfinite(v) and v >= 0 for v in per[kind]["nmse"])
            assert all(math.isfinite(v) for v in per[kind]["nlpd"])


def test_learning_curves_score_every_fit_on_fresh_trials_too(suite_out) -> None:
    lc = _json(suite_out / "learning-curves" / "learning_curves.json")
    assert lc["n_fresh"]["fill"] == 250  # one scoop per fresh trial (the default 250)
    assert lc["n_fresh"]["soil"] > 250
    for model, per in lc["curves"].items():
        g = lc["gains"][model]
        assert g["n"] == per["vhgpr"]["n"]
        for i in range(len(g["n"])):
            for p in ("", "fresh_"):
                # one repeat: the gain is the difference of the two NLPDs on the same points
                assert g[f"{p}nlpd_gain"][i] == pytest.approx(
                    per["homoscedastic"][f"{p}nlpd"][i] - per["vhgpr"][f"{p}nlpd"][i])
                assert g[f"{p}nlpd_gain_se"][i] > 0
    md = (suite_out / "learning-curves" / "report.md").read_text()
    assert "gain fresh" in md and "fresh NLPD vhgpr" in md


def test_learning_curve_nmse_uses_the_training_mean(suite_out) -> None:
    lc = _json(suite_out / "learning-curves" / "learning_curves.json")
    # a fit no better than the training mean has NMSE about 1; the tiny fill model beats it
    assert lc["curves"]["fill"]["vhgpr"]["nmse"][-1] < 1.0


def test_cost_trace_actual_cost_is_the_mean_squared_error_of_its_replays(suite_out) -> None:
    ct = _json(suite_out / "cost-trace" / "cost_trace.json")
    steps = ct["steps"]
    assert len(steps) == 13  # penetrate, then every step of the 0.36 m stroke by 0.03 m
    target = ct["settings"]["target"]
    for st in steps:
        y = np.array(st["replay_fills"])
        assert y.size == 3
        assert st["actual_cost"] == pytest.approx(float(np.mean((y - target) ** 2)))
        assert st["predicted_cost"] > 0 and math.isfinite(st["predicted_cost"])
    assert any(np.std(st["replay_fills"]) > 0 for st in steps)
    assert [st["dragged"] for st in steps] == pytest.approx([0.03 * i for i in range(13)])


def test_heteroscedasticity_table_f_is_the_variance_ratio(suite_out) -> None:
    het = _json(suite_out / "heteroscedasticity" / "heteroscedasticity.json")
    assert het["pairs"] == 6 and len(het["tests"]) == 6
    for t in het["tests"]:
        va = np.var(het["fills"][t["a"]], ddof=1)
        vb = np.var(het["fills"][t["b"]], ddof=1)
        assert t["F"] == pytest.approx(va / vb)
        assert 0.0 <= t["p"] <= 1.0
        assert t["significant"] == (t["p"] < het["alpha"])
    assert het["significant"] == sum(t["significant"] for t in het["tests"])


def test_pooled_calibration_scores_every_target_of_a_controller_together(suite_out) -> None:
    details = _json(suite_out / "closed-loop" / "closed_loop_details.json")
    pooled = details["calibration_pooled"]
    assert set(pooled) == set(CONTROLLERS)
    for ctrl, p in pooled.items():
        eps = [e for e in details["episodes"] if e["controller"] == ctrl
               and e["fill"] is not None and e["predicted_fill"] is not None]
        assert p["n_scored"] == len(eps)
        err = [100 * (e["predicted_fill"] - e["fill"]) for e in eps]
        assert p["pred_bias"] == pytest.approx(sum(err) / len(err))
        if ctrl != "heuristic":
            inside = [e["interval_90"][0] <= e["fill"] <= e["interval_90"][1] for e in eps]
            assert p["coverage_90"] == pytest.approx(sum(inside) / len(inside))
