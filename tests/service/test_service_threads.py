"""The torch threads of a request's model work: the solo rule (``solo_torch_threads``)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_fixtures import arm_state

from bucketfill.core.errors import InputError
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.service import routes
from bucketfill.service.app import create_app
from bucketfill.service.settings import ServiceSettings, load_settings


def test_solo_threads_are_off_by_default_and_0_means_the_cpus_per_worker(tmp_path: Path):
    cpus = len(os.sched_getaffinity(0))
    assert load_settings(model_dir=tmp_path).solo_threads() == 1  # torch_threads: rule off
    assert load_settings(model_dir=tmp_path, torch_threads=3).solo_threads() == 3
    auto = {"model_dir": tmp_path, "solo_torch_threads": 0}
    assert load_settings(**auto).solo_threads() == max(1, cpus)
    assert load_settings(**auto, workers=2 * cpus).solo_threads() == 1
    assert load_settings(**auto, workers=2 * cpus, torch_threads=3).solo_threads() == 3
    assert load_settings(model_dir=tmp_path, solo_torch_threads=5).solo_threads() == 5
    assert load_settings(model_dir=tmp_path, solo_torch_threads=2,
                         torch_threads=4).solo_threads() == 4  # at least torch_threads


def test_solo_threads_are_read_from_the_environment_and_checked(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
):
    monkeypatch.setenv("BUCKETFILL_SOLO_TORCH_THREADS", "3")
    assert load_settings(model_dir=tmp_path).solo_threads() == 3
    monkeypatch.setenv("BUCKETFILL_SOLO_TORCH_THREADS", "0")
    assert load_settings(model_dir=tmp_path).solo_threads() == load_settings(
        model_dir=tmp_path, solo_torch_threads=0).solo_threads() >= 1  # 0: by the CPUs
    monkeypatch.setenv("BUCKETFILL_SOLO_TORCH_THREADS", "-1")
    with pytest.raises(InputError) as err:
        load_settings(model_dir=tmp_path)
    assert err.value.field == "solo_torch_threads"
    assert "BUCKETFILL_SOLO_TORCH_THREADS" in str(err.value)


@pytest.fixture()
def counted(bundle_root: Path, monkeypatch: pytest.MonkeyPatch
            ) -> Iterator[tuple[TestClient, list[int]]]:
    seen: list[int] = []
    monkeypatch.setattr(routes, "_limit_torch_threads", seen.append)
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False,
                               torch_threads=1, solo_torch_threads=4)
    with TestClient(create_app(settings)) as client:
        yield client, seen


def _predict(client: TestClient, bundle: ControllerBundle) -> int:
    X = bundle.fill_model.train_X
    body = {"fill": [{"soil_state": [float(v) for v in X[0, : bundle.n_soil]],
                      "action": [float(v) for v in X[0, -3:]], **arm_state(bundle)}]}
    return client.post("/v1/predict", json=body).status_code


def test_a_lone_request_takes_the_solo_threads(counted, bundle: ControllerBundle):
    client, seen = counted
    assert _predict(client, bundle) == 200
    assert seen == [4]


def test_a_request_beside_running_model_work_takes_torch_threads(
    counted, bundle: ControllerBundle, monkeypatch: pytest.MonkeyPatch
):
    client, seen = counted
    admission = client.app.state.admission  # type: ignore[attr-defined]
    monkeypatch.setattr(admission, "running_total", lambda: 2)  # another request runs
    assert _predict(client, bundle) == 200
    assert seen == [1]
