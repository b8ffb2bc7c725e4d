"""The learning curves' fresh test trials: the paired NLPD gain and the checks on the trials."""

import math

import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.experiments.learning_curves import nlpd_gain, run_learning_curves
from bucketfill.experiments.settings import LearningCurveSettings
from bucketfill.sim.collector import collect


def test_nlpd_gain_is_the_mean_per_point_difference_with_its_standard_error() -> None:
    vh = np.array([1.0, 2.0, 0.5, 1.5])
    ho = np.array([0.8, 1.0, 0.6, 1.2])  # log densities: VHGPR higher, i.e. better
    gain, se = nlpd_gain(vh, ho)
    d = vh - ho  # +0.2, +1.0, −0.1, +0.3
    assert gain == pytest.approx(0.35)
    assert se == pytest.approx(np.std(d, ddof=1) / 2.0)
    assert nlpd_gain(ho, vh)[0] == pytest.approx(-0.35)
    with pytest.raises(InputError, match="at least 2 points"):
        nlpd_gain(np.array([1.0]), np.array([0.5]))


@pytest.mark.parametrize(("kw", "field"), [({"fresh_trials": 1}, "fresh_trials"),
                                           ({"fresh_trials": -3}, "fresh_trials"),
                                           ({"fresh_seed": -1}, "fresh_seed")])
def test_bad_fresh_settings_are_refused(kw, field) -> None:
    with pytest.raises(InputError) as err:
        LearningCurveSettings(**kw)
    assert err.value.field == field
    assert LearningCurveSettings().fresh_trials == 250
    assert LearningCurveSettings(fresh_trials=0).fresh_trials == 0


def test_fresh_trials_that_repeat_the_datas_worlds_are_refused(tmp_path) -> None:
    data = tmp_path / "data"
    collect(data, 12, seed=7, progress=False)
    s = LearningCurveSettings(fill_sizes=(5,), soil_sizes=(10,), fresh_trials=4,
                              fresh_seed=7)  # the data's own seed: the same world seeds
    with pytest.raises(InputError) as err:
        run_learning_curves(tmp_path / "out", s, data=data, progress=False)
    assert err.value.field == "fresh_seed" and "share" in err.value.message
    assert not (tmp_path / "out" / "learning_curves.json").exists()


def test_fresh_scores_are_reported_beside_the_held_out_ones(tmp_path) -> None:
    data = tmp_path / "data"
    collect(data, 16, seed=7, progress=False)
    s = LearningCurveSettings(fill_sizes=(6,), soil_sizes=(12,), fresh_trials=5, fresh_seed=8)
    res = run_learning_curves(tmp_path / "out", s, data=data, progress=False)
    assert res["n_fresh"]["fill"] == 5
    fill = res["curves"]["fill"]
    for kind in ("vhgpr", "homoscedastic"):
        assert math.isfinite(fill[kind]["fresh_nlpd"][0])
        assert math.isfinite(fill[kind]["nlpd"][0])
    g = res["gains"]["fill"]
    assert g["fresh_nlpd_gain"][0] == pytest.approx(
        fill["homoscedastic"]["fresh_nlpd"][0] - fill["vhgpr"]["fresh_nlpd"][0])


def test_fresh_trials_leave_the_training_subsets_and_held_out_scores_as_they_were(tmp_path
                                                                                  ) -> None:
    data = tmp_path / "data"
    collect(data, 16, seed=7, progress=False)
    base = dict(fill_sizes=(6,), soil_sizes=(12,), max_eval_points=8)
    without = run_learning_curves(tmp_path / "a", LearningCurveSettings(**base, fresh_trials=0),
                                  data=data, progress=False)
    with_fresh = run_learning_curves(tmp_path / "b", LearningCurveSettings(
        **base, fresh_trials=6, fresh_seed=8), data=data, progress=False)
    for model in ("fill", "pc1", "pc2"):
        for kind in ("vhgpr", "homoscedastic"):
            assert with_fresh["curves"][model][kind]["nlpd"] == pytest.approx(
                without["curves"][model][kind]["nlpd"], rel=1e-9)
    assert with_fresh["n_fresh"]["soil"] == 8  # capped at max_eval_points
    assert without["gains"]["fill"]["fresh_nlpd_gain"] == [None]
