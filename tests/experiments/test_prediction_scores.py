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


def test_scores_carry_their_95_percent_intervals():
    eps = [_ep(0.42, 0.40, interval=[0.38, 0.42]), _ep(0.40, 0.40, interval=[0.38, 0.42]),
           _ep(0.44, 0.40, interval=[0.38, 0.42]), _ep(0.40, 0.45, interval=[0.38, 0.42])]
    s = prediction_scores(eps)
    # errors +2, 0, +4, −5 points: mean 0.25, sd 3.86; t(3) 97.5 % = 3.182
    lo, hi = s["pred_bias_ci"]
    assert (lo + hi) / 2 == pytest.approx(0.25)
    assert (hi - lo) / 2 == pytest.approx(3.182446 * s["pred_err_sd"] / 2, rel=1e-5)
    sd_lo, sd_hi = s["pred_err_sd_ci"]
    assert sd_lo < s["pred_err_sd"] < sd_hi
    # chi-square(3) quantiles 9.348 and 0.2158: sd·sqrt(3/q)
    assert sd_lo == pytest.approx(s["pred_err_sd"] * (3 / 9.348404) ** 0.5, rel=1e-5)
    assert sd_hi == pytest.approx(s["pred_err_sd"] * (3 / 0.2157953) ** 0.5, rel=1e-5)
    assert s["coverage_90"] == pytest.approx(0.75)
    c_lo, c_hi = s["coverage_90_ci"]
    # Wilson: (p + z²/2n ± z sqrt(p(1−p)/n + z²/4n²)) / (1 + z²/n), z = 1.96, n = 4
    z, n, p = 1.959964, 4, 0.75
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / (1 + z * z / n)
    assert (c_lo, c_hi) == pytest.approx((centre - half, centre + half), rel=1e-5)


def test_intervals_are_null_where_there_is_too_little_to_say():
    s = prediction_scores([_ep(0.4, 0.41)])
    assert s["pred_bias_ci"] is None and s["pred_err_sd_ci"] is None
    assert s["coverage_90_ci"] is None


def test_interval_helpers_refuse_what_they_cannot_score():
    from bucketfill.core.errors import InputError
    from bucketfill.experiments.stats import mean_interval, proportion_interval, sd_interval

    for bad in ((5, 3), (-1, 3), (0, 0)):
        with pytest.raises(InputError):
            proportion_interval(*bad)
    for fn in (mean_interval, sd_interval):
        with pytest.raises(InputError):
            fn([1.0])


def test_foreseen_misses_are_the_episodes_whose_interval_excludes_the_target():
    def ep(fill, interval, target=0.95):
        return {**_ep(sum(interval) / 2, fill, interval=interval), "target": target}

    eps = [ep(0.94, [0.90, 0.99]),             # target inside: expected to hit
           ep(0.78, [0.77, 0.87]),             # out of reach from below, foreseen
           ep(0.99, [0.96, 1.02]),             # overfill foreseen (target below the interval)
           ep(0.97, [0.92, 0.98]),
           ep(None, [0.70, 0.80])]             # aborted: not scored
    s = prediction_scores(eps)
    assert s["foreseen_miss"] == 2
    # the others: errors −1 and +2 points
    assert s["rmse_unforeseen"] == pytest.approx(((1.0 + 4.0) / 2) ** 0.5)
    # no interval logged (a deterministic model): nothing to judge
    assert prediction_scores([{**_ep(0.9, 0.8), "target": 0.95}])["foreseen_miss"] is None


def test_no_foreseen_miss_leaves_the_rmse_of_every_episode():
    eps = [{**_ep(0.40, y, interval=[0.36, 0.44]), "target": 0.40} for y in (0.38, 0.43)]
    s = prediction_scores(eps)
    assert s["foreseen_miss"] == 0
    assert s["rmse_unforeseen"] == pytest.approx(((4.0 + 9.0) / 2) ** 0.5)
