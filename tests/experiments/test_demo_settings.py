"""The demo's sizes: by default the fill model is fitted on every training trial's scoop."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bucketfill.core.errors import InputError
from bucketfill.experiments.demo import DemoSettings
from bucketfill.models.training import TrainConfig, train_bundle_set
from bucketfill.sim.collector import collect


def test_demo_defaults_fit_the_fill_model_on_all_of_600_trials() -> None:
    s = DemoSettings()
    assert (s.train_trials, s.fill_points, s.soil_points, s.episodes) == (600, None, 500, 10)
    assert s.fill_points_used() == 600
    assert DemoSettings(fill_points=250).fill_points_used() == 250


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_demo_fill_points_must_be_a_positive_integer_or_none(bad: object) -> None:
    with pytest.raises(InputError, match="fill_points"):
        DemoSettings(fill_points=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(("fill_points", "expected"), [(None, 9), (5, 5)])
def test_default_fill_points_keep_every_training_scoop(tmp_path: Path, fill_points: int | None,
                                                       expected: int) -> None:
    # 12 trials, 3 held out: the default keeps the 9 training scoops, a number caps them
    data = tmp_path / "trials"
    collect(data, 12, seed=5, progress=False)
    s = DemoSettings(train_trials=12, fill_points=fill_points, soil_points=30)
    path = train_bundle_set(data, tmp_path / "models", name="demo",
                            config=TrainConfig(fill_points=s.fill_points_used(),
                                               soil_points=s.soil_points, holdout=0.25, seed=0))
    metrics = json.loads((path / "manifest.json").read_text())["metrics"]
    assert metrics["fill"]["n_train"] == expected
    assert metrics["fill"]["n_test"] == 3


@pytest.mark.parametrize("bad", [1, -1, True, 3.0])
def test_demo_replays_must_be_zero_or_at_least_two(bad: object) -> None:
    with pytest.raises(InputError, match="replays must be 0"):
        DemoSettings(replays=bad)  # type: ignore[arg-type]
    assert DemoSettings().replays == 16 and DemoSettings(replays=0).replays == 0
