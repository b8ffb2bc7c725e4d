"""Per-target statistics and bootstrap intervals of the closed-loop experiment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.experiments.settings import StatsSettings
from bucketfill.experiments.stats import STAT_NAMES, paired_difference, summarise


@pytest.fixture()
def fills() -> np.ndarray:
    return np.random.default_rng(4).normal(0.62, 0.07, 25)


def test_summary_is_in_percent_with_sample_std(fills) -> None:
    st = summarise(fills, 0.65)
    assert st["n"] == 25
    assert st["mean"] == pytest.approx(100 * fills.mean())
    assert st["std"] == pytest.approx(100 * fills.std(ddof=1))


def test_rmse_matches_std_and_bias_identity(fills) -> None:
    st = summarise(fills, 0.65)
    n = st["n"]
    assert st["rmse"] ** 2 == pytest.approx(st["std"] ** 2 * (n - 1) / n
                                            + (st["mean"] - 65.0) ** 2)


def test_within_10_counts_the_band_inclusively() -> None:
    st = summarise([0.30, 0.50, 0.501, 0.45], 0.40)
    assert st["within_10"] == pytest.approx(3 / 4)


def test_bootstrap_intervals_contain_the_point_estimates(fills) -> None:
    st = summarise(fills, 0.65)
    for k in STAT_NAMES:
        lo, hi = st["ci"][k]
        assert lo <= st[k] <= hi, k
        assert lo < hi, k


def test_bootstrap_is_reproducible_from_its_seed(fills) -> None:
    a = summarise(fills, 0.65, StatsSettings(seed=2))
    b = summarise(fills, 0.65, StatsSettings(seed=2))
    c = summarise(fills, 0.65, StatsSettings(seed=3))
    assert a["ci"] == b["ci"]
    assert a["ci"] != c["ci"]


def test_wider_level_gives_a_wider_interval(fills) -> None:
    narrow = summarise(fills, 0.65, StatsSettings(level=0.8))["ci"]["rmse"]
    wide = summarise(fills, 0.65, StatsSettings(level=0.99))["ci"]["rmse"]
    assert wide[0] <= narrow[0] and wide[1] >= narrow[1]


def test_single_episode_has_zero_std() -> None:
    st = summarise([0.5], 0.4)
    assert st["std"] == 0.0 and st["rmse"] == pytest.approx(10.0)


def test_no_episodes_gives_nan_statistics() -> None:
    st = summarise([], 0.4)
    assert st["n"] == 0 and all(math.isnan(st[k]) for k in STAT_NAMES)


def test_non_finite_fills_are_refused() -> None:
    with pytest.raises(InputError, match="fills"):
        summarise([0.4, float("nan")], 0.4)


def test_paired_difference_is_negative_when_the_first_is_closer(fills) -> None:
    better = 0.65 + 0.3 * (fills - 0.65)
    d = paired_difference(better, fills, 0.65)
    assert d["rmse_diff"] < 0
    assert d["ci"][0] <= d["rmse_diff"] <= d["ci"][1]
    assert d["p_better"] == pytest.approx(1.0)


def test_paired_difference_refuses_unequal_lengths() -> None:
    with pytest.raises(InputError, match="same non-zero length"):
        paired_difference([0.4, 0.5], [0.4], 0.4)
