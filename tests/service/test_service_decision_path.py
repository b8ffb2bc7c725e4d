"""The decision path the service runs (``decision_sampler``, ``BUCKETFILL_DECISION_SAMPLER``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_fixtures import NAME, VERSION, arm_state, bundle_arm

from bucketfill.core.errors import InputError
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.models.control import ControlSettings, quadrature_size
from bucketfill.service.app import control_settings, create_app
from bucketfill.service.settings import ServiceSettings, decision_samplers, load_settings


def _body(bundle: ControllerBundle) -> dict[str, object]:
    X = bundle.fill_model.train_X
    return {"soil_state": [float(v) for v in X[len(X) // 2, : bundle.n_soil]],
            **arm_state(bundle), "target_fill": 0.65,
            "remaining_stroke": 3.5 * bundle.drag_step, "samples": 8}


@pytest.fixture(scope="module")
def importance_client(bundle_root: Path) -> Iterator[TestClient]:
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False,
                               decision_sampler="importance")
    with TestClient(create_app(settings)) as client:
        yield client


def test_decision_samplers_are_those_of_the_controller():
    assert decision_samplers()[0] == "importance"
    assert set(decision_samplers()) >= {"importance", "quadrature"}


def test_unknown_decision_sampler_is_refused_naming_the_setting(tmp_path: Path):
    with pytest.raises(InputError) as err:
        load_settings(model_dir=tmp_path, decision_sampler="guess")
    assert err.value.field == "decision_sampler"
    assert "BUCKETFILL_DECISION_SAMPLER" in str(err.value)
    assert "importance" in str(err.value)


def test_decision_sampler_is_read_from_the_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
):
    monkeypatch.setenv("BUCKETFILL_DECISION_SAMPLER", "quadrature")
    assert load_settings(model_dir=tmp_path).decision_sampler == "quadrature"


def test_a_request_with_samples_is_decided_by_importance_sampling_with_them(
    client: TestClient, bundle: ControllerBundle
):
    response = client.post("/v1/decide-transition", json=_body(bundle))
    assert response.status_code == 200
    assert [o["n_samples"] for o in response.json()["drag_options"]] == [8, 8, 8]


def test_default_service_decides_as_the_quadrature_controller(
    client: TestClient, bundle_root: Path, bundle: ControllerBundle
):
    body = {k: v for k, v in _body(bundle).items() if k != "samples"}
    response = client.post("/v1/decide-transition", json=body)
    assert response.status_code == 200
    got = response.json()
    reference = ControllerBundle.load(
        bundle_root / NAME / VERSION, settings=ControlSettings(sampler="quadrature")
    ).decide_transition([body["soil_state"]], 0.65, body["remaining_stroke"],
                        **bundle_arm(arm_state(bundle)))
    nodes = quadrature_size(ControlSettings(), bundle.n_soil)
    assert [o["n_samples"] for o in got["drag_options"]] == [nodes] * 3
    assert got["decision"] == reference.decision
    assert [o["cost"] for o in got["drag_options"]] == pytest.approx(
        [o.cost for o in reference.drag_options], rel=1e-9)
    assert [o["stderr"] for o in got["drag_options"]] == pytest.approx(
        [o.stderr for o in reference.drag_options], rel=1e-9)


def test_importance_service_without_samples_uses_the_controllers_count(
    importance_client: TestClient, bundle: ControllerBundle
):
    body = {k: v for k, v in _body(bundle).items() if k != "samples"}
    response = importance_client.post("/v1/decide-transition", json=body)
    assert response.status_code == 200
    k = ControlSettings().samples
    assert [o["n_samples"] for o in response.json()["drag_options"]] == [k, k, k]


def test_service_defaults_are_the_controller_defaults(tmp_path: Path):
    settings = load_settings(model_dir=tmp_path)
    assert settings.decision_sampler == ControlSettings().sampler
    assert settings.decision_hessian == ControlSettings().hessian
    fields = settings.decision_fields()
    assert set(fields) >= {"sampler", "hessian"}
    defaults = ControlSettings()
    assert fields == {name: getattr(defaults, name) for name in fields}


def test_decision_settings_reach_the_controller_settings(tmp_path: Path):
    settings = load_settings(model_dir=tmp_path, decision_sampler="quadrature",
                             decision_hessian="fd")
    control = control_settings(settings)
    assert (control.sampler, control.hessian) == ("quadrature", "fd")
    fast = control_settings(load_settings(model_dir=tmp_path, decision_warm_start="predicted"))
    assert fast.warm_start == "predicted"
    # (field, its default, another value, a refused value): each reaches ControlSettings
    for field, default, other, bad in (("starts", "amortised", "training", "nearest"),
                                       ("engine", "compiled", "numpy", "jit"),
                                       ("quadrature_rule", "degree7", "product", "sparse"),
                                       ("lookahead_precision", "float32", "float64", "float16")):
        assert getattr(control, field) == default
        chosen = control_settings(load_settings(model_dir=tmp_path,
                                                **{f"decision_{field}": other}))
        assert getattr(chosen, field) == other
        with pytest.raises(InputError) as err:
            load_settings(model_dir=tmp_path, **{f"decision_{field}": bad})
        assert err.value.field == f"decision_{field}" and default in str(err.value)
    assert control.samples == ControlSettings().samples  # the rest at their defaults


def test_unknown_decision_hessian_is_refused_naming_the_setting(tmp_path: Path):
    with pytest.raises(InputError) as err:
        load_settings(model_dir=tmp_path, decision_hessian="exact")
    assert err.value.field == "decision_hessian"
    assert "analytic" in str(err.value) and "fd" in str(err.value)


def test_fd_hessian_service_decides_as_the_fd_controller(
    bundle_root: Path, bundle: ControllerBundle
):
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False,
                               decision_hessian="fd")
    body = _body(bundle)
    with TestClient(create_app(settings)) as client:
        served = client.app.state.registry.get(NAME).bundle  # type: ignore[attr-defined]
        response = client.post("/v1/decide-transition", json=body)
    assert served.settings.hessian == "fd"
    assert response.status_code == 200
    reference = ControllerBundle.load(
        bundle_root / NAME / VERSION, settings=ControlSettings(hessian="fd")
    ).decide_transition([body["soil_state"]], 0.65, body["remaining_stroke"], k=8,
                        **bundle_arm(arm_state(bundle)))
    got = response.json()
    assert got["decision"] == reference.decision
    assert got["scoop_cost"] == pytest.approx(reference.scoop_cost, rel=1e-9)
    assert [o["cost"] for o in got["drag_options"]] == pytest.approx(
        [o.cost for o in reference.drag_options], rel=1e-9)


def test_prepare_targets_are_parsed_and_checked(tmp_path: Path):
    assert load_settings(model_dir=tmp_path).prepare_targets == []
    assert load_settings(model_dir=tmp_path, prepare_targets="0.4, 0.65").prepare_targets == [
        0.4, 0.65]
    for bad in ("x", "0", "2.0"):
        with pytest.raises(InputError) as err:
            load_settings(model_dir=tmp_path, prepare_targets=bad)
        assert str(err.value.field).startswith("prepare_targets")


def test_a_loaded_bundle_has_its_prepared_targets_solved(bundle_root: Path):
    from bucketfill.models.starts import tables_of

    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False,
                               prepare_targets=[0.41, 0.65])
    with TestClient(create_app(settings)) as client:
        served = client.app.state.registry.get(NAME).bundle  # type: ignore[attr-defined]
        (table,) = tables_of(served.fill_model)
        assert table.solved_targets == pytest.approx([0.40, 0.65])
        body = _body(served)
        response = client.post("/v1/decide-transition", json={**body, "target_fill": 0.65})
        assert response.status_code == 200
        assert table.solved_targets == pytest.approx([0.40, 0.65])  # nothing solved again
    plain = ServiceSettings(model_dir=bundle_root, load_in_background=False)
    with TestClient(create_app(plain)) as client:
        served = client.app.state.registry.get(NAME).bundle  # type: ignore[attr-defined]
        assert tables_of(served.fill_model) == []  # solved by the first request instead
