"""HTTP tests of the model service with a real bundle set trained on simulator data.

Each answer is compared with the same ControllerBundle call made directly: the service must
add no math of its own, only validation and shaping. The bundle's fill model reads the arm's
state (``fill_inputs`` ``"proprio"``), so every fill, scoop and decision request carries
``penetration_depth`` and ``dragged_length`` (those of the training point whose soil state it
sends), and the bundle is called with the same ``depth`` and ``dragged``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from service_fixtures import arm_state, bundle_arm

from bucketfill.core.geometry import scoop_trajectory
from bucketfill.models.bundleset import ControllerBundle


def _soil(bundle: ControllerBundle) -> list[float]:
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    return X[len(X) // 2, : len(bundle.soil_names)].tolist()


def _mid_action(bundle: ControllerBundle) -> list[float]:
    return np.asarray(bundle.action_bounds).mean(axis=1).tolist()


def _arm(bundle: ControllerBundle) -> dict[str, float]:
    """``penetration_depth`` and ``dragged_length`` of the training point of :func:`_soil`."""
    return arm_state(bundle)


def sample_value(client: TestClient, metric: str, /, **labels: str) -> float:
    """The value of the Prometheus sample ``metric`` with ``labels`` (0 when absent)."""
    for family in text_string_to_metric_families(client.get("/metrics").text):
        for sample in family.samples:
            if sample.name == metric and all(sample.labels.get(k) == v for k, v in labels.items()):
                return float(sample.value)
    return 0.0


def _post(client: TestClient, path: str, body: dict[str, Any]) -> dict[str, Any]:
    response = client.post(path, json=body)
    assert response.status_code == 200, response.text
    data: dict[str, Any] = response.json()
    return data


# --------------------------------------------------------------------------- predict
def test_predict_fill_equals_bundle_prediction(client: TestClient, bundle: ControllerBundle):
    s, u, arm = _soil(bundle), _mid_action(bundle), _arm(bundle)
    data = _post(client, "/v1/predict", {"fill": [{"soil_state": s, "action": u, **arm}]})
    ref = bundle.predict_fill(np.array([s]), np.array([u]), **bundle_arm(arm))
    got = data["fill"][0]
    assert got["mean"] == pytest.approx(float(ref.mean[0]), rel=1e-12)
    assert got["variance"] == pytest.approx(float(ref.var[0]), rel=1e-12)
    assert got["latent"] == pytest.approx(
        {"a": ref.a[0], "c2": ref.c2[0], "mu": ref.mu[0], "s2": ref.s2[0]}, rel=1e-12
    )


def test_predict_interval_is_central_at_requested_probability(
    client: TestClient, bundle: ControllerBundle
):
    arm = _arm(bundle)
    body = {"fill": [{"soil_state": _soil(bundle), "action": _mid_action(bundle), **arm}],
            "interval": 0.8}
    got = _post(client, "/v1/predict", body)["fill"][0]
    pred = bundle.predict_fill(np.array([_soil(bundle)]), np.array([_mid_action(bundle)]),
                               **bundle_arm(arm))
    lower, upper = pred.interval(0.8)
    assert got["interval"]["probability"] == 0.8
    assert got["interval"]["method"] == "gauss-hermite-mixture"
    assert got["interval"]["lower"] == pytest.approx(lower[0], rel=1e-12)
    assert got["interval"]["upper"] == pytest.approx(upper[0], rel=1e-12)
    # central: symmetric about the mean of the symmetric mixture
    assert got["mean"] - got["interval"]["lower"] == pytest.approx(
        got["interval"]["upper"] - got["mean"], rel=1e-9)


def test_predict_soil_equals_bundle_prediction(client: TestClient, bundle: ControllerBundle):
    s = _soil(bundle)
    v = 2 * bundle.drag_step
    data = _post(client, "/v1/predict", {"soil": [{"soil_state": s, "drag_length": v}]})
    mean, var = bundle.predict_soil(np.array([s]), np.array([v]))
    assert data["soil"][0]["mean"] == pytest.approx(mean[0].tolist(), rel=1e-12)
    assert data["soil"][0]["variance"] == pytest.approx(var[0].tolist(), rel=1e-12)
    assert data["soil_names"] == bundle.soil_names


def test_predict_batches_keep_their_order(client: TestClient, bundle: ControllerBundle):
    bounds = np.asarray(bundle.action_bounds)
    U = [bounds[:, 0].tolist(), bounds.mean(axis=1).tolist(), bounds[:, 1].tolist()]
    s, arm = _soil(bundle), _arm(bundle)
    data = _post(client, "/v1/predict",
                 {"fill": [{"soil_state": s, "action": u, **arm} for u in U]})
    ref = bundle.predict_fill(np.array([s] * 3), np.array(U), **bundle_arm(arm))
    assert [f["mean"] for f in data["fill"]] == pytest.approx(ref.mean.tolist(), rel=1e-12)


def test_predict_encodes_depth_map_with_bundle_pca(client: TestClient, bundle: ControllerBundle):
    h, w = bundle.depth_map_shape
    depth_map = np.linspace(-0.05, 0.05, h * w).reshape(h, w)
    u, arm = _mid_action(bundle), _arm(bundle)
    by_map = _post(
        client, "/v1/predict", {"fill": [{"depth_map": depth_map.tolist(), "action": u, **arm}]}
    )["fill"][0]
    s = bundle.encode(depth_map[None])[0].tolist()
    by_state = _post(client, "/v1/predict",
                     {"fill": [{"soil_state": s, "action": u, **arm}]})["fill"][0]
    assert by_map["mean"] == pytest.approx(by_state["mean"], rel=1e-10)


# --------------------------------------------------------------------------- optimise
def test_optimise_scoop_equals_bundle_optimum(client: TestClient, bundle: ControllerBundle):
    s, arm = _soil(bundle), _arm(bundle)
    data = _post(client, "/v1/optimise-scoop", {"soil_state": s, **arm, "target_fill": 0.6})
    ref = bundle.optimise_scoop(np.array([s]), 0.6, **bundle_arm(arm))[0]
    # iterative optimiser: agreement to its resolution (see the decide-transition test)
    assert data["action"] == pytest.approx(ref.action.tolist(), abs=1e-5)
    assert data["cost"] == pytest.approx(ref.cost, rel=1e-5, abs=1e-9)
    assert (data["status"], data["iterations"]) == (ref.status, ref.iterations)
    assert data["action_names"] == ["u1", "u2", "u3"]


def test_optimise_scoop_stays_inside_tighter_bounds(client: TestClient, bundle: ControllerBundle):
    b = np.asarray(bundle.action_bounds, dtype=float)
    tight = np.column_stack([b[:, 0], b[:, 0] + 0.25 * (b[:, 1] - b[:, 0])])
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.9,
            "bounds": tight.tolist()}
    action = np.array(_post(client, "/v1/optimise-scoop", body)["action"])
    assert np.all(action >= tight[:, 0] - 1e-9) and np.all(action <= tight[:, 1] + 1e-9)


def test_optimise_scoop_samples_the_trajectory_of_its_action(
    client: TestClient, bundle: ControllerBundle
):
    body = {
        "soil_state": _soil(bundle),
        **_arm(bundle),
        "target_fill": 0.6,
        "trajectory": {"n_points": 7, "start": [0.1, 0.2], "theta_start": 0.1, "theta_end": 1.3},
    }
    data = _post(client, "/v1/optimise-scoop", body)
    ref = scoop_trajectory(np.array(data["action"]), (0.1, 0.2), 0.1, 1.3, 7)
    assert data["trajectory"]["x"] == pytest.approx(ref.x.tolist())
    assert data["trajectory"]["z"] == pytest.approx(ref.z.tolist())
    assert data["trajectory"]["theta"] == pytest.approx(ref.theta.tolist())


def test_optimise_scoop_trajectory_defaults_to_model_scoop_angles(
    client: TestClient, bundle: ControllerBundle
):
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.6,
            "trajectory": {"n_points": 4}}
    data = _post(client, "/v1/optimise-scoop", body)
    theta_end = bundle.rig.theta_end
    assert data["trajectory"]["theta"] == pytest.approx(np.linspace(0.0, theta_end, 4).tolist())
    assert data["trajectory"]["x"][0] == 0.0 and data["trajectory"]["z"][0] == 0.0


def test_optimise_scoop_without_trajectory_request_has_none(
    client: TestClient, bundle: ControllerBundle
):
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.6}
    data = _post(client, "/v1/optimise-scoop", body)
    assert data["trajectory"] is None


# --------------------------------------------------------------------------- decide
def test_decide_transition_equals_bundle_decision(client: TestClient, bundle: ControllerBundle):
    s, arm = _soil(bundle), _arm(bundle)
    stroke = 3 * bundle.drag_step
    body = {"soil_state": s, **arm, "target_fill": 0.7, "remaining_stroke": stroke,
            "samples": 16}
    data = _post(client, "/v1/decide-transition", body)
    ref = bundle.decide_transition(np.array(s), 0.7, stroke, k=16, **bundle_arm(arm))
    # the costs come out of an iterative optimiser whose path depends on rounding (thread
    # count, summation order), so they agree to the optimiser's resolution, not to the last bit
    opt = {"rel": 1e-5, "abs": 1e-9}
    assert data["decision"] == ref.decision
    assert data["scoop_cost"] == pytest.approx(ref.scoop_cost, **opt)
    assert data["scoop"]["action"] == pytest.approx(ref.scoop.action.tolist(), abs=1e-5)
    assert [o["length"] for o in data["drag_options"]] == pytest.approx(
        [o.length for o in ref.drag_options]
    )
    assert [o["cost"] for o in data["drag_options"]] == pytest.approx(
        [o.cost for o in ref.drag_options], **opt
    )
    assert [o["stderr"] for o in data["drag_options"]] == pytest.approx(
        [o.stderr for o in ref.drag_options], rel=1e-3, abs=1e-9
    )
    assert data["drag_step"] == pytest.approx(bundle.drag_step)


def test_decide_transition_names_drag_step_only_when_dragging(
    client: TestClient, bundle: ControllerBundle
):
    s, arm = _soil(bundle), _arm(bundle)
    for stroke in (0.0, 3 * bundle.drag_step):
        body = {"soil_state": s, **arm, "target_fill": 0.7, "remaining_stroke": stroke,
                "samples": 8}
        data = _post(client, "/v1/decide-transition", body)
        if data["decision"] == "drag":
            assert data["drag"] == {"step": pytest.approx(bundle.drag_step)}
        else:
            assert data["drag"] is None


def test_decide_transition_without_stroke_left_scoops(client: TestClient, bundle: ControllerBundle):
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.7,
            "remaining_stroke": 0.0}
    data = _post(client, "/v1/decide-transition", body)
    assert (data["decision"], data["drag_options"]) == ("scoop", [])


# --------------------------------------------------------------------------- models
def test_models_list_names_inputs_bounds_and_metrics(client: TestClient, bundle: ControllerBundle):
    response = client.get("/v1/models")
    assert response.status_code == 200
    (info,) = response.json()["models"]
    assert (info["name"], info["version"]) == (bundle.name, bundle.version)
    assert info["soil_names"] == bundle.soil_names
    np.testing.assert_allclose(info["action_bounds"], np.asarray(bundle.action_bounds))
    assert info["depth_map_shape"] == list(bundle.depth_map_shape)
    assert info["fill_inputs"] == "proprio"
    assert info["metrics"]["fill"]["nmse"] == pytest.approx(bundle.metrics["fill"]["nmse"])
    assert info["versions"] == [{"version": bundle.version, "status": "active", "error": None}]


def test_model_info_by_name(client: TestClient, bundle: ControllerBundle):
    response = client.get(f"/v1/models/{bundle.name}")
    assert response.status_code == 200
    assert response.json()["drag_step"] == pytest.approx(bundle.drag_step)
    assert (response.json()["fill_inputs"], bundle.fill_inputs) == ("proprio", "proprio")


def test_model_info_carries_the_request_limits_of_the_settings(client: TestClient,
                                                              bundle: ControllerBundle):
    settings = client.app.state.settings  # type: ignore[attr-defined]
    expected = {"max_batch": settings.max_batch, "max_samples": settings.max_samples,
                "max_drag_options": settings.max_drag_options,
                "max_trajectory_points": settings.max_trajectory_points}
    assert client.get(f"/v1/models/{bundle.name}").json()["limits"] == expected
    assert client.get("/v1/models").json()["models"][0]["limits"] == expected


def test_unknown_model_name_in_path_is_404(client: TestClient):
    response = client.get("/v1/models/no-such-model")
    assert response.status_code == 404
    assert response.json()["error"]["code"] == "model_not_found"


def test_unknown_model_name_in_body_is_404(client: TestClient, bundle: ControllerBundle):
    body = {"model": "other", "soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.5}
    response = client.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 404
    assert response.json()["error"] == {
        "code": "model_not_found",
        "message": f"no active model named 'other' (active: {bundle.name})",
        "field": "model",
    }


def test_named_model_is_used(client: TestClient, bundle: ControllerBundle):
    body = {"model": bundle.name, "soil_state": _soil(bundle), **_arm(bundle),
            "target_fill": 0.5}
    data = _post(client, "/v1/optimise-scoop", body)
    assert data["model"] == {"name": bundle.name, "version": bundle.version}


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/v1/predict", {"soil": [{"soil_state": "S", "drag_length": 0.1}]}),
        ("/v1/predict", {"fill": [{"soil_state": "S", "action": "U", "arm": "A"}]}),
        ("/v1/optimise-scoop", {"soil_state": "S", "arm": "A", "target_fill": 0.5}),
        ("/v1/decide-transition",
         {"soil_state": "S", "arm": "A", "target_fill": 0.5, "remaining_stroke": 0}),
    ],
)
def test_every_model_answer_names_model_and_version(
    client: TestClient, bundle: ControllerBundle, path: str, body: dict[str, Any]
):
    def fill(value: Any) -> Any:
        if value == "S":
            return _soil(bundle)
        if value == "U":
            return _mid_action(bundle)
        if isinstance(value, dict):  # "arm": "A" stands for the arm-state fields
            out = {k: fill(v) for k, v in value.items() if k != "arm"}
            return {**out, **_arm(bundle)} if value.get("arm") == "A" else out
        if isinstance(value, list):
            return [fill(v) for v in value]
        return value

    response = client.post(path, json=fill(body))
    assert response.status_code == 200
    assert response.json()["model"] == {"name": bundle.name, "version": bundle.version}
    assert response.headers["X-Model-Name"] == bundle.name
    assert response.headers["X-Model-Version"] == bundle.version


def test_model_headers_are_on_validation_errors_after_model_is_known(
    client: TestClient, bundle: ControllerBundle
):
    body = {"soil_state": [0.0] * 9, **_arm(bundle), "target_fill": 0.5}
    response = client.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 422
    assert response.headers["X-Model-Version"] == bundle.version


# --------------------------------------------------------------------------- 422 variants
def _error(client: TestClient, path: str, body: dict[str, Any]) -> dict[str, Any]:
    response = client.post(path, json=body)
    assert response.status_code == 422, response.text
    error: dict[str, Any] = response.json()["error"]
    return error


def test_soil_state_of_wrong_length_is_422(client: TestClient, bundle: ControllerBundle):
    n_s = len(bundle.soil_names)
    error = _error(
        client, "/v1/optimise-scoop",
        {"soil_state": [0.0] * (n_s + 1), **_arm(bundle), "target_fill": 0.5},
    )
    assert error["field"] == "soil_state"
    assert f"must have {n_s} entries" in error["message"]


def test_depth_map_of_wrong_size_is_422(client: TestClient, bundle: ControllerBundle):
    h, w = bundle.depth_map_shape
    body = {"fill": [{"depth_map": [[0.0] * (w + 1)] * h, "action": _mid_action(bundle),
                      **_arm(bundle)}]}
    error = _error(client, "/v1/predict", body)
    assert error["field"] == "fill.0.depth_map"
    assert f"must be {h}×{w}" in error["message"]


def test_action_outside_model_bounds_is_422(client: TestClient, bundle: ControllerBundle):
    u = _mid_action(bundle)
    u[1] = float(np.asarray(bundle.action_bounds)[1, 1]) + 0.01
    ok = {"soil_state": _soil(bundle), "action": _mid_action(bundle), **_arm(bundle)}
    bad = {"soil_state": _soil(bundle), "action": u, **_arm(bundle)}
    error = _error(client, "/v1/predict", {"fill": [ok, bad]})
    assert error["field"] == "fill.1.action.1"
    assert "outside" in error["message"]


def test_action_of_two_components_is_422(client: TestClient, bundle: ControllerBundle):
    body = {"fill": [{"soil_state": _soil(bundle), "action": [0.0, 0.0], **_arm(bundle)}]}
    assert _error(client, "/v1/predict", body)["field"] == "fill.0.action"


def test_bounds_wider_than_model_are_422(client: TestClient, bundle: ControllerBundle):
    wide = (np.asarray(bundle.action_bounds) + np.array([-1.0, 1.0])).tolist()
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.5, "bounds": wide}
    assert _error(client, "/v1/optimise-scoop", body)["field"] == "bounds"


def test_too_many_samples_is_422(client: TestClient, bundle: ControllerBundle):
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.5,
            "remaining_stroke": 0.1}
    error = _error(client, "/v1/decide-transition", {**body, "samples": 10_000})
    assert error["field"] == "samples"


def test_fractional_samples_is_422(client: TestClient, bundle: ControllerBundle):
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.5,
            "remaining_stroke": 0.1}
    assert _error(client, "/v1/decide-transition", {**body, "samples": 2.5})["field"] == "samples"


def test_stroke_with_too_many_drag_options_is_422(client: TestClient, bundle: ControllerBundle):
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.5,
            "remaining_stroke": 1e300}
    assert _error(client, "/v1/decide-transition", body)["field"] == "remaining_stroke"


def test_batch_over_limit_is_422(client: TestClient, bundle: ControllerBundle):
    item = {"soil_state": _soil(bundle), "drag_length": 0.1}
    limit = client.app.state.settings.max_batch  # type: ignore[attr-defined]
    error = _error(client, "/v1/predict", {"soil": [item] * (limit + 1)})
    assert error["field"] == "soil"


def test_negative_drag_length_is_422(client: TestClient, bundle: ControllerBundle):
    body = {"soil": [{"soil_state": _soil(bundle), "drag_length": -0.1}]}
    assert _error(client, "/v1/predict", body)["field"] == "soil.0.drag_length"


def test_trajectory_over_point_limit_is_422(client: TestClient, bundle: ControllerBundle):
    body = {
        "soil_state": _soil(bundle),
        **_arm(bundle),
        "target_fill": 0.5,
        "trajectory": {"n_points": 10**6, "theta_start": 0.0, "theta_end": 1.0},
    }
    assert _error(client, "/v1/optimise-scoop", body)["field"] == "trajectory.n_points"


# --------------------------------------------------------------------------- metrics / OpenAPI
def test_metrics_count_decisions_by_outcome(client: TestClient, bundle: ControllerBundle):
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.7,
            "remaining_stroke": 0.0}
    name = "bucketfill_decisions_total"
    before = sample_value(client, name, model=bundle.name, outcome="scoop")
    _post(client, "/v1/decide-transition", body)
    assert sample_value(client, name, model=bundle.name, outcome="scoop") == before + 1


def test_metrics_report_active_model_info(client: TestClient, bundle: ControllerBundle):
    info = sample_value(client, "bucketfill_model_info", name=bundle.name, version=bundle.version)
    assert info == 1.0


def test_metrics_count_optimiser_results(client: TestClient, bundle: ControllerBundle):
    name = "bucketfill_optimiser_results_total"
    labels = {"model": bundle.name, "endpoint": "optimise-scoop"}
    body = {"soil_state": _soil(bundle), **_arm(bundle), "target_fill": 0.5}
    data = _post(client, "/v1/optimise-scoop", body)
    assert sample_value(client, name, **labels, status=data["status"]) >= 1.0


def test_metrics_time_model_requests_by_route_template(
    client: TestClient, bundle: ControllerBundle
):
    client.get(f"/v1/models/{bundle.name}")
    count = sample_value(
        client,
        "bucketfill_http_request_duration_seconds_count",
        method="GET",
        route="/v1/models/{name}",
        status="200",
    )
    assert count >= 1.0


def test_every_openapi_request_example_is_answered_200(client: TestClient):
    doc = client.get("/openapi.json").json()
    posted = 0
    for path, item in doc["paths"].items():
        for method, op in item.items():
            media = op.get("requestBody", {}).get("content", {}).get("application/json")
            if media is None:
                continue
            example = media["examples"]["default"]["value"]
            response = client.request(method.upper(), path, json=example)
            assert response.status_code == 200, (path, response.text)
            posted += 1
    assert posted == 3


def test_openapi_examples_name_the_served_model(client: TestClient, bundle: ControllerBundle):
    doc = client.get("/openapi.json").json()
    media = doc["paths"]["/v1/predict"]["post"]["requestBody"]["content"]["application/json"]
    assert bundle.version in media["examples"]["default"]["summary"]
