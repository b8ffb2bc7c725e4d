"""Fixtures of the end-to-end tests: a real bundle set trained on simulator trials, served by
``bucketfill serve`` under uvicorn on 127.0.0.1.

The bundle is small so that it trains in seconds: 60 collected trials, 100 fill points, 200
soil points, seed 0. That is the service tests' bundle set (``tests/service/service_fixtures``),
so it is trained once per session for both (and for every xdist worker): this fixture takes a
copy of it named ``e2e`` (manifest renamed and sealed again; the models are the same bytes
``bucketfill train --name e2e`` writes from those trials).
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))

from service_fixtures import (
    FILL_POINTS,
    N_TRIALS,
    NAME,
    SOIL_POINTS,
    VERSION,
    build_bundle_root,
)

from bucketfill.experiments.demo import serve
from bucketfill.models.bundle import seal_manifest

E2E_TRIALS = 60
E2E_FILL_POINTS = 100
E2E_SOIL_POINTS = 200
E2E_MODEL = "e2e"


@pytest.fixture(scope="session")
def e2e_model_dir(shared_build: Callable[[str], AbstractContextManager[Path]]) -> Path:
    """A bundle root ``ROOT/e2e/<version>/`` trained on simulator trials."""
    assert (N_TRIALS, FILL_POINTS, SOIL_POINTS) == (E2E_TRIALS, E2E_FILL_POINTS, E2E_SOIL_POINTS)
    with shared_build("service-bundle") as base:
        source = build_bundle_root(base) / NAME / VERSION
    with shared_build("e2e-bundle") as base:
        root = base / "models"
        target = root / E2E_MODEL / VERSION
        if not target.is_dir():
            part = target.with_name(f".{VERSION}.part")
            shutil.rmtree(part, ignore_errors=True)
            shutil.copytree(source, part)
            manifest = json.loads((part / "manifest.json").read_text())
            assert manifest["name"] == NAME
            manifest["name"] = E2E_MODEL
            (part / "manifest.json").write_text(json.dumps(seal_manifest(manifest)))
            part.rename(target)
    return root


@pytest.fixture(scope="module")
def service_url(e2e_model_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The base URL of a service serving the e2e bundle (one per test module)."""
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    with serve(e2e_model_dir, timeout_s=120.0, log_path=log) as (url, _proc):
        yield url
