"""The arm's state in model requests: ``penetration_depth`` and ``dragged_length`` (m, 0..100).

A bundle set trained with ``fill_inputs="proprio"`` (the default of ``bucketfill train``) reads
x = [s, depth, dragged, u]: each fill item of ``/v1/predict``, ``/v1/optimise-scoop`` and
``/v1/decide-transition`` must then carry both fields, else 422 naming the missing one. One
trained with ``fill_inputs="seed"`` reads x = [s, u]: it is served without them and ignores them
when sent (the schema's range checks still apply). ``GET /v1/models/{name}`` says which.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from service_fixtures import arm_state, bundle_arm

from bucketfill.models.bundleset import ControllerBundle

ARM_FIELDS = ("penetration_depth", "dragged_length")
#: the endpoints that take the arm's state, and where in the body it goes
ENDPOINTS = ("/v1/predict", "/v1/optimise-scoop", "/v1/decide-transition")
#: agreement of an iterative optimiser's results (see test_service_http's decide test)
OPT = {"rel": 1e-5, "abs": 1e-9}


def _soil(bundle: ControllerBundle) -> list[float]:
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    return X[len(X) // 2, : bundle.n_soil].tolist()


def _mid_action(bundle: ControllerBundle) -> list[float]:
    return np.asarray(bundle.action_bounds).mean(axis=1).tolist()


def _body(bundle: ControllerBundle, path: str, arm: dict[str, Any]) -> dict[str, Any]:
    """A valid request to ``path`` for ``bundle`` with the arm fields ``arm`` (a fill item's for
    predict, the body's own for the others)."""
    s = _soil(bundle)
    if path == "/v1/predict":
        return {"fill": [{"soil_state": s, "action": _mid_action(bundle), **arm}]}
    if path == "/v1/optimise-scoop":
        return {"soil_state": s, **arm, "target_fill": 0.6}
    return {"soil_state": s, **arm, "target_fill": 0.7,
            "remaining_stroke": 2 * bundle.drag_step, "samples": 8}


def _where(path: str, field: str) -> str:
    """The ``field`` the service names when ``field`` of the request is missing."""
    return f"fill.0.{field}" if path == "/v1/predict" else field


def _post(client: TestClient, path: str, body: dict[str, Any]) -> dict[str, Any]:
    response = client.post(path, json=body)
    assert response.status_code == 200, response.text
    data: dict[str, Any] = response.json()
    return data


def _error(client: TestClient, path: str, body: dict[str, Any]) -> dict[str, Any]:
    response = client.post(path, json=body)
    assert response.status_code == 422, response.text
    error: dict[str, Any] = response.json()["error"]
    assert error["code"] == "invalid_input"
    return error


# --------------------------------------------------------------------------- "proprio"
def test_model_info_reports_proprio_fill_inputs(client: TestClient, bundle: ControllerBundle):
    assert bundle.fill_inputs == "proprio" and bundle.needs_proprio
    assert client.get(f"/v1/models/{bundle.name}").json()["fill_inputs"] == "proprio"
    (info,) = client.get("/v1/models").json()["models"]
    assert info["fill_inputs"] == "proprio"


@pytest.mark.parametrize("path", ENDPOINTS)
@pytest.mark.parametrize("missing", ARM_FIELDS)
def test_request_without_an_arm_field_is_422_naming_it(
    client: TestClient, bundle: ControllerBundle, path: str, missing: str
):
    arm = {k: v for k, v in arm_state(bundle).items() if k != missing}
    error = _error(client, path, _body(bundle, path, arm))
    assert error["field"] == _where(path, missing)
    assert missing in error["message"] and "proprio" in error["message"]


@pytest.mark.parametrize("path", ENDPOINTS)
def test_request_without_the_arm_state_is_422_naming_penetration_depth(
    client: TestClient, bundle: ControllerBundle, path: str
):
    error = _error(client, path, _body(bundle, path, {}))
    assert error["field"] == _where(path, "penetration_depth")


@pytest.mark.parametrize("path", ENDPOINTS)
def test_null_arm_field_counts_as_missing(client: TestClient, bundle: ControllerBundle,
                                         path: str):
    arm = {**arm_state(bundle), "dragged_length": None}
    assert _error(client, path, _body(bundle, path, arm))["field"] == _where(path,
                                                                           "dragged_length")


def test_predict_names_the_item_that_lacks_the_arm_state(client: TestClient,
                                                         bundle: ControllerBundle):
    ok = {"soil_state": _soil(bundle), "action": _mid_action(bundle), **arm_state(bundle)}
    bad = {k: v for k, v in ok.items() if k != "dragged_length"}
    error = _error(client, "/v1/predict", {"fill": [ok, ok, bad]})
    assert error["field"] == "fill.2.dragged_length"


@pytest.mark.parametrize("path", ENDPOINTS)
@pytest.mark.parametrize("field", ARM_FIELDS)
@pytest.mark.parametrize("value", [-0.001, -1, 100.001, 1e300, "0.03", True])
def test_arm_field_outside_0_to_100_m_or_not_a_number_is_422(
    client: TestClient, bundle: ControllerBundle, path: str, field: str, value: Any
):
    arm = {**arm_state(bundle), field: value}
    error = _error(client, path, _body(bundle, path, arm))
    assert error["field"] == (f"fill.0.{field}" if path == "/v1/predict" else field)


def test_non_finite_arm_field_is_422(client: TestClient, bundle: ControllerBundle):
    body = b'{"soil_state": [0.0, 0.0], "penetration_depth": NaN, "dragged_length": 0.0, ' \
           b'"target_fill": 0.5}'
    response = client.post("/v1/optimise-scoop", content=body,
                           headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "penetration_depth"


def test_arm_state_range_ends_are_accepted(client: TestClient, bundle: ControllerBundle):
    s, u = _soil(bundle), _mid_action(bundle)
    items = [{"soil_state": s, "action": u, "penetration_depth": 0, "dragged_length": 0.0},
             {"soil_state": s, "action": u, "penetration_depth": 100.0, "dragged_length": 100}]
    data = _post(client, "/v1/predict", {"fill": items})
    ref = bundle.predict_fill(np.array([s, s]), np.array([u, u]), depth=np.array([0.0, 100.0]),
                              dragged=np.array([0.0, 100.0]))
    assert [f["mean"] for f in data["fill"]] == pytest.approx(ref.mean.tolist(), rel=1e-12)


def test_predict_reads_each_items_arm_state(client: TestClient, bundle: ControllerBundle):
    """The service hands every item's own depth and dragged length to the fill model."""
    s, u = _soil(bundle), _mid_action(bundle)
    depth = [0.01, 0.04, 0.04]
    dragged = [0.0, 0.0, 6 * bundle.drag_step]
    items = [{"soil_state": s, "action": u, "penetration_depth": d, "dragged_length": v}
             for d, v in zip(depth, dragged, strict=True)]
    data = _post(client, "/v1/predict", {"fill": items})
    ref = bundle.predict_fill(np.array([s] * 3), np.array([u] * 3), depth=np.array(depth),
                              dragged=np.array(dragged))
    got = [f["mean"] for f in data["fill"]]
    assert got == pytest.approx(ref.mean.tolist(), rel=1e-12)
    assert [f["variance"] for f in data["fill"]] == pytest.approx(ref.var.tolist(), rel=1e-12)
    assert len({round(m, 9) for m in got}) == 3  # the arm's state changes the prediction


def test_optimise_scoop_reads_the_arm_state(client: TestClient, bundle: ControllerBundle):
    s = _soil(bundle)
    for arm in ({"penetration_depth": 0.01, "dragged_length": 0.0},
                {"penetration_depth": 0.04, "dragged_length": 4 * bundle.drag_step}):
        data = _post(client, "/v1/optimise-scoop", {"soil_state": s, **arm, "target_fill": 0.6})
        ref = bundle.optimise_scoop(np.array([s]), 0.6, **bundle_arm(arm))[0]
        assert data["action"] == pytest.approx(ref.action.tolist(), abs=1e-5)
        assert data["mean"] == pytest.approx(ref.mean, **OPT)
        assert data["cost"] == pytest.approx(ref.cost, **OPT)


def test_decide_transition_reads_the_arm_state(client: TestClient, bundle: ControllerBundle):
    s = _soil(bundle)
    stroke = 2 * bundle.drag_step
    arm = {"penetration_depth": 0.04, "dragged_length": 3 * bundle.drag_step}
    body = {"soil_state": s, **arm, "target_fill": 0.7, "remaining_stroke": stroke,
            "samples": 8}
    data = _post(client, "/v1/decide-transition", body)
    ref = bundle.decide_transition(np.array(s), 0.7, stroke, k=8, **bundle_arm(arm))
    assert data["decision"] == ref.decision
    assert data["scoop_cost"] == pytest.approx(ref.scoop_cost, **OPT)
    assert [o["cost"] for o in data["drag_options"]] == pytest.approx(
        [o.cost for o in ref.drag_options], **OPT)


def test_openapi_lists_the_arm_fields_with_their_range(client: TestClient,
                                                       seed_client: TestClient):
    # the model served decides: required and not null for a 'proprio' model, optional (null
    # allowed) for a 'seed' one, metres in [0, 100] either way
    for test_client, required in ((client, True), (seed_client, False)):
        schemas = test_client.get("/openapi.json").json()["components"]["schemas"]
        for name in ("FillQuery", "OptimiseScoopRequest", "DecideTransitionRequest"):
            form = schemas[f"{name}.excavator"]
            props = form["properties"]
            for field in ARM_FIELDS:
                assert field in props, (name, field)
                number = props[field] if required else next(
                    t for t in props[field]["anyOf"] if t.get("type") == "number")
                assert number["type"] == "number"
                assert (number["minimum"], number["maximum"]) == (0.0, 100.0), (name, field)
                assert props[field]["description"]
                assert (field in form.get("required", [])) == required, (name, field)
        assert schemas["ModelInfo"]["properties"]["fill_inputs"]["enum"] == ["seed", "proprio"]


def test_openapi_examples_carry_the_arm_state_of_a_training_point(client: TestClient,
                                                                  bundle: ControllerBundle):
    doc = client.get("/openapi.json").json()
    arm = arm_state(bundle)
    for path in ENDPOINTS:
        example = (doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]
                   ["examples"]["default"]["value"])
        carried = example["fill"][0] if path == "/v1/predict" else example
        assert {k: carried[k] for k in ARM_FIELDS} == pytest.approx(arm, abs=1e-6), path


# --------------------------------------------------------------------------- "seed"
def test_model_info_reports_seed_fill_inputs(seed_client: TestClient,
                                             seed_bundle: ControllerBundle):
    assert seed_bundle.fill_inputs == "seed" and not seed_bundle.needs_proprio
    assert seed_bundle.fill_model.n_inputs == seed_bundle.n_soil + 3
    assert seed_client.get(f"/v1/models/{seed_bundle.name}").json()["fill_inputs"] == "seed"


def test_seed_model_predicts_without_the_arm_state_and_ignores_it(
    seed_client: TestClient, seed_bundle: ControllerBundle
):
    s, u = _soil(seed_bundle), _mid_action(seed_bundle)
    ref = seed_bundle.predict_fill(np.array([s]), np.array([u]))
    for arm in ({}, {"penetration_depth": 0.04, "dragged_length": 0.09},
                {"penetration_depth": 0.0, "dragged_length": 100.0}):
        data = _post(seed_client, "/v1/predict",
                     {"fill": [{"soil_state": s, "action": u, **arm}]})
        assert data["fill"][0]["mean"] == pytest.approx(float(ref.mean[0]), rel=1e-12)
        assert data["fill"][0]["variance"] == pytest.approx(float(ref.var[0]), rel=1e-12)


def test_seed_model_optimises_without_the_arm_state_and_ignores_it(
    seed_client: TestClient, seed_bundle: ControllerBundle
):
    s = _soil(seed_bundle)
    # the reference on the service's one torch thread: the iteration count at which the
    # optimiser's convergence test passes depends on the summation order of its products
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref = seed_bundle.optimise_scoop(np.array([s]), 0.6)[0]
    finally:
        torch.set_num_threads(threads)
    for arm in ({}, {"penetration_depth": 0.04, "dragged_length": 0.09}):
        data = _post(seed_client, "/v1/optimise-scoop", {"soil_state": s, **arm,
                                                         "target_fill": 0.6})
        assert data["action"] == pytest.approx(ref.action.tolist(), abs=1e-5)
        assert data["cost"] == pytest.approx(ref.cost, **OPT)
        assert (data["status"], data["iterations"]) == (ref.status, ref.iterations)


def test_seed_model_decides_without_the_arm_state_and_ignores_it(
    seed_client: TestClient, seed_bundle: ControllerBundle
):
    s = _soil(seed_bundle)
    stroke = 2 * seed_bundle.drag_step
    ref = seed_bundle.decide_transition(np.array(s), 0.7, stroke, k=8)
    for arm in ({}, {"penetration_depth": 0.04, "dragged_length": 0.09}):
        body = {"soil_state": s, **arm, "target_fill": 0.7, "remaining_stroke": stroke,
                "samples": 8}
        data = _post(seed_client, "/v1/decide-transition", body)
        assert data["decision"] == ref.decision
        assert data["scoop_cost"] == pytest.approx(ref.scoop_cost, **OPT)
        assert [o["cost"] for o in data["drag_options"]] == pytest.approx(
            [o.cost for o in ref.drag_options], **OPT)


@pytest.mark.parametrize("path", ENDPOINTS)
def test_seed_model_still_refuses_an_arm_field_out_of_range(
    seed_client: TestClient, seed_bundle: ControllerBundle, path: str
):
    arm = {"penetration_depth": -0.01, "dragged_length": 0.0}
    error = _error(seed_client, path, _body(seed_bundle, path, arm))
    assert error["field"] == ("fill.0.penetration_depth" if path == "/v1/predict"
                              else "penetration_depth")


def test_seed_model_openapi_examples_omit_the_arm_state_and_are_answered(
    seed_client: TestClient
):
    doc = seed_client.get("/openapi.json").json()
    for path in ENDPOINTS:
        example = (doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]
                   ["examples"]["default"]["value"])
        carried = example["fill"][0] if path == "/v1/predict" else example
        assert not set(ARM_FIELDS) & set(carried), path
        response = seed_client.post(path, json=example)
        assert response.status_code == 200, (path, response.text)
