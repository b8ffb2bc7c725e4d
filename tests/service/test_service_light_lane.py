"""The light admission lane: predict has slots of its own beside the heavy lane of the
optimisations (optimise-scoop, decide-transition), so heavy work neither queues nor refuses it,
while the light lane is still bounded and refuses at once beyond its bound."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_fixtures import NAME, arm_state

from bucketfill.core.errors import InputError
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.service import routes
from bucketfill.service.admission import HEAVY, LIGHT, Admission, LaneBounds
from bucketfill.service.app import create_app
from bucketfill.service.errors import ApiError
from bucketfill.service.settings import load_settings

GIVE_UP_S = 60.0
"""How long a test waits for a state it needs before failing (never a measured threshold)."""


def _soil(bundle: ControllerBundle) -> list[float]:
    X = bundle.fill_model.train_X
    return [float(v) for v in X[len(X) // 2, : bundle.n_soil]]


def _predict_body(bundle: ControllerBundle) -> dict[str, Any]:
    action = [float(v) for v in np.asarray(bundle.action_bounds).mean(axis=1)]
    return {"fill": [{"soil_state": _soil(bundle), "action": action, **arm_state(bundle)}]}


def _scoop(bundle: ControllerBundle) -> dict[str, Any]:
    return {"soil_state": _soil(bundle), **arm_state(bundle), "target_fill": 0.65}


def _decision(bundle: ControllerBundle) -> dict[str, Any]:
    return {**_scoop(bundle), "remaining_stroke": 2.5 * bundle.drag_step, "samples": 8}


def _wait_until(condition: Callable[[], bool], what: str) -> None:
    give_up = time.monotonic() + GIVE_UP_S
    while not condition():
        if time.monotonic() > give_up:
            pytest.fail(f"never reached: {what}")
        time.sleep(0.01)


# --------------------------------------------------------------------------- Admission
def test_light_lane_is_free_while_the_heavy_lane_and_its_queue_are_full():
    async def scenario() -> dict[str, Any]:
        adm = Admission(concurrency=1, queue=1, retry_after_s=4, max_wait_s=60.0,
                        light=LaneBounds(concurrency=1, queue=0))
        await adm.acquire("m")
        waiter = asyncio.ensure_future(adm.acquire("m"))  # the heavy queue's one place
        await asyncio.sleep(0)
        with pytest.raises(ApiError) as heavy_refused:
            await adm.acquire("m")
        await adm.acquire("m", kind=LIGHT)  # not queued behind, nor refused by, heavy work
        seen = {"heavy": adm.load("m"), "light": adm.load("m", LIGHT),
                "running": adm.running_total(), "heavy_refused": heavy_refused.value}
        with pytest.raises(ApiError) as light_refused:
            await adm.acquire("m", kind=LIGHT)  # beyond the light lane's own bound
        seen["light_refused"] = light_refused.value
        adm.release("m", LIGHT)
        adm.release("m")  # the heavy slot passes to the waiter
        await waiter
        adm.release("m")
        seen["after"] = (adm.load("m"), adm.load("m", LIGHT), adm.running_total())
        return seen

    seen = asyncio.run(scenario())
    assert seen["heavy"] == (1, 1)
    assert seen["light"] == (1, 0)
    assert seen["running"] == 2  # a predict beside a decision: neither runs alone
    assert (seen["heavy_refused"].status, seen["heavy_refused"].code) == (503, "overloaded")
    refused = seen["light_refused"]
    assert (refused.status, refused.code) == (503, "overloaded")
    assert refused.headers == {"Retry-After": "4"}
    assert "light requests" in refused.message
    assert "light" not in seen["heavy_refused"].message
    assert seen["after"] == ((0, 0), (0, 0), 0)


def test_light_lane_has_its_own_work_time_and_bounds():
    async def scenario() -> tuple[float, float, ApiError]:
        adm = Admission(concurrency=1, queue=8, retry_after_s=1, max_wait_s=0.5,
                        light=LaneBounds(concurrency=2, queue=8, max_wait_s=0.5))
        adm.record("m", 1.0)  # a decision takes about 1 s
        adm.record("m", 0.01, kind=LIGHT)  # a predict about 10 ms
        await adm.acquire("m")
        await adm.acquire("m", kind=LIGHT)
        await adm.acquire("m", kind=LIGHT)
        heavy_wait, light_wait = adm.expected_wait("m"), adm.expected_wait("m", LIGHT)
        with pytest.raises(ApiError) as refused:
            await adm.acquire("m")  # about 1 s behind the running decision: over the bound
        waiter = asyncio.ensure_future(adm.acquire("m", kind=LIGHT))  # queued: ~5 ms
        await asyncio.sleep(0)
        adm.release("m", LIGHT)
        await waiter
        for _ in range(2):
            adm.release("m", LIGHT)
        adm.release("m")
        return heavy_wait, light_wait, refused.value

    heavy_wait, light_wait, refused = asyncio.run(scenario())
    assert heavy_wait == pytest.approx(1.0)
    assert light_wait == pytest.approx(0.01 / 2)  # its own average, over its own 2 slots
    assert refused.code == "overloaded"


def test_admission_without_light_bounds_gives_the_light_lane_the_heavy_bounds():
    adm = Admission(concurrency=3, queue=5, retry_after_s=1, max_wait_s=0.25)
    assert adm.bounds[LIGHT] == adm.bounds[HEAVY] == LaneBounds(3, 5, 0.25)
    assert adm.work_seconds("m", LIGHT) is None


def test_unknown_lane_kind_is_an_error():
    adm = Admission(concurrency=1, queue=0, retry_after_s=1)
    with pytest.raises(ValueError, match="unknown lane kind 'medium'"):
        adm.load("m", "medium")
    with pytest.raises(ValueError, match="unknown lane kind"):
        asyncio.run(adm.acquire("m", kind="medium"))
    assert adm.running_total() == 0


# --------------------------------------------------------------------------- over HTTP (app)
@pytest.mark.parametrize("app_client", [{"model_concurrency": 1, "model_queue": 1,
                                         "model_queue_wait_s": 60.0, "torch_threads": 1,
                                         "solo_torch_threads": 4}], indirect=True)
def test_predict_is_answered_while_decisions_fill_the_heavy_lane_and_its_queue(
    app_client: TestClient, bundle: ControllerBundle, monkeypatch: pytest.MonkeyPatch
):
    app = app_client.app
    admission: Admission = app.state.admission  # type: ignore[attr-defined]
    model = app.state.registry.get(NAME)  # type: ignore[attr-defined]
    threads_seen: list[int] = []
    monkeypatch.setattr(routes, "_limit_torch_threads", threads_seen.append)
    go_on = threading.Event()
    inner = model.bundle.decide_transition

    def held(*args: Any, **kwargs: Any) -> Any:  # model work that runs until the test says
        go_on.wait(GIVE_UP_S)
        return inner(*args, **kwargs)

    monkeypatch.setattr(model.bundle, "decide_transition", held)
    answers: list[int] = []

    def decide() -> None:
        answers.append(app_client.post("/v1/decide-transition", json=_decision(bundle))
                       .status_code)

    workers = [threading.Thread(target=decide) for _ in range(2)]
    try:
        workers[0].start()
        _wait_until(lambda: admission.load(NAME) == (1, 0), "one decision running")
        workers[1].start()
        _wait_until(lambda: admission.load(NAME) == (1, 1), "a second decision queued")
        refused = app_client.post("/v1/optimise-scoop", json=_scoop(bundle))
        before = len(threads_seen)
        predicted = app_client.post("/v1/predict", json=_predict_body(bundle))
        predict_threads = threads_seen[before:]
        during = (admission.load(NAME), admission.load(NAME, LIGHT))
    finally:
        go_on.set()
        for worker in workers:
            worker.join(GIVE_UP_S)
    assert refused.status_code == 503  # the heavy lane and its queue are full...
    assert refused.json()["error"]["code"] == "overloaded"
    assert predicted.status_code == 200  # ...and the predict is answered all the same
    assert len(predicted.json()["fill"]) == 1
    assert predict_threads == [1]  # beside a running decision: not alone, torch_threads
    assert during == ((1, 1), (0, 0))
    assert answers == [200, 200]
    assert admission.load(NAME) == (0, 0)
    assert admission.work_seconds(NAME, LIGHT) is not None


@contextmanager
def _light_slot_held(app_client: TestClient) -> Iterator[None]:
    """One slot of the model's light lane held (in the app's event loop) while the block runs."""
    admission: Admission = app_client.app.state.admission  # type: ignore[attr-defined]
    portal = app_client.portal
    assert portal is not None
    portal.call(lambda: admission.acquire(NAME, kind=LIGHT))
    try:
        yield
    finally:
        portal.call(admission.release, NAME, LIGHT)


@pytest.mark.parametrize("app_client", [{"light_concurrency": 1, "light_queue": 0,
                                         "retry_after_s": 3}], indirect=True)
def test_predict_beyond_the_light_lane_is_refused_at_once(
    app_client: TestClient, bundle: ControllerBundle
):
    admission: Admission = app_client.app.state.admission  # type: ignore[attr-defined]
    with _light_slot_held(app_client):
        response = app_client.post("/v1/predict", json=_predict_body(bundle))
        heavy = app_client.post("/v1/optimise-scoop", json=_scoop(bundle))
        held = admission.load(NAME, LIGHT)
    assert response.status_code == 503
    assert response.headers["Retry-After"] == "3"
    error = response.json()["error"]
    assert error["code"] == "overloaded"
    assert set(error) == {"code", "message", "field"}
    assert "light requests" in error["message"]
    assert heavy.status_code == 200  # a full light lane does not stop the heavy one
    assert held == (1, 0)  # the refused predict did not queue
    assert app_client.post("/v1/predict", json=_predict_body(bundle)).status_code == 200
    assert admission.load(NAME, LIGHT) == (0, 0)


@pytest.mark.parametrize("app_client", [{"light_concurrency": 1, "light_queue": 2,
                                         "model_queue_wait_s": 0.05}], indirect=True)
def test_predict_waiting_past_the_wait_bound_in_the_light_lane_gets_503_overloaded(
    app_client: TestClient, bundle: ControllerBundle
):
    admission: Admission = app_client.app.state.admission  # type: ignore[attr-defined]
    with _light_slot_held(app_client):
        response = app_client.post("/v1/predict", json=_predict_body(bundle))
    assert response.status_code == 503
    assert response.json()["error"]["code"] == "overloaded"
    assert response.headers["Retry-After"] == "1"
    assert admission.load(NAME, LIGHT) == (0, 0)


def test_heavy_requests_do_not_use_the_light_lane(app_client: TestClient,
                                                  bundle: ControllerBundle):
    admission: Admission = app_client.app.state.admission  # type: ignore[attr-defined]
    assert app_client.post("/v1/optimise-scoop", json=_scoop(bundle)).status_code == 200
    assert admission.work_seconds(NAME, LIGHT) is None
    assert admission.work_seconds(NAME) is not None
    assert app_client.post("/v1/predict", json=_predict_body(bundle)).status_code == 200
    assert admission.work_seconds(NAME, LIGHT) is not None


# --------------------------------------------------------------------------- settings
def test_light_lane_settings_default_and_reach_the_app(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch):
    defaults = load_settings(model_dir=tmp_path)
    assert (defaults.light_concurrency, defaults.light_queue) == (2, 8)
    monkeypatch.setenv("BUCKETFILL_LIGHT_CONCURRENCY", "3")
    monkeypatch.setenv("BUCKETFILL_LIGHT_QUEUE", "0")
    monkeypatch.setenv("BUCKETFILL_MODEL_QUEUE_WAIT_S", "0.25")
    settings = load_settings(model_dir=tmp_path)
    assert (settings.light_concurrency, settings.light_queue) == (3, 0)
    admission: Admission = create_app(settings).state.admission
    assert admission.bounds[LIGHT] == LaneBounds(3, 0, 0.25)
    assert admission.bounds[HEAVY] == LaneBounds(2, 8, 0.25)


@pytest.mark.parametrize(("name", "value"), [
    ("light_concurrency", "0"), ("light_concurrency", "two"), ("light_concurrency", "1025"),
    ("light_queue", "-1"), ("light_queue", "10001"), ("light_queue", "1.5"),
])
def test_bad_light_lane_setting_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, value: str
):
    env = f"BUCKETFILL_{name.upper()}"
    monkeypatch.setenv(env, value)
    with pytest.raises(InputError) as err:
        load_settings(model_dir=tmp_path)
    assert err.value.field == name
    assert env in str(err.value)


def test_heavy_and_light_slots_must_fit_the_thread_pool(tmp_path: Path):
    fits = load_settings(model_dir=tmp_path, thread_pool_size=8, model_concurrency=6,
                         light_concurrency=2)
    assert fits.model_concurrency + fits.light_concurrency == fits.thread_pool_size
    with pytest.raises(InputError) as err:
        load_settings(model_dir=tmp_path, thread_pool_size=8, model_concurrency=6,
                      light_concurrency=3)
    assert err.value.field == "light_concurrency"
    message = str(err.value)
    assert "model_concurrency (6) + light_concurrency (3)" in message
    assert "thread_pool_size (8)" in message
