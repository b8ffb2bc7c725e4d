"""``bucketfill train --model sparse-vhgpr``: a bundle set of SparseVHGPR models that the service
serves unchanged and the controller decides with."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from fastapi.testclient import TestClient

from bucketfill.cli import cli as cli_main
from bucketfill.core.errors import InputError
from bucketfill.models import SparseVHGPR
from bucketfill.models.bundleset import ControllerBundle, find_bundle_sets
from bucketfill.models.training import TrainConfig, train_bundle_set
from bucketfill.service.app import create_app
from bucketfill.service.settings import ServiceSettings
from bucketfill.sim.collector import collect

ARGS = ["--model", "sparse-vhgpr", "--inducing", "12", "--sparse-steps", "80",
        "--fill-points", "60", "--soil-points", "150", "--holdout", "0.25", "--name", "fleet"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("trials")
    collect(out, 24, seed=5, progress=False)
    return out


@pytest.fixture(scope="module")
def trained(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("bundles")
    result = CliRunner().invoke(cli_main, ["train", "--data", str(data_dir), "--out", str(root),
                                           *ARGS], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    return root, report


def test_train_writes_a_bundle_set_of_sparse_models(trained) -> None:
    root, report = trained
    versions = find_bundle_sets(root)["fleet"]
    bundle = ControllerBundle.load(versions[-1])
    assert Path(report["bundle"]) == versions[-1]
    assert bundle.model_kind == "sparse-vhgpr"
    models = [bundle.fill_model, *bundle.soil_models]
    assert all(isinstance(m, SparseVHGPR) for m in models)
    assert [m.num_inducing_used for m in models] == [12, 12, 12]
    assert all(m.fit_report["stages"]["adam"]["iterations"] == 80 for m in models)
    fill = report["metrics"]["fill"]
    assert fill["n_train"] <= 60 and np.isfinite(fill["nlpd"]) and fill["nmse"] < 1.0


def test_the_service_serves_it_and_decides_a_transition(trained) -> None:
    root, _ = trained
    bundle = ControllerBundle.load(find_bundle_sets(root)["fleet"][-1])
    X = np.asarray(bundle.fill_model.train_X)
    s = X[len(X) // 2, :bundle.n_soil].tolist()
    arm = {"penetration_depth": 0.02, "dragged_length": 2 * bundle.drag_step}
    body = {"soil_state": s, **arm, "target_fill": 0.7,
            "remaining_stroke": 3 * bundle.drag_step, "samples": 8}
    settings = ServiceSettings(model_dir=root, load_in_background=False)
    with TestClient(create_app(settings)) as client:
        info = client.get("/v1/models").json()
        response = client.post("/v1/decide-transition", json=body)
    assert response.status_code == 200, response.text
    assert "sparse-vhgpr" in json.dumps(info)
    data = response.json()
    ref = bundle.decide_transition(np.array(s), 0.7, 3 * bundle.drag_step, k=8,
                                   depth=0.02, dragged=2 * bundle.drag_step)
    assert data["decision"] == ref.decision in ("scoop", "drag")
    assert data["scoop_cost"] == pytest.approx(ref.scoop_cost, rel=1e-6)
    assert len(data["drag_options"]) == len(ref.drag_options) == 3
    assert all(np.isfinite(o["cost"]) for o in data["drag_options"])


def test_train_refuses_a_bad_inducing_count(data_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="inducing points"):
        train_bundle_set(data_dir, tmp_path, config=TrainConfig(model_kind="sparse-vhgpr",
                                                                inducing_points=0))
    result = CliRunner().invoke(cli_main, ["train", "--data", str(data_dir), "--out",
                                           str(tmp_path), "--model", "sparse-vhgpr",
                                           "--inducing", "0"])
    assert result.exit_code == 2 and "--inducing" in result.output
    assert not any(tmp_path.iterdir())
