"""Bounded work: admission per model, deadlines that stop the model work, and no 500 for
numerical failures (issue 12)."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from service_fixtures import NAME, arm_state

from bucketfill.core.errors import WorkCancelled
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.service.admission import Admission
from bucketfill.service.app import create_app
from bucketfill.service.errors import ApiError, status_for
from bucketfill.service.settings import ServiceSettings


def _soil(bundle: ControllerBundle) -> list[float]:
    X = bundle.fill_model.train_X
    return [float(v) for v in X[len(X) // 2, : bundle.n_soil]]


def _heavy(bundle: ControllerBundle) -> dict[str, Any]:
    """The largest decision the default limits allow (64 drag options x 256 samples)."""
    return {
        "soil_state": _soil(bundle),
        **arm_state(bundle),
        "target_fill": 0.65,
        "remaining_stroke": 64.5 * bundle.drag_step,
        "samples": 256,
    }


def _scoop(bundle: ControllerBundle) -> dict[str, Any]:
    return {"soil_state": _soil(bundle), **arm_state(bundle), "target_fill": 0.65}


# --------------------------------------------------------------------------- Admission
def test_admission_runs_queues_then_refuses_with_retry_after():
    async def scenario() -> tuple[list[str], ApiError, tuple[int, int]]:
        adm = Admission(concurrency=1, queue=1, retry_after_s=7)
        order: list[str] = []
        await adm.acquire("m")
        order.append("first runs")

        async def second() -> None:
            await adm.acquire("m")
            order.append("second runs")

        waiter = asyncio.ensure_future(second())
        await asyncio.sleep(0)
        with pytest.raises(ApiError) as refused:
            await adm.acquire("m")
        load_full = adm.load("m")
        adm.release("m")  # the slot passes to the waiting request
        await waiter
        adm.release("m")
        order.append(f"idle {adm.load('m')}")
        return order, refused.value, load_full

    order, refused, load_full = asyncio.run(scenario())
    assert load_full == (1, 1)
    assert order == ["first runs", "second runs", "idle (0, 0)"]
    assert (refused.status, refused.code) == (503, "overloaded")
    assert refused.headers == {"Retry-After": "7"}


def test_admission_waiter_leaves_the_queue_at_its_deadline():
    async def scenario() -> tuple[ApiError, tuple[int, int], tuple[int, int]]:
        adm = Admission(concurrency=1, queue=4, retry_after_s=1)
        await adm.acquire("m")
        with pytest.raises(ApiError) as late:
            await adm.acquire("m", deadline=time.monotonic() + 0.01)
        during = adm.load("m")
        adm.release("m")
        return late.value, during, adm.load("m")

    late, during, after = asyncio.run(scenario())
    assert (late.status, late.code) == (503, "timeout")
    assert during == (1, 0)
    assert after == (0, 0)


def test_admission_refuses_at_once_when_the_expected_wait_is_over_the_bound():
    async def scenario() -> tuple[ApiError, tuple[int, int], float]:
        adm = Admission(concurrency=1, queue=8, retry_after_s=3, max_wait_s=0.5)
        adm.record("m", 1.0)  # the lane's work takes about 1 s a request
        await adm.acquire("m")
        expected = adm.expected_wait("m")
        with pytest.raises(ApiError) as refused:
            await adm.acquire("m")  # would wait about 1 s for the one slot: refused, not queued
        load = adm.load("m")
        adm.release("m")
        return refused.value, load, expected

    refused, load, expected = asyncio.run(scenario())
    assert expected == pytest.approx(1.0)
    assert (refused.status, refused.code) == (503, "overloaded")
    assert refused.headers == {"Retry-After": "3"}
    assert "0.5 s" in refused.message
    assert load == (1, 0)  # nothing joined the queue


def test_admission_queues_while_the_expected_wait_is_within_the_bound():
    async def scenario() -> list[float]:
        adm = Admission(concurrency=2, queue=8, retry_after_s=1, max_wait_s=0.5)
        adm.record("m", 0.4)
        await adm.acquire("m")
        await adm.acquire("m")
        waits = [adm.expected_wait("m")]  # (0 waiting + 1) * 0.4 / 2
        first = asyncio.ensure_future(adm.acquire("m"))
        await asyncio.sleep(0)
        waits.append(adm.expected_wait("m"))  # (1 + 1) * 0.4 / 2
        second = asyncio.ensure_future(adm.acquire("m"))
        await asyncio.sleep(0)
        waits.append(adm.expected_wait("m"))  # (2 + 1) * 0.4 / 2 = 0.6: the next is refused
        with pytest.raises(ApiError):
            await adm.acquire("m")
        for _ in range(2):
            adm.release("m")
        await first
        await second
        for _ in range(2):
            adm.release("m")
        return waits

    assert asyncio.run(scenario()) == pytest.approx([0.2, 0.4, 0.6])


def test_admission_waiter_leaves_with_overloaded_at_the_wait_bound():
    async def scenario() -> tuple[ApiError, tuple[int, int]]:
        adm = Admission(concurrency=1, queue=4, retry_after_s=2, max_wait_s=0.01)
        await adm.acquire("m")
        with pytest.raises(ApiError) as late:
            await adm.acquire("m")  # no deadline: the wait bound ends the wait
        during = adm.load("m")
        adm.release("m")
        return late.value, during

    late, during = asyncio.run(scenario())
    assert (late.status, late.code) == (503, "overloaded")
    assert late.headers == {"Retry-After": "2"}
    assert during == (1, 0)


def test_admission_work_time_is_a_moving_average():
    adm = Admission(concurrency=1, queue=1, retry_after_s=1)
    assert adm.work_seconds("m") is None
    adm.record("m", 1.0)
    adm.record("m", 2.0)
    adm.record("m", math.nan)  # ignored
    assert adm.work_seconds("m") == pytest.approx(1.0 + Admission.EWMA_WEIGHT * 1.0)
    assert adm.work_seconds("other") is None


def test_lanes_are_per_model():
    async def scenario() -> None:
        adm = Admission(concurrency=1, queue=0, retry_after_s=1)
        await adm.acquire("a")
        await adm.acquire("b")  # another model's lane is free
        with pytest.raises(ApiError):
            await adm.acquire("a")

    asyncio.run(scenario())


def test_cancelled_work_maps_to_503_timeout():
    assert status_for(WorkCancelled("stopped")) == (503, "timeout")


# --------------------------------------------------------------------------- over HTTP (app)
@pytest.mark.parametrize("app_client", [{"model_concurrency": 1, "model_queue": 0}],
                         indirect=True)
def test_model_request_beyond_the_lane_is_refused_at_once(
    app_client: TestClient, bundle: ControllerBundle
):
    admission: Admission = app_client.app.state.admission  # type: ignore[attr-defined]
    app_client.portal.call(admission.acquire, NAME)  # type: ignore[union-attr]
    try:
        response = app_client.post("/v1/optimise-scoop", json=_scoop(bundle))
        light = app_client.get("/v1/models")
    finally:
        app_client.portal.call(admission.release, NAME)  # type: ignore[union-attr]
    assert response.status_code == 503
    assert response.headers["Retry-After"] == "1"
    error = response.json()["error"]
    assert error["code"] == "overloaded"
    assert set(error) == {"code", "message", "field"}
    assert light.status_code == 200  # a light request is still answered
    assert app_client.post("/v1/optimise-scoop", json=_scoop(bundle)).status_code == 200
    assert admission.load(NAME) == (0, 0)


@pytest.mark.parametrize("app_client", [{"model_concurrency": 1, "model_queue": 4,
                                         "model_queue_wait_s": 0.05}], indirect=True)
def test_model_request_waiting_past_the_wait_bound_gets_503_overloaded(
    app_client: TestClient, bundle: ControllerBundle
):
    admission: Admission = app_client.app.state.admission  # type: ignore[attr-defined]
    app_client.portal.call(admission.acquire, NAME)  # type: ignore[union-attr]
    try:
        response = app_client.post("/v1/optimise-scoop", json=_scoop(bundle))
    finally:
        app_client.portal.call(admission.release, NAME)  # type: ignore[union-attr]
    assert response.status_code == 503
    assert response.json()["error"]["code"] == "overloaded"
    assert response.headers["Retry-After"] == "1"
    assert admission.load(NAME) == (0, 0)
    assert app_client.post("/v1/optimise-scoop", json=_scoop(bundle)).status_code == 200


def test_model_requests_record_their_work_time(app_client: TestClient, bundle: ControllerBundle):
    admission: Admission = app_client.app.state.admission  # type: ignore[attr-defined]
    assert admission.work_seconds(NAME) is None
    assert app_client.post("/v1/optimise-scoop", json=_scoop(bundle)).status_code == 200
    work = admission.work_seconds(NAME)
    assert work is not None and work > 0


@pytest.mark.parametrize("app_client", [{"request_timeout_s": 0.05}], indirect=True)
def test_timed_out_decision_stops_its_work(app_client: TestClient, bundle: ControllerBundle):
    app = app_client.app
    model = app.state.registry.get(NAME)  # type: ignore[attr-defined]
    outcome: list[str] = []
    inner = model.bundle.decide_transition

    def recording(*args: Any, **kwargs: Any) -> Any:
        try:
            result = inner(*args, **kwargs)
        except WorkCancelled:
            outcome.append("cancelled")
            raise
        outcome.append("finished")
        return result

    model.bundle.decide_transition = recording
    try:
        response = app_client.post("/v1/decide-transition", json=_heavy(bundle))
        assert response.status_code == 503
        assert response.json()["error"]["code"] == "timeout"
        admission: Admission = app.state.admission  # type: ignore[attr-defined]
        give_up = time.monotonic() + 60.0  # the deadline plus a generous margin
        while (outcome == [] or admission.load(NAME) != (0, 0)) and time.monotonic() < give_up:
            time.sleep(0.02)
    finally:
        model.bundle.decide_transition = inner
    assert outcome == ["cancelled"]
    assert admission.load(NAME) == (0, 0)


def test_decision_without_deadline_pressure_is_unchanged(
    client: TestClient, bundle: ControllerBundle
):
    body = {**_heavy(bundle), "remaining_stroke": 2.5 * bundle.drag_step, "samples": 8}
    response = client.post("/v1/decide-transition", json=body)
    assert response.status_code == 200
    reference = bundle.decide_transition(
        [body["soil_state"]], 0.65, body["remaining_stroke"], k=8,
        **{"depth": body.get("penetration_depth"), "dragged": body.get("dragged_length")}
        if bundle.needs_proprio else {},
    )
    got = response.json()
    assert got["decision"] == reference.decision
    assert got["scoop_cost"] == pytest.approx(reference.scoop_cost, rel=1e-12)
    assert [o["cost"] for o in got["drag_options"]] == pytest.approx(
        [o.cost for o in reference.drag_options], rel=1e-12
    )


# --------------------------------------------------------------------------- no 500
def _nan_jet(jet: Any) -> Any:
    return jet._replace(**{k: v * math.nan for k, v in jet._asdict().items() if v is not None})


class _NaNBound:
    """A bound fused jet whose every value and derivative is NaN."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def evaluate(self, rows: Any, values: Any) -> Any:
        jet, state = self._inner.evaluate(rows, values)
        return _nan_jet(jet), state

    def curvature(self, *args: Any, **kwargs: Any) -> Any:
        return tuple(t * math.nan for t in self._inner.curvature(*args, **kwargs))

    def at(self, *args: Any, **kwargs: Any) -> Any:
        return _nan_jet(self._inner.at(*args, **kwargs))

    @property
    def _log_c(self) -> list[Any]:
        # what the compiled loop reads (models.compiled): NaN kernel rows, NaN everything
        return [c * math.nan for c in self._inner._log_c]


class _NaNModel:
    """A fitted model whose every prediction is NaN (a model far outside its data), by the
    torch latent and by the fused jet of the analytic path alike."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def latent(self, X: Any) -> Any:
        lat = self._inner.latent(X)
        return type(lat)(*(t * math.nan for t in lat))

    def bind_fused_jet(self, X: Any, cols: Any) -> Any:
        return _NaNBound(self._inner.bind_fused_jet(X, cols))


@pytest.fixture()
def nan_client(bundle_root: Path, request: pytest.FixtureRequest) -> Iterator[TestClient]:
    """An app whose fill model (param "fill", the default) or soil models ("soil") answer NaN."""
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False)
    with TestClient(create_app(settings)) as client:
        bundle = client.app.state.registry.get(NAME).bundle  # type: ignore[attr-defined]
        if getattr(request, "param", "fill") == "fill":
            bundle.fill_model = _NaNModel(bundle.fill_model)
        else:
            bundle.soil_models = [_NaNModel(m) for m in bundle.soil_models]
        yield client


def _endpoint_bodies(bundle: ControllerBundle) -> dict[str, dict[str, Any]]:
    s, arm = _soil(bundle), arm_state(bundle)
    action = [float(v) for v in bundle.action_bounds.mean(axis=1)]
    return {
        "/v1/predict": {"fill": [{"soil_state": s, "action": action, **arm}]},
        "/v1/optimise-scoop": _scoop(bundle),
        "/v1/decide-transition": {**_scoop(bundle), "remaining_stroke": 2 * bundle.drag_step,
                                  "samples": 4},
    }


@pytest.mark.parametrize("path", ["/v1/predict", "/v1/optimise-scoop", "/v1/decide-transition"])
def test_numerical_failure_is_422_not_500(
    nan_client: TestClient, bundle: ControllerBundle, path: str
):
    response = nan_client.post(path, json=_endpoint_bodies(bundle)[path])
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "numerical_failure"


@pytest.mark.parametrize("nan_client", ["soil"], indirect=True)
def test_soil_prediction_numerical_failure_is_422(nan_client: TestClient, bundle: ControllerBundle):
    body = {"soil": [{"soil_state": _soil(bundle), "drag_length": bundle.drag_step}]}
    response = nan_client.post("/v1/predict", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "numerical_failure"


@pytest.mark.parametrize("path", ["/v1/predict", "/v1/optimise-scoop", "/v1/decide-transition"])
def test_extreme_finite_soil_state_is_422(client: TestClient, bundle: ControllerBundle, path: str):
    body = _endpoint_bodies(bundle)[path]
    item = body["fill"][0] if path == "/v1/predict" else body
    item["soil_state"] = [0.0, 1e308][: bundle.n_soil] + [0.0] * max(bundle.n_soil - 2, 0)
    response = client.post(path, json=body)
    assert response.status_code == 422
    assert response.json()["error"]["code"] in ("invalid_input", "numerical_failure")
