"""The noise ceiling: its gain formulas, the rebuilt pre-scoop world, and one tiny run."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from bucketfill.cli import main
from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.experiments.data import world_params
from bucketfill.experiments.noise_ceiling import (
    NoiseCeilingSettings,
    gain,
    gain_from_logs,
    log_var_bias,
    replay_fills,
)
from bucketfill.sim.collector import check_replay, collect, world_before_scoop


@pytest.fixture(scope="module")
def trials(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("nc") / "trials"
    collect(path, 30, seed=5)
    return path


def test_gain_is_zero_for_a_constant_variance_and_matches_two_levels() -> None:
    assert gain(np.full(7, 0.3)) == pytest.approx(0.0, abs=1e-15)
    a, b = 1e-4, 9e-4
    expected = 0.5 * (math.log((a + b) / 2) - 0.5 * (math.log(a) + math.log(b)))
    assert gain(np.array([a, b, a, b])) == pytest.approx(expected, rel=1e-12)
    assert expected > 0.1
    v = np.array([a, b])
    assert gain_from_logs(np.log(v), float(v.mean())) == pytest.approx(gain(v), rel=1e-12)


def test_log_var_bias_matches_monte_carlo() -> None:
    rng = np.random.default_rng(0)
    for r in (4, 16):
        x = rng.normal(0.0, 2.0, size=(200_000, r))
        mc = float(np.mean(np.log(x.var(axis=1, ddof=1) / 4.0)))
        assert log_var_bias(r) == pytest.approx(mc, abs=0.01)
    assert log_var_bias(16) < -0.05  # large enough to matter against a 0.05-nat goal


def test_the_rebuilt_world_replays_the_recorded_scoop(trials: Path) -> None:
    params = world_params(trials)
    for rec in list(TrialDataset(trials))[:6]:
        world = world_before_scoop(rec, params)
        check_replay(rec, world)  # the recorded true fill, to 1e-9
    moved = dataclasses.replace(rec, u=rec.u + np.array([0.0, 0.01, 0.0]))
    with pytest.raises(InputError, match="does not replay"):
        check_replay(moved, world_before_scoop(moved, params))
    bare = dataclasses.replace(rec, meta={})
    with pytest.raises(InputError, match="no true fill"):
        check_replay(bare, world)


def test_replays_are_seeded_and_scatter(trials: Path) -> None:
    params = world_params(trials)
    rec = next(iter(TrialDataset(trials)))
    a = replay_fills(rec, params, 5, seed=1)
    assert np.array_equal(a, replay_fills(rec, params, 5, seed=1))
    assert not np.array_equal(a, replay_fills(rec, params, 5, seed=2))
    assert a.std() > 0
    # the replays scatter around the recorded true fill, not somewhere else
    assert abs(a.mean() - rec.meta["true_fill_factor"]) < 5 * a.std() + 1e-3


def test_settings_reject_bad_values() -> None:
    with pytest.raises(InputError, match="replays"):
        NoiseCeilingSettings(replays=2)
    with pytest.raises(InputError, match="holdout"):
        NoiseCeilingSettings(holdout=0.9)


@pytest.mark.slow
def test_cli_run_writes_the_ceilings_it_reports(trials: Path, tmp_path: Path) -> None:
    out = tmp_path / "nc"
    code = main(["experiment", "noise-ceiling", "--out", str(out), "--data", str(trials),
                 "--replays", "4", "--fill-points", "20", "--seed", "2", "--no-progress"])
    assert code == 0
    res = json.loads((out / "noise_ceiling.json").read_text())
    assert (out / "noise_ceiling.png").stat().st_size > 0
    assert res["n_holdout_trials"] == 6 and len(res["trials"]) == 6
    sd = np.array([t["true_sd"] for t in res["trials"]])
    w2 = res["weighing_sd"] ** 2
    v = sd**2 + w2
    expected = gain_from_logs(np.log(v) - log_var_bias(4), float(v.mean()))
    assert res["ceilings"]["oracle"]["gain"] == pytest.approx(expected, rel=1e-9)
    lo, hi = res["ceilings"]["oracle"]["ci95"]
    assert lo <= res["ceilings"]["oracle"]["gain"] <= hi
    assert res["weighing_sd"] > 0
    for kind in ("vhgpr", "homoscedastic"):
        assert math.isfinite(res["models"][kind]["nlpd"])
    g = res["ceilings"]["vhgpr_over_homoscedastic"]["gain"]
    assert g == pytest.approx(res["models"]["homoscedastic"]["nlpd"]
                              - res["models"]["vhgpr"]["nlpd"], abs=1e-9)


def test_cli_refuses_a_folder_without_trials(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    code = main(["experiment", "noise-ceiling", "--out", str(tmp_path / "o"), "--data",
                 str(empty), "--no-progress"])
    assert code != 0
