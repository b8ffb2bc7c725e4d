"""Fixtures of the end-to-end tests: a real bundle set trained on simulator trials, served by
``bucketfill serve`` under uvicorn on 127.0.0.1.

The bundle is small so that it trains in seconds: 60 collected trials, 100 fill points, 200
soil points; built once per session under pytest's base temporary directory.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from bucketfill.experiments.demo import serve

E2E_TRIALS = 60
E2E_FILL_POINTS = 100
E2E_SOIL_POINTS = 200
E2E_MODEL = "e2e"


@pytest.fixture(scope="session")
def e2e_model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A bundle root ``ROOT/e2e/<version>/`` trained on simulator trials."""
    from bucketfill.models.training import TrainConfig, train_bundle_set
    from bucketfill.sim.collector import collect

    base = tmp_path_factory.getbasetemp() / "e2e-bundle"
    root = base / "models"
    if not (root / E2E_MODEL).is_dir():
        collect(base / "trials", E2E_TRIALS, seed=0, progress=False)
        train_bundle_set(base / "trials", root, name=E2E_MODEL, version="v0001",
                         config=TrainConfig(fill_points=E2E_FILL_POINTS,
                                            soil_points=E2E_SOIL_POINTS, seed=0))
    return root


@pytest.fixture(scope="module")
def service_url(e2e_model_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The base URL of a service serving the e2e bundle (one per test module)."""
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    with serve(e2e_model_dir, timeout_s=120.0, log_path=log) as (url, _proc):
        yield url
