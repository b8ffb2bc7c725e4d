"""Loading and reloading bundle sets: newest valid version active, failed reload keeps the old."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_fixtures import add_version, arm_state, break_version

from bucketfill.models.bundle import seal_manifest
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.service.app import create_app
from bucketfill.service.settings import ServiceSettings


def _client(model_dir: Path, **settings: object) -> TestClient:
    return TestClient(
        create_app(ServiceSettings(model_dir=model_dir, load_in_background=False, **settings))  # type: ignore[arg-type]
    )


def _predict(client: TestClient, bundle: ControllerBundle) -> dict:
    s = [0.0] * len(bundle.soil_names)
    u = np.asarray(bundle.action_bounds).mean(axis=1).tolist()
    item = {"soil_state": s, "action": u, **arm_state(bundle)}
    response = client.post("/v1/predict", json={"fill": [item]})
    assert response.status_code == 200, response.text
    return response.json()


def test_newest_version_is_active(model_dir: Path, bundle: ControllerBundle):
    add_version(model_dir, bundle.name, bundle.version, bundle.version + "-b")
    with _client(model_dir) as client:
        assert _predict(client, bundle)["model"]["version"] == bundle.version + "-b"


def test_invalid_newest_version_falls_back_to_older_at_start(
    model_dir: Path, bundle: ControllerBundle
):
    newer = add_version(model_dir, bundle.name, bundle.version, bundle.version + "-b")
    break_version(newer)
    with _client(model_dir) as client:
        assert _predict(client, bundle)["model"]["version"] == bundle.version
        versions = client.get(f"/v1/models/{bundle.name}").json()["versions"]
    assert versions[0]["version"] == bundle.version + "-b"
    assert versions[0]["status"] == "invalid"
    assert "manifest" in versions[0]["error"]
    assert versions[1] == {"version": bundle.version, "status": "active", "error": None}


def test_only_invalid_versions_leave_service_not_ready(model_dir: Path, bundle: ControllerBundle):
    break_version(model_dir / bundle.name / bundle.version)
    with _client(model_dir) as client:
        response = client.get("/readyz")
    assert response.status_code == 503
    assert "no valid model bundle set" in response.json()["error"]["message"]


def test_readiness_lists_active_models(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir) as client:
        response = client.get("/v2/health/ready")
    assert response.status_code == 200
    assert response.json() == {
        "status": "ready",
        "models": [{"name": bundle.name, "version": bundle.version}],
    }


def test_reload_swaps_in_new_version(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir) as client:
        add_version(model_dir, bundle.name, bundle.version, bundle.version + "-b")
        response = client.post(f"/v1/models/{bundle.name}/reload")
        assert response.status_code == 200, response.text
        assert response.json()["model"]["version"] == bundle.version + "-b"
        assert response.json()["previous_version"] == bundle.version
        assert _predict(client, bundle)["model"]["version"] == bundle.version + "-b"


def test_failed_reload_keeps_old_version_serving(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir) as client:
        break_version(add_version(model_dir, bundle.name, bundle.version, bundle.version + "-b"))
        response = client.post(f"/v1/models/{bundle.name}/reload")
        assert response.status_code == 409
        error = response.json()["error"]
        assert error["code"] == "reload_failed"
        assert f"version {bundle.version} keeps serving" in error["message"]
        assert _predict(client, bundle)["model"]["version"] == bundle.version


def test_failed_reload_is_counted(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir) as client:
        break_version(add_version(model_dir, bundle.name, bundle.version, bundle.version + "-b"))
        client.post(f"/v1/models/{bundle.name}/reload")
        text = client.get("/metrics").text
    assert f'bucketfill_model_reloads_total{{name="{bundle.name}",outcome="failed"}} 1.0' in text


def test_reload_with_mismatched_manifest_is_refused(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir) as client:
        shutil.copytree(
            model_dir / bundle.name / bundle.version, model_dir / bundle.name / "zz-renamed"
        )
        response = client.post(f"/v1/models/{bundle.name}/reload")
    assert response.status_code == 409
    assert "says it is" in response.json()["error"]["message"]


def test_reload_of_unknown_model_is_404(model_dir: Path):
    with _client(model_dir) as client:
        response = client.post("/v1/models/ghost/reload")
    assert response.status_code == 404
    assert response.json()["error"]["code"] == "model_not_found"


def test_reload_picks_up_a_new_model_name(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir) as client:
        target = model_dir / "second" / "v1"
        shutil.copytree(model_dir / bundle.name / bundle.version, target)
        manifest = json.loads((target / "manifest.json").read_text())
        manifest.update(name="second", version="v1")
        (target / "manifest.json").write_text(json.dumps(seal_manifest(manifest)))
        assert client.post("/v1/models/second/reload").status_code == 200
        names = [m["name"] for m in client.get("/v1/models").json()["models"]]
    assert sorted(names) == sorted([bundle.name, "second"])


def test_reload_refreshes_openapi_examples(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir) as client:
        add_version(model_dir, bundle.name, bundle.version, bundle.version + "-b")
        client.post(f"/v1/models/{bundle.name}/reload")
        doc = client.get("/openapi.json").json()
    media = doc["paths"]["/v1/predict"]["post"]["requestBody"]["content"]["application/json"]
    assert (bundle.version + "-b") in media["examples"]["default"]["summary"]


def test_auth_on_accepts_model_requests_with_token(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir, auth_tokens=["token-for-tests-1"]) as client:
        client.headers["Authorization"] = "Bearer token-for-tests-1"
        assert _predict(client, bundle)["model"]["name"] == bundle.name


def test_auth_on_refuses_reload_without_token(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir, auth_tokens=["token-for-tests-1"]) as client:
        response = client.post(f"/v1/models/{bundle.name}/reload")
    assert response.status_code == 401


def test_request_over_time_limit_gets_503_timeout(model_dir: Path, bundle: ControllerBundle):
    with _client(model_dir, request_timeout_s=1e-9) as client:
        body = {"soil_state": [0.0] * len(bundle.soil_names), **arm_state(bundle),
                "target_fill": 0.5}
        response = client.post("/v1/optimise-scoop", json=body)
        assert response.status_code == 503
        assert response.json()["error"]["code"] == "timeout"


def test_background_load_turns_ready(model_dir: Path, bundle: ControllerBundle):
    app = create_app(ServiceSettings(model_dir=model_dir, load_in_background=True))
    with TestClient(app) as client:
        assert app.state.registry.loaded.wait(timeout=120)
        assert client.get("/readyz").status_code == 200


@pytest.mark.parametrize("name", ["..", ".hidden", "a/b"])
def test_reload_refuses_path_like_names(model_dir: Path, name: str):
    with _client(model_dir) as client:
        response = client.post(f"/v1/models/{name}/reload")
    assert response.status_code == 404


def test_errors_name_files_relative_to_the_model_directory(model_dir: Path,
                                                           bundle: ControllerBundle):
    newer = bundle.version + "-b"
    break_version(add_version(model_dir, bundle.name, bundle.version, newer))
    where = f"{bundle.name}/{newer}: {bundle.name}/{newer}/manifest.json: unreadable manifest: "
    with _client(model_dir) as client:
        (listed,) = [v for v in client.get(f"/v1/models/{bundle.name}").json()["versions"]
                     if v["version"] == newer]
        response = client.post(f"/v1/models/{bundle.name}/reload")
    message = response.json()["error"]["message"]
    assert response.status_code == 409
    for text in (listed["error"], message):
        assert text.startswith(where)
        assert str(model_dir) not in text and str(model_dir.resolve()) not in text


def test_the_registry_forgets_version_directories_deleted_from_disk(model_dir: Path,
                                                                    bundle: ControllerBundle):
    newer = add_version(model_dir, bundle.name, bundle.version, bundle.version + "-b")
    break_version(newer)
    with _client(model_dir) as client:
        path = f"/v1/models/{bundle.name}"
        assert [v["version"] for v in client.get(path).json()["versions"]] == [
            newer.name, bundle.version]
        shutil.rmtree(newer)
        assert client.post(f"{path}/reload").status_code == 200
        assert client.get(path).json()["versions"] == [
            {"version": bundle.version, "status": "active", "error": None}]


def test_a_missing_model_directory_is_not_named_in_the_not_ready_answer(tmp_path: Path):
    missing = tmp_path / "nowhere" / "models"
    with _client(missing) as client:
        message = client.get("/readyz").json()["error"]["message"]
    assert message == "model directory …/models does not exist"
