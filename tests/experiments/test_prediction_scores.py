"""The closed-loop scores of the model's own predictions, from hand-built episodes."""

import pytest

from bucketfill.experiments.closed_loop import depth_bins, prediction_scores


def _ep(pred, fill, depth=0.02, interval=None):
    return {"predicted_fill": pred, "fill": fill, "depth": depth, "interval_90": interval}


def test_prediction_bias_and_error_sd_are_in_points():
    eps = [_ep(0.42, 0.40), _ep(0.40, 0.40), _ep(0.44, 0.40)]
    s = prediction_scores(eps)
    assert s["pred_bias"] == pytest.approx(2.0)
    assert s["pred_err_sd"] == pytest.approx(2.0)  # errors 2, 0, 4 points, n - 1
    assert s["n_scored"] == 3


def test_coverage_counts_fills_inside_the_logged_interval():
    eps = [_ep(0.4, 0.41, interval=[0.38, 0.42]), _ep(0.4, 0.45, interval=[0.38, 0.42]),
           _ep(0.4, 0.38, interval=[0.38, 0.42]), _ep(0.4, 0.30, interval=[0.38, 0.42])]
    assert prediction_scores(eps)["coverage_90"] == pytest.approx(0.5)


def test_coverage_is_null_for_a_model_without_intervals_and_aborted_episodes_are_skipped():
    eps = [_ep(0.4, 0.41), _ep(0.5, None), _ep(None, 0.3)]
    s = prediction_scores(eps)
    assert s["coverage_90"] is None and s["n_scored"] == 1 and s["pred_err_sd"] is None
    assert s["pred_bias"] == pytest.approx(-1.0)


def test_depth_bins_split_the_range_in_five_and_average_the_bias_per_bin():
    eps = [_ep(0.45, 0.40, depth=0.005), _ep(0.43, 0.40, depth=0.013),  # bin 0: +5, +3
           _ep(0.38, 0.40, depth=0.05),                                # last bin, upper edge
           _ep(0.40, None, depth=0.03)]                                # aborted: not counted
    bins = depth_bins(eps, (0.005, 0.05))
    assert [b["n"] for b in bins] == [2, 0, 0, 0, 1]
    assert bins[0]["bias"] == pytest.approx(4.0) and bins[1]["bias"] is None
    assert bins[4]["bias"] == pytest.approx(-2.0)
    assert bins[0]["depth_lo"] == pytest.approx(0.005) and bins[4]["depth_hi"] == \
        pytest.approx(0.05)
