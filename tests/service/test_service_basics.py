"""Service behaviour that needs no trained model: settings, health, errors, limits, request IDs."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from bucketfill.core.errors import InputError
from bucketfill.service.app import create_app
from bucketfill.service.auth import token_accepted
from bucketfill.service.settings import ServiceSettings, load_settings

TOKEN = "s3cret-token-1"


@pytest.fixture()
def empty_client(tmp_path: Path) -> Iterator[TestClient]:
    """An app over an empty model directory (never ready)."""
    settings = ServiceSettings(model_dir=tmp_path, load_in_background=False, max_body_bytes=2000)
    with TestClient(create_app(settings)) as client:
        yield client


def test_settings_read_prefixed_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    monkeypatch.setenv("BUCKETFILL_MODEL_DIR", str(tmp_path))
    monkeypatch.setenv("BUCKETFILL_PORT", "8123")
    monkeypatch.setenv("BUCKETFILL_TORCH_THREADS", "3")
    s = load_settings()
    assert (s.model_dir, s.port, s.torch_threads) == (tmp_path, 8123, 3)


def test_settings_split_comma_separated_tokens(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    monkeypatch.setenv("BUCKETFILL_AUTH_TOKENS", "first-token-a, second-token-b")
    s = load_settings(model_dir=tmp_path)
    assert s.auth_tokens == ["first-token-a", "second-token-b"]
    assert s.auth_enabled


def test_settings_accept_json_token_list(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    monkeypatch.setenv("BUCKETFILL_AUTH_TOKENS", '["only-token-x"]')
    assert load_settings(model_dir=tmp_path).auth_tokens == ["only-token-x"]


def test_settings_without_tokens_turn_auth_off(tmp_path: Path):
    assert not load_settings(model_dir=tmp_path).auth_enabled


def test_invalid_setting_raises_input_error_naming_it(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
):
    monkeypatch.setenv("BUCKETFILL_PORT", "not-a-port")
    with pytest.raises(InputError) as info:
        load_settings(model_dir=tmp_path)
    assert info.value.field == "port"
    assert "BUCKETFILL_PORT" in info.value.message


def test_short_auth_token_is_refused(tmp_path: Path):
    with pytest.raises(InputError) as info:
        load_settings(model_dir=tmp_path, auth_tokens=["short"])
    assert info.value.field == "auth_tokens"


def test_token_comparison_accepts_only_configured_tokens():
    tokens = ["alpha-token-1", "beta-token-22"]
    assert token_accepted("beta-token-22", tokens)
    assert not token_accepted("beta-token-2", tokens)
    assert not token_accepted("", tokens)


def test_liveness_answers_without_models(empty_client: TestClient):
    for path in ("/healthz", "/v2/health/live"):
        response = empty_client.get(path)
        assert (response.status_code, response.json()) == (200, {"status": "ok"})


def test_readiness_is_503_without_models(empty_client: TestClient):
    for path in ("/readyz", "/v2/health/ready"):
        response = empty_client.get(path)
        assert response.status_code == 503
        assert response.json()["error"]["code"] == "not_ready"
        assert "no model bundle sets found" in response.json()["error"]["message"]


def test_model_endpoint_is_503_while_not_ready(empty_client: TestClient):
    body = {"soil_state": [0.0, 0.0], "target_fill": 0.5, "remaining_stroke": 0.1}
    response = empty_client.post("/v1/decide-transition", json=body)
    assert response.status_code == 503
    assert response.json()["error"]["code"] == "not_ready"


def test_missing_model_directory_is_reported_by_readiness(tmp_path: Path):
    settings = ServiceSettings(model_dir=tmp_path / "absent", load_in_background=False)
    with TestClient(create_app(settings)) as client:
        error = client.get("/readyz").json()["error"]
    assert "does not exist" in error["message"]


def test_unknown_route_gets_404_in_error_shape(empty_client: TestClient):
    response = empty_client.get("/v1/no-such-thing")
    assert response.status_code == 404
    assert response.json() == {
        "error": {"code": "not_found", "message": "Not Found", "field": None}
    }


def test_wrong_method_gets_405_in_error_shape(empty_client: TestClient):
    response = empty_client.delete("/v1/predict")
    assert response.status_code == 405
    assert response.json()["error"]["code"] == "method_not_allowed"


def test_malformed_json_gets_422_in_error_shape(empty_client: TestClient):
    response = empty_client.post(
        "/v1/predict", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "invalid_input"
    assert response.json()["error"]["message"] == "request body is not valid JSON"


def test_body_that_is_not_utf8_gets_422(empty_client: TestClient):
    response = empty_client.post(
        "/v1/predict", content=b"\xff\xfe{", headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "invalid_input"


def test_nan_literal_is_refused_before_any_model(empty_client: TestClient):
    body = b'{"soil_state": [NaN, 0.0], "target_fill": 0.5}'
    response = empty_client.post(
        "/v1/optimise-scoop", content=body, headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "soil_state.0"


def test_infinite_target_is_refused(empty_client: TestClient):
    body = b'{"soil_state": [0.0, 0.0], "target_fill": Infinity}'
    response = empty_client.post(
        "/v1/optimise-scoop", content=body, headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "target_fill"


@pytest.mark.parametrize("target", [0.0, -0.1, 1.5000001, 3.0])
def test_target_outside_open_closed_range_is_refused(empty_client: TestClient, target: float):
    body = {"soil_state": [0.0, 0.0], "target_fill": target}
    response = empty_client.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "target_fill"


def test_soil_state_and_depth_map_together_are_refused(empty_client: TestClient):
    body = {"soil_state": [0.0], "depth_map": [[0.0]], "target_fill": 0.5}
    response = empty_client.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 422
    assert "exactly one of soil_state and depth_map" in response.json()["error"]["message"]


def test_string_number_is_refused(empty_client: TestClient):
    body = {"soil_state": ["0.5", 0.0], "target_fill": 0.5}
    response = empty_client.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "soil_state.0"


def test_unknown_field_is_refused(empty_client: TestClient):
    body = {"soil_state": [0.0, 0.0], "target_fill": 0.5, "tagret": 1}
    response = empty_client.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "tagret"


def test_body_over_declared_limit_gets_413(empty_client: TestClient):
    response = empty_client.post(
        "/v1/predict", content=b" " * 5000, headers={"content-type": "application/json"}
    )
    assert response.status_code == 413
    assert response.json()["error"]["code"] == "payload_too_large"


def test_chunked_body_over_limit_gets_413(empty_client: TestClient):
    def chunks() -> Iterator[bytes]:
        for _ in range(10):
            yield b" " * 500

    response = empty_client.post(
        "/v1/predict", content=chunks(), headers={"content-type": "application/json"}
    )
    assert response.status_code == 413
    assert response.json()["error"]["code"] == "payload_too_large"


def test_chunked_body_under_limit_reaches_validation(empty_client: TestClient):
    def chunks() -> Iterator[bytes]:
        yield b'{"fill": '
        yield b"[]}"

    response = empty_client.post(
        "/v1/predict", content=chunks(), headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert "at least one item" in response.json()["error"]["message"]


def test_request_id_is_echoed(empty_client: TestClient):
    response = empty_client.get("/healthz", headers={"X-Request-ID": "dig-42.scoop"})
    assert response.headers["X-Request-ID"] == "dig-42.scoop"


def test_request_id_is_made_when_missing(empty_client: TestClient):
    first = empty_client.get("/healthz").headers["X-Request-ID"]
    second = empty_client.get("/healthz").headers["X-Request-ID"]
    assert len(first) == 32 and first != second


def test_unsafe_request_id_is_replaced(empty_client: TestClient):
    response = empty_client.get("/healthz", headers={"X-Request-ID": "a b<script>"})
    assert response.headers["X-Request-ID"] != "a b<script>"
    assert len(response.headers["X-Request-ID"]) == 32


def test_request_id_is_on_error_responses(empty_client: TestClient):
    response = empty_client.post(
        "/v1/predict", content=b" " * 5000, headers={"X-Request-ID": "big-body-1"}
    )
    assert response.status_code == 413
    assert response.headers["X-Request-ID"] == "big-body-1"


def test_metrics_count_requests_by_route_template_and_status(empty_client: TestClient):
    empty_client.get("/v1/models/some-model")
    empty_client.post("/v1/predict", content=b" " * 5000)
    text = empty_client.get("/metrics").text
    assert (
        'bucketfill_http_request_duration_seconds_count{method="GET",route="/v1/models/{name}",'
        'status="503"} 1.0' in text
    )
    assert (
        'bucketfill_http_request_duration_seconds_count{method="POST",route="/v1/predict",'
        'status="413"} 1.0' in text
    )
    assert "bucketfill_http_requests_in_flight 1.0" in text  # the /metrics request itself


def test_health_stays_open_when_auth_is_on(tmp_path: Path):
    settings = ServiceSettings(model_dir=tmp_path, auth_tokens=[TOKEN], load_in_background=False)
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").status_code == 200
        assert client.get("/readyz").status_code == 503
        assert client.get("/metrics").status_code == 200


def test_missing_token_gets_401_when_auth_is_on(tmp_path: Path):
    settings = ServiceSettings(model_dir=tmp_path, auth_tokens=[TOKEN], load_in_background=False)
    with TestClient(create_app(settings)) as client:
        response = client.get("/v1/models")
    assert response.status_code == 401
    assert response.json()["error"]["code"] == "unauthorized"
    assert response.headers["WWW-Authenticate"].startswith("Bearer")


def test_wrong_token_gets_403_when_auth_is_on(tmp_path: Path):
    settings = ServiceSettings(model_dir=tmp_path, auth_tokens=[TOKEN], load_in_background=False)
    with TestClient(create_app(settings)) as client:
        response = client.get("/v1/models", headers={"Authorization": "Bearer wrong-token-9"})
    assert response.status_code == 403
    assert response.json()["error"]["code"] == "forbidden"


def test_right_token_passes_auth(tmp_path: Path):
    settings = ServiceSettings(model_dir=tmp_path, auth_tokens=[TOKEN], load_in_background=False)
    with TestClient(create_app(settings)) as client:
        response = client.get("/v1/models", headers={"Authorization": f"Bearer {TOKEN}"})
    assert response.status_code == 503  # past auth; nothing loaded


def test_openapi_documents_error_shape_for_validation(empty_client: TestClient):
    doc = empty_client.get("/openapi.json").json()
    ref = doc["paths"]["/v1/predict"]["post"]["responses"]["422"]["content"]["application/json"]
    assert ref["schema"]["$ref"].endswith("/ErrorResponse")


def test_torch_thread_limit_applies_in_worker_threads():
    import threading

    import torch

    from bucketfill.service.routes import _limit_torch_threads

    seen: list[int] = []

    wanted = torch.get_num_threads() + 1  # differs from what a new thread starts with

    def worker() -> None:
        _limit_torch_threads(wanted)
        seen.append(torch.get_num_threads())

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert seen == [wanted]
