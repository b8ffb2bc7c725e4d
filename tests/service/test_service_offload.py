"""Decisions in child processes (``model_processes``, :mod:`bucketfill.service.offload`).

A decision handed to a child must be the one the worker's bundle gives (same files, same
controller settings), errors must come back as the same errors with their fields, the deadline
must stop the child's work, a child that dies must not cost the request its answer, and the
service must hand over only decisions that run beside other model work."""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from service_fixtures import NAME, VERSION, arm_state, bundle_arm

from bucketfill.core.errors import InputError, WorkCancelled
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.service.admission import HEAVY, Admission
from bucketfill.service.app import control_settings, create_app
from bucketfill.service.offload import DecisionProcesses
from bucketfill.service.settings import ServiceSettings, load_settings

GIVE_UP_S = 120.0
"""How long a test waits for a child to start (never a measured threshold)."""


def _kwargs(bundle: ControllerBundle, target: float = 0.65) -> dict[str, Any]:
    X = bundle.fill_model.train_X
    s = np.asarray(X[len(X) // 2, :bundle.n_soil], dtype=float)
    return {"s": s, "y_d": target, "remaining_stroke": 3.5 * bundle.drag_step,
            **bundle_arm(arm_state(bundle))}


def _reference(bundle: ControllerBundle, **kwargs: Any) -> Any:
    """The bundle's decision in this process on one torch thread, as the service's lone
    decisions and its children run: the same computation, product for product (on the CPUs'
    threads a product's sums run in another order, and a round-off difference can tip an
    optimiser's ftol test: costs that differ by ~ftol, 1e-10)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return bundle.decide_transition(**kwargs)
    finally:
        torch.set_num_threads(threads)


def _same(a: Any, b: Any) -> None:
    # the same computation on one torch thread each (see _reference): equal to round-off
    assert a.decision == b.decision
    assert a.scoop_cost == pytest.approx(b.scoop_cost, rel=1e-9)
    # the optimiser stops within its tolerance (gtol 1e-7 on the unit box) of the optimum
    assert a.scoop.action == pytest.approx(b.scoop.action, abs=1e-8)
    assert [(o.length, o.n_samples) for o in a.drag_options] == \
        [(o.length, o.n_samples) for o in b.drag_options]
    assert [o.cost for o in a.drag_options] == pytest.approx([o.cost for o in b.drag_options],
                                                             rel=1e-9)
    assert [o.stderr for o in a.drag_options] == pytest.approx(
        [o.stderr for o in b.drag_options], rel=1e-6, abs=1e-12)


@pytest.fixture(scope="module")
def processes(bundle_root: Path) -> Iterator[DecisionProcesses]:
    settings = ServiceSettings(model_dir=bundle_root)
    pool = DecisionProcesses(1, 1, control_settings(settings))
    yield pool
    pool.close()


@pytest.fixture(scope="module")
def served_bundle(bundle_root: Path) -> ControllerBundle:
    """The bundle as the service loads it (its controller settings)."""
    settings = ServiceSettings(model_dir=bundle_root)
    return ControllerBundle.load(bundle_root / NAME / VERSION,
                                 settings=control_settings(settings))


def test_a_child_decides_exactly_as_the_bundle_in_the_worker(
    processes: DecisionProcesses, bundle_root: Path, served_bundle: ControllerBundle
):
    for target in (0.4, 0.65, 0.95):
        kwargs = _kwargs(served_bundle, target)
        got = processes.decide(bundle_root / NAME / VERSION, kwargs)
        assert got is not None
        _same(got, _reference(served_bundle, **kwargs))
    # importance sampling with a sample count: the same draws, so the same estimates
    kwargs = {**_kwargs(served_bundle), "k": 8}
    got = processes.decide(bundle_root / NAME / VERSION, kwargs)
    assert got is not None and [o.n_samples for o in got.drag_options] == [8, 8, 8]
    _same(got, _reference(served_bundle, **kwargs))


def test_a_childs_error_comes_back_with_its_type_and_field(
    processes: DecisionProcesses, bundle_root: Path, served_bundle: ControllerBundle
):
    with pytest.raises(InputError) as err:
        processes.decide(bundle_root / NAME / VERSION, {**_kwargs(served_bundle), "k": 0})
    assert err.value.field == "samples"
    assert "samples must be in" in err.value.message


def test_the_deadline_stops_the_childs_work(
    processes: DecisionProcesses, bundle_root: Path, served_bundle: ControllerBundle
):
    with pytest.raises(WorkCancelled):
        processes.decide(bundle_root / NAME / VERSION, _kwargs(served_bundle),
                         deadline=time.monotonic() - 1.0)
    # and the child serves the next request
    assert processes.decide(bundle_root / NAME / VERSION, _kwargs(served_bundle)) is not None


def test_a_child_is_taken_only_while_one_is_free(processes: DecisionProcesses):
    with processes.child() as first:
        with processes.child() as second:
            assert (first, second) == (True, False)
    with processes.child() as again:
        assert again


def test_a_dead_child_costs_no_answer_and_the_pool_is_replaced(
    bundle_root: Path, served_bundle: ControllerBundle
):
    pool = DecisionProcesses(1, 1, control_settings(ServiceSettings(model_dir=bundle_root)))
    try:
        path = bundle_root / NAME / VERSION
        assert pool.decide(path, _kwargs(served_bundle)) is not None
        (pid,) = pool.pids()
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + GIVE_UP_S
        outcome: Any = pool.decide(path, _kwargs(served_bundle))
        # the kill may land before or during that call: None (the caller decides itself) while
        # the pool is broken, a decision from the new pool after
        while outcome is None and time.monotonic() < deadline:
            outcome = pool.decide(path, _kwargs(served_bundle))
        assert outcome is not None
        _same(outcome, _reference(served_bundle, **_kwargs(served_bundle)))
        assert pool.pids() and pid not in pool.pids()
        assert _gone(pid)
    finally:
        pool.close()


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has exited (and been reaped by the fork server) within
    GIVE_UP_S."""
    deadline = time.monotonic() + GIVE_UP_S
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_a_child_stuck_past_its_deadline_is_stopped_and_replaced(
    bundle_root: Path, monkeypatch: pytest.MonkeyPatch
):
    from bucketfill.service import offload

    monkeypatch.setattr(offload, "OVERRUN_S", 0.5)
    pool = DecisionProcesses(1, 1, control_settings(ServiceSettings(model_dir=bundle_root)))
    try:
        first = pool.run(os.getpid)
        assert isinstance(first, int) and first != os.getpid()
        # work that ignores its deadline (a decision's loops stop at it; this does not)
        with pytest.raises(WorkCancelled, match="past its deadline"):
            pool.run(time.sleep, 60.0, deadline=time.monotonic() + 0.2)
        assert _gone(first)  # the stuck child was stopped
        second = pool.run(os.getpid)
        assert isinstance(second, int) and second != first
    finally:
        pool.close()


def test_a_closed_pool_hands_nothing_over_and_warms_nothing(
    bundle_root: Path, served_bundle: ControllerBundle
):
    pool = DecisionProcesses(1, 1, control_settings(ServiceSettings(model_dir=bundle_root)))
    pool.close()
    path = bundle_root / NAME / VERSION
    pool.warm([path])  # no error: the registry's activation hook calls it
    assert not pool.ready(path)
    assert pool.decide(path, _kwargs(served_bundle)) is None  # the caller decides itself


def test_model_processes_is_a_checked_setting(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    with pytest.raises(InputError) as err:
        load_settings(model_dir=tmp_path, model_processes=-1)
    assert err.value.field == "model_processes"
    monkeypatch.setenv("BUCKETFILL_MODEL_PROCESSES", "2")
    assert load_settings(model_dir=tmp_path).model_processes == 2
    with pytest.raises(ValueError, match="processes must be >= 1"):
        DecisionProcesses(0, 1, control_settings(load_settings(model_dir=tmp_path)))


@pytest.fixture()
def offload_client(bundle_root: Path) -> Iterator[TestClient]:
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False,
                               model_processes=1)
    with TestClient(create_app(settings)) as client:
        yield client


def _body(bundle: ControllerBundle) -> dict[str, Any]:
    X = bundle.fill_model.train_X
    return {"soil_state": [float(v) for v in X[len(X) // 2, :bundle.n_soil]],
            **arm_state(bundle), "target_fill": 0.65, "remaining_stroke": 3.5 * bundle.drag_step}


def _counting(offload: DecisionProcesses) -> list[Any]:
    calls: list[Any] = []
    original = offload.decide

    def decide(path: Path, kwargs: dict[str, Any], deadline: float = math.inf) -> Any:
        out = original(path, kwargs, deadline)
        calls.append(out)
        return out

    offload.decide = decide  # type: ignore[method-assign]
    return calls


def _wait_ready(client: TestClient) -> DecisionProcesses:
    """The app's decision processes once they have loaded the active version."""
    app = client.app
    offload: DecisionProcesses = app.state.offload  # type: ignore[attr-defined]
    path = app.state.registry.get(NAME).path  # type: ignore[attr-defined]
    deadline = time.monotonic() + GIVE_UP_S
    while not offload.ready(path):  # the child loads the bundle set after the worker has
        assert time.monotonic() < deadline, "the child did not load the bundle set"
        time.sleep(0.05)
    return offload


def _beside_other_work(client: TestClient, body: dict[str, Any]) -> Any:
    """POST a decision while a slot of the model's heavy lane is held (other model work)."""
    admission: Admission = client.app.state.admission  # type: ignore[attr-defined]
    portal = client.portal
    assert portal is not None
    portal.call(lambda: admission.acquire(NAME, kind=HEAVY))
    try:
        return client.post("/v1/decide-transition", json=body)
    finally:
        portal.call(admission.release, NAME, HEAVY)


def _runs(client: TestClient, where: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith("bucketfill_decision_runs_total{") and f'where="{where}"' in line:
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_the_service_hands_over_only_decisions_beside_other_model_work(
    offload_client: TestClient, served_bundle: ControllerBundle
):
    calls = _counting(_wait_ready(offload_client))
    body = _body(served_bundle)
    reference = _reference(served_bundle, **_kwargs(served_bundle))

    alone = offload_client.post("/v1/decide-transition", json=body)
    assert alone.status_code == 200
    assert calls == []  # a lone decision stays in the worker's thread
    beside = _beside_other_work(offload_client, body)
    assert beside.status_code == 200
    assert len(calls) == 1 and calls[0] is not None
    for got in (alone.json(), beside.json()):
        assert got["decision"] == reference.decision
        assert got["scoop_cost"] == pytest.approx(reference.scoop_cost, rel=1e-9)
        assert [o["cost"] for o in got["drag_options"]] == pytest.approx(
            [o.cost for o in reference.drag_options], rel=1e-9)
    assert (_runs(offload_client, "thread"), _runs(offload_client, "child")) == (1.0, 1.0)


def test_a_reloaded_version_is_handed_over_once_the_child_has_loaded_it(
    model_dir: Path, served_bundle: ControllerBundle
):
    from service_fixtures import add_version

    settings = ServiceSettings(model_dir=model_dir, load_in_background=False,
                               model_processes=1)
    with TestClient(create_app(settings)) as client:
        _wait_ready(client)
        newer = VERSION + "-b"
        add_version(model_dir, NAME, VERSION, newer)
        assert client.post(f"/v1/models/{NAME}/reload").status_code == 200
        offload = _wait_ready(client)
        assert offload.ready(model_dir / NAME / newer)
        calls = _counting(offload)
        response = _beside_other_work(client, _body(served_bundle))
        assert response.status_code == 200
        assert response.headers["X-Model-Version"] == newer
        assert response.json()["model"]["version"] == newer
        assert len(calls) == 1 and calls[0] is not None


def test_the_service_without_model_processes_starts_none(client: TestClient):
    assert client.app.state.offload is None  # type: ignore[attr-defined]


def _helpers(tag: str) -> set[int]:
    """The multiprocessing processes (fork server, children, resource tracker) of the server
    started with ``BUCKETFILL_SERVE_TAG=tag`` in its environment, which they inherit (found by
    it, not by parent: they are re-parented to init when the worker dies)."""
    out: set[int] = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().decode(errors="replace")
            environ = (entry / "environ").read_bytes()
        except OSError:
            continue
        if f"BUCKETFILL_SERVE_TAG={tag}".encode() in environ and "multiprocessing" in cmd:
            out.add(int(entry.name))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGKILL])
def test_a_served_worker_decides_beside_its_child_and_leaves_no_process(
    model_dir: Path, served_bundle: ControllerBundle, stop: signal.Signals
):
    import concurrent.futures
    import json
    import urllib.request

    from service_fixtures import served

    tag = f"{os.getpid()}-{int(stop)}"
    with served(model_dir, env={"BUCKETFILL_MODEL_PROCESSES": "1",
                                "BUCKETFILL_SERVE_TAG": tag}) as (url, proc):
        body = json.dumps(_body(served_bundle)).encode()

        def decide(_: int) -> dict[str, Any]:
            req = urllib.request.Request(f"{url}/v1/decide-transition", data=body,
                                         headers={"content-type": "application/json"})
            with urllib.request.urlopen(req, timeout=60) as resp:
                return json.loads(resp.read())  # type: ignore[no-any-return]

        deadline = time.monotonic() + GIVE_UP_S
        while len(_helpers(tag)) < 2:  # the fork server and the child
            assert time.monotonic() < deadline, "no decision process started"
            time.sleep(0.1)
        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            answers = list(pool.map(decide, range(8)))
        reference = _reference(served_bundle, **_kwargs(served_bundle))
        for got in answers:
            assert got["decision"] == reference.decision
            assert got["scoop_cost"] == pytest.approx(reference.scoop_cost, rel=1e-9)
        proc.send_signal(stop)
        proc.wait(timeout=60)
        deadline = time.monotonic() + GIVE_UP_S
        while _helpers(tag):
            assert time.monotonic() < deadline, f"left behind: {_helpers(tag)}"
            time.sleep(0.1)
