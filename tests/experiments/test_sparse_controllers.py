"""Sparse-VHGPR bundle sets as experiment controllers: the model kinds the experiments know, the
closed-loop settings that name them, and ``bucketfill experiment closed-loop --bundles ROOT``
deciding with a ``ROOT/sparse-vhgpr`` set trained by ``bucketfill train --model sparse-vhgpr``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bucketfill.cli import main
from bucketfill.core.errors import InputError
from bucketfill.experiments.data import DEFAULT_KINDS, MODEL_KINDS, load_controllers
from bucketfill.experiments.settings import CONTROLLERS, ClosedLoopSettings
from bucketfill.models.training import MODEL_KINDS as TRAINABLE_KINDS
from bucketfill.sim.collector import collect


def test_the_experiments_know_every_trainable_model_kind() -> None:
    assert set(MODEL_KINDS) == set(TRAINABLE_KINDS)
    assert "sparse-vhgpr" in MODEL_KINDS
    # what runs when nothing is named stays the exact and homoscedastic GPs and the heuristic
    assert DEFAULT_KINDS == ("vhgpr", "homoscedastic")
    assert ClosedLoopSettings().controllers == CONTROLLERS == ("vhgpr", "homoscedastic",
                                                               "heuristic")


def test_closed_loop_settings_name_a_sparse_controller() -> None:
    s = ClosedLoopSettings(controllers=("vhgpr", "sparse-vhgpr", "heuristic"))
    assert s.controllers == ("vhgpr", "sparse-vhgpr", "heuristic")
    for bad in (("sparse",), ("sparse-vhgpr", "sparse-vhgpr")):
        with pytest.raises(InputError) as info:
            ClosedLoopSettings(controllers=bad)
        assert info.value.field == "controllers"


@pytest.fixture(scope="module")
def sparse_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A bundle root holding one tiny sparse-vhgpr set (20 trials, M = 8, 30 Adam steps)."""
    base = tmp_path_factory.mktemp("sparse-controllers")
    collect(base / "trials", 20, seed=4, progress=False)
    root = base / "bundles"
    code = main(["train", "--data", str(base / "trials"), "--out", str(root),
                 "--name", "sparse-vhgpr", "--model", "sparse-vhgpr", "--inducing", "8",
                 "--sparse-steps", "30", "--fill-points", "16", "--soil-points", "60"])
    assert code == 0
    return root


@pytest.mark.slow
def test_load_controllers_finds_the_sparse_set_and_checks_its_kind(sparse_root: Path) -> None:
    bundle = load_controllers(sparse_root, ["sparse-vhgpr"])["sparse-vhgpr"]
    assert bundle.model_kind == "sparse-vhgpr"
    with pytest.raises(InputError, match="no bundle set named 'vhgpr'"):
        load_controllers(sparse_root)  # the default kinds are not there


@pytest.mark.slow
def test_closed_loop_decides_with_a_sparse_bundle_set(sparse_root: Path, tmp_path: Path
                                                      ) -> None:
    out = tmp_path / "report"
    code = main(["experiment", "closed-loop", "--out", str(out), "--bundles", str(sparse_root),
                 "--controllers", "sparse-vhgpr,heuristic", "--episodes", "2",
                 "--targets", "0.65", "--samples", "8", "--bootstrap", "50", "--no-progress"])
    assert code == 0
    result = json.loads((out / "closed_loop.json").read_text())
    row = result["sparse-vhgpr"]["65"]
    assert row["n"] == 2
    assert 0.0 < row["mean"] < 150.0  # percent of struck capacity
    assert row["coverage_90"] is not None  # a GP controller's predictive interval
    details = json.loads((out / "closed_loop_details.json").read_text())
    eps = [e for e in details["episodes"] if e["controller"] == "sparse-vhgpr"]
    assert len(eps) == 2 and all(e["predicted_sd"] > 0 for e in eps)
    assert details["bundles"]["sparse-vhgpr"]["name"] == "sparse-vhgpr"
