"""The closed loop's per-state goals of VHGPR, realised and world-expected, from known scores."""

from bucketfill.experiments.closed_loop import state_goals


def _cell(rmse, bias, err_sd, cov, world=None):
    return {"rmse": rmse, "prediction": {"pred_bias": bias, "pred_err_sd": err_sd,
                                         "coverage_90": cov}, "world": world}


def _world(rmse, bias, err_sd, cov):
    return {"rmse": rmse, "bias": bias, "err_sd": err_sd, "coverage_90": cov}


TARGETS = (0.4, 0.95)


def test_every_goal_from_known_scores() -> None:
    stats = {"vhgpr": {"40": _cell(2.0, -1.0, 2.5, 0.90, _world(2.2, -1.2, 2.6, 0.93)),
                       "95": _cell(4.5, 0.2, 3.3, 0.73, _world(2.9, 0.4, 2.4, 0.94))}}
    bins = {"vhgpr": [{"n": 10, "bias": 1.0, "world_bias": 0.5},
                      {"n": 4, "bias": 9.0, "world_bias": 9.0},  # too few episodes: not judged
                      {"n": 6, "bias": -2.6, "world_bias": -1.0}]}
    paired = {"homoscedastic": {"40": {"ci": [-1.7, -0.5]}, "95": {"ci": [-1.3, 1.2]}}}
    world_paired = {"homoscedastic": {"40": {"ci": [-1.2, -0.5]}, "95": {"ci": [-1.6, -0.6]}}}
    g = state_goals(stats, bins, paired, world_paired, TARGETS)
    assert g["rmse_at_most_4_every_target"] is False  # 4.5 at 95 %
    assert g["world_rmse_at_most_4_every_target"] is True
    assert g["abs_pred_bias_at_most_1.5_every_target"] is True
    assert g["pred_err_sd_at_most_3_every_target"] is False
    assert g["world_pred_err_sd_at_most_3_every_target"] is True
    assert g["coverage_90_within_0.85_0.95_every_target"] is False  # 0.73
    assert g["world_coverage_90_within_0.85_0.95_every_target"] is True
    assert g["depth_bins_within_2.5"] is False  # −2.6 in a judged bin
    assert g["world_depth_bins_within_2.5"] is True
    assert g["vhgpr_below_homoscedastic_every_target"] is False  # 95 %: the interval holds 0
    assert g["world_vhgpr_below_homoscedastic_every_target"] is True


def test_world_goals_are_none_without_reruns_and_nothing_without_vhgpr() -> None:
    stats = {"vhgpr": {"40": _cell(2.0, -1.0, 2.5, 0.90), "95": _cell(3.0, 0.2, 2.9, 0.9)}}
    bins = {"vhgpr": [{"n": 10, "bias": 1.0, "world_bias": None}]}
    g = state_goals(stats, bins, {}, {}, TARGETS)
    assert g["rmse_at_most_4_every_target"] is True
    assert g["world_rmse_at_most_4_every_target"] is None
    assert g["world_depth_bins_within_2.5"] is None
    assert g["coverage_90_within_0.85_0.95_every_target"] is True
    assert state_goals({"heuristic": {}}, {}, {}, {}, TARGETS) == {}
