"""The OpenAPI document says exactly what the service takes (issue 11, item 1).

What holds for every model (exactly one of soil_state and depth_map, an item in fill or soil,
integers written 7.0, plausible depth-map cells) is in the request schemas; what depends on the
model served and the settings (sizes, the action box, the range of soil states, the arm state,
the limits) is in one form per active model. Each statement of the document is checked against
what the service answers at its edge.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_fixtures import NAME, arm_state

from bucketfill.core.trials import PLAUSIBLE_HEIGHT_M
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.service.app import create_app
from bucketfill.service.settings import ServiceSettings

SMALL = {"max_samples": 8, "max_drag_options": 4, "max_batch": 16, "max_trajectory_points": 50}


@pytest.fixture(scope="module")
def small(bundle_root: Path) -> Iterator[TestClient]:
    """A client of an app with small request limits."""
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False, **SMALL)
    with TestClient(create_app(settings)) as test_client:
        yield test_client


def _components(client: TestClient) -> dict[str, Any]:
    response = client.get("/openapi.json")
    assert response.status_code == 200
    components: dict[str, Any] = response.json()["components"]["schemas"]
    return components


def _soil(bundle: ControllerBundle) -> list[float]:
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    return X[len(X) // 2, : bundle.n_soil].tolist()


def _decide(bundle: ControllerBundle, **extra: Any) -> dict[str, Any]:
    return {"soil_state": _soil(bundle), **arm_state(bundle), "target_fill": 0.6,
            "remaining_stroke": 0.0, **extra}


def _optimise(bundle: ControllerBundle, **extra: Any) -> dict[str, Any]:
    return {"soil_state": _soil(bundle), **arm_state(bundle), "target_fill": 0.6, **extra}


# --------------------------------------------------------------------------- every model
def test_document_soil_is_one_of_the_two_forms(small: TestClient) -> None:
    components = _components(small)
    for name in ("FillQuery", "SoilQuery", f"FillQuery.{NAME}", f"SoilQuery.{NAME}",
                 f"OptimiseScoopRequest.{NAME}", f"DecideTransitionRequest.{NAME}"):
        forms = components[name]["oneOf"]
        assert [f["required"] for f in forms] == [["soil_state"], ["depth_map"]], name
        assert forms[0]["properties"] == {"soil_state": {"type": "array"},
                                          "depth_map": {"type": "null"}}
        assert forms[1]["properties"] == {"depth_map": {"type": "array"},
                                          "soil_state": {"type": "null"}}


@pytest.mark.parametrize("soil", [{}, "both"], ids=["neither", "both"])
def test_neither_or_both_soil_forms_are_422_as_documented(
        small: TestClient, bundle: ControllerBundle, soil: Any) -> None:
    rows, cols = bundle.depth_map_shape
    body = _optimise(bundle)
    body.pop("soil_state")
    if soil == "both":
        body.update(soil_state=_soil(bundle), depth_map=[[0.0] * cols] * rows)
    response = small.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["message"] == "give exactly one of soil_state and depth_map"


def test_one_soil_form_with_the_other_null_is_taken(small: TestClient,
                                                    bundle: ControllerBundle) -> None:
    response = small.post("/v1/optimise-scoop", json=_optimise(bundle, depth_map=None))
    assert response.status_code == 200, response.text


def test_document_predict_needs_an_item_in_fill_or_soil(small: TestClient) -> None:
    forms = _components(small)["PredictRequest.excavator"]["anyOf"]
    assert [f["required"] for f in forms] == [["fill"], ["soil"]]
    assert [f["properties"] for f in forms] == [{"fill": {"minItems": 1}},
                                                {"soil": {"minItems": 1}}]
    response = small.post("/v1/predict", json={"fill": [], "soil": []})
    assert response.status_code == 422


def test_integers_written_with_a_zero_fraction_are_integers(small: TestClient,
                                                            bundle: ControllerBundle) -> None:
    response = small.post("/v1/decide-transition", json=_decide(bundle, samples=4.0))
    assert response.status_code == 200, response.text
    body = _optimise(bundle, trajectory={"n_points": 5.0})
    response = small.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 200, response.text
    assert len(response.json()["trajectory"]["t"]) == 5
    for bad in (4.5, True, "4"):
        response = small.post("/v1/decide-transition", json=_decide(bundle, samples=bad))
        assert response.status_code == 422 and response.json()["error"]["field"] == "samples"


def test_depth_map_cells_beyond_the_plausible_height_are_422(
        small: TestClient, bundle: ControllerBundle) -> None:
    rows, cols = bundle.depth_map_shape
    cell = _components(small)["FillQuery"]["properties"]["depth_map"]["anyOf"][0]["items"]["items"]
    assert (cell["minimum"], cell["maximum"]) == (-PLAUSIBLE_HEIGHT_M, PLAUSIBLE_HEIGHT_M)
    depth_map = [[0.0] * cols for _ in range(rows)]
    depth_map[3][5] = PLAUSIBLE_HEIGHT_M + 0.5
    body = {"soil": [{"depth_map": depth_map, "drag_length": 0.03}]}
    response = small.post("/v1/predict", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "soil.0.depth_map.3.5"


def test_drag_lengths_over_100_m_are_422(small: TestClient, bundle: ControllerBundle) -> None:
    body = {"soil": [{"soil_state": _soil(bundle), "drag_length": 1e300}]}
    response = small.post("/v1/predict", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "soil.0.drag_length"


# --------------------------------------------------------------------------- per model
def test_document_has_one_form_per_active_model(small: TestClient) -> None:
    components = _components(small)
    for request in ("PredictRequest", "OptimiseScoopRequest", "DecideTransitionRequest"):
        assert components[request]["oneOf"] == [
            {"$ref": f"#/components/schemas/{request}.{NAME}"}]
        model = components[f"{request}.{NAME}"]["properties"]["model"]
        assert model["anyOf"] == [{"type": "string", "const": NAME}, {"type": "null"}]


def test_document_states_the_models_sizes_and_box(small: TestClient,
                                                  bundle: ControllerBundle) -> None:
    components = _components(small)
    rows, cols = bundle.depth_map_shape
    fill = components[f"FillQuery.{NAME}"]["properties"]
    state = fill["soil_state"]["anyOf"][0]
    assert state["minItems"] == state["maxItems"] == bundle.n_soil
    assert len(state["prefixItems"]) == bundle.n_soil and state["items"] is False
    depth_map = fill["depth_map"]["anyOf"][0]
    assert (depth_map["minItems"], depth_map["maxItems"]) == (rows, rows)
    assert (depth_map["items"]["minItems"], depth_map["items"]["maxItems"]) == (cols, cols)
    box = [[i["minimum"], i["maximum"]] for i in fill["action"]["prefixItems"]]
    assert box == np.asarray(bundle.action_bounds).tolist()
    # a 'proprio' model needs the arm state: required and not null
    assert {"penetration_depth", "dragged_length"} <= set(
        components[f"FillQuery.{NAME}"]["required"])
    assert fill["penetration_depth"]["type"] == "number"


def test_document_states_the_limits_of_the_settings(small: TestClient,
                                                    bundle: ControllerBundle) -> None:
    components = _components(small)
    predict = components[f"PredictRequest.{NAME}"]["properties"]
    assert predict["fill"]["maxItems"] == predict["soil"]["maxItems"] == SMALL["max_batch"]
    decide = components[f"DecideTransitionRequest.{NAME}"]["properties"]
    assert decide["samples"]["anyOf"][0]["maximum"] == SMALL["max_samples"]
    assert decide["remaining_stroke"]["exclusiveMaximum"] == pytest.approx(
        (SMALL["max_drag_options"] + 1) * bundle.drag_step)
    trajectory = components[f"TrajectoryRequest.{NAME}"]["properties"]
    assert trajectory["n_points"]["maximum"] == SMALL["max_trajectory_points"]


def test_remaining_stroke_at_the_documented_maximum_is_422_just_below_it_200(
        small: TestClient, bundle: ControllerBundle) -> None:
    components = _components(small)
    top = components[f"DecideTransitionRequest.{NAME}"]["properties"]["remaining_stroke"][
        "exclusiveMaximum"]
    response = small.post("/v1/decide-transition",
                          json=_decide(bundle, remaining_stroke=top, samples=2))
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "remaining_stroke"
    below = float(np.nextafter(top, 0.0))
    response = small.post("/v1/decide-transition",
                          json=_decide(bundle, remaining_stroke=below, samples=2))
    assert response.status_code == 200, response.text
    assert len(response.json()["drag_options"]) == SMALL["max_drag_options"]


def test_soil_states_outside_the_range_of_plausible_maps_are_422(
        small: TestClient, bundle: ControllerBundle) -> None:
    prefix = _components(small)[f"OptimiseScoopRequest.{NAME}"]["properties"]["soil_state"][
        "anyOf"][0]["prefixItems"]
    edge = [prefix[0]["maximum"], *_soil(bundle)[1:]]
    response = small.post("/v1/optimise-scoop", json=_optimise(bundle, soil_state=edge))
    assert response.status_code == 200, response.text
    beyond = [float(np.nextafter(prefix[0]["maximum"], np.inf)), *_soil(bundle)[1:]]
    response = small.post("/v1/optimise-scoop", json=_optimise(bundle, soil_state=beyond))
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["field"] == "soil_state.0"
    assert "depth maps within ±1 m" in error["message"]
    # the range is what the encoder makes of maps of the plausible height, cell by cell
    comps = np.asarray(bundle.encoder.components_)
    top = PLAUSIBLE_HEIGHT_M * np.abs(comps[0]).sum() - comps[0] @ bundle.encoder.mean_
    assert prefix[0]["maximum"] == pytest.approx(top)
    extreme = np.where(comps[0] > 0, 1.0, -1.0) * PLAUSIBLE_HEIGHT_M
    assert bundle.encode(extreme.reshape(1, *bundle.depth_map_shape))[0, 0] == pytest.approx(top)


def test_bounds_rows_in_either_order_are_the_same_box(small: TestClient,
                                                      bundle: ControllerBundle) -> None:
    box = np.asarray(bundle.action_bounds)
    tight = np.column_stack([box[:, 0], box[:, 0] + 0.5 * (box[:, 1] - box[:, 0])])
    ordered = small.post("/v1/optimise-scoop", json=_optimise(bundle, bounds=tight.tolist()))
    reversed_ = small.post("/v1/optimise-scoop",
                           json=_optimise(bundle, bounds=tight[:, ::-1].tolist()))
    assert ordered.status_code == reversed_.status_code == 200, reversed_.text
    assert reversed_.json()["action"] == ordered.json()["action"]


def test_request_examples_stay_inside_the_limits(small: TestClient) -> None:
    response = small.get("/openapi.json")
    for path in ("/v1/predict", "/v1/optimise-scoop", "/v1/decide-transition"):
        body = response.json()["paths"][path]["post"]["requestBody"]["content"][
            "application/json"]["examples"]["default"]["value"]
        assert small.post(path, json=body).status_code == 200, path
    decide = response.json()["paths"]["/v1/decide-transition"]["post"]["requestBody"][
        "content"]["application/json"]["examples"]["default"]["value"]
    assert decide["samples"] <= SMALL["max_samples"]


def test_bounds_a_rounding_slack_past_the_box_give_actions_inside_it(
        small: TestClient, bundle: ControllerBundle) -> None:
    box = np.asarray(bundle.action_bounds)
    # u2's row a hair below the box's floor (inside the bundle's rounding slack): the scoop
    # and its trajectory come back, with u2 inside the box, not at -1e-274
    bounds = box.copy()
    bounds[1] = [box[1, 0] - 1e-274, box[1, 0]]
    body = _optimise(bundle, bounds=bounds.tolist(), trajectory={"n_points": 3})
    response = small.post("/v1/optimise-scoop", json=body)
    assert response.status_code == 200, response.text
    assert response.json()["action"][1] == box[1, 0]
    response = small.post("/v1/decide-transition", json=_decide(bundle, bounds=bounds.tolist()))
    assert response.status_code == 200, response.text
    assert response.json()["scoop"]["action"][1] == box[1, 0]
