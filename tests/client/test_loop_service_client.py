"""The edge client's service client: contract fields, retries, deadlines, error mapping.

The HTTP layer is httpx's own MockTransport (a real httpx client, a scripted server), plus real
sockets for the unreachable and the silent server.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator

import httpx
import numpy as np
import pytest

from bucketfill.client.service_client import (
    ModelFacts,
    ServiceClient,
    ServiceClientSettings,
    ServiceContractError,
    ServiceRejected,
    ServiceUnavailable,
    check_base_url,
)
from bucketfill.core.errors import InputError, ServiceError

DECIDE = {
    "model": {"name": "excavator", "version": "v0007"},
    "decision": "drag",
    "scoop": {"action": [0.01, 0.02, 0.03], "mean": 0.5, "variance": 0.01, "cost": 0.03,
              "status": "converged", "iterations": 4},
    "drag": {"step": 0.03},
    "scoop_cost": 0.031,
    "drag_step": 0.03,
    "drag_options": [
        {"length": 0.03, "cost": 0.02, "stderr": 0.001, "n_samples": 64, "ess": 40.0},
        {"length": 0.06, "cost": None, "stderr": None, "n_samples": 0, "ess": None},
    ],
    "extra_field_the_client_ignores": {"anything": 1},
}
SCOOP = {"model": {"name": "excavator", "version": "v0007"}, "action_names": ["u1", "u2", "u3"],
         "target_fill": 0.65, "action": [0.02, 0.04, 0.01], "mean": 0.64, "variance": 0.002,
         "cost": 0.0021, "status": "max_iter", "iterations": 30, "trajectory": None}

FAST = ServiceClientSettings(connect_timeout_s=1.0, read_timeout_s=1.0, deadline_s=5.0,
                             retries=2, backoff_s=0.01, probe_timeout_s=1.0)


def _client(handler: Callable[[httpx.Request], httpx.Response], **kw) -> ServiceClient:
    return ServiceClient("http://service.test:8000", transport=httpx.MockTransport(handler),
                         settings=kw.pop("settings", FAST), **kw)


def _error(status: int, code: str, message: str, field: str | None = None) -> httpx.Response:
    return httpx.Response(status, json={"error": {"code": code, "message": message,
                                                  "field": field}})


def test_decide_sends_the_depth_map_target_and_stroke_and_reads_the_contract_fields() -> None:
    seen: list[dict] = []

    def handler(request: httpx.Request) -> httpx.Response:
        assert request.url.path == "/v1/decide-transition"
        seen.append(json.loads(request.content))
        return httpx.Response(200, json=DECIDE)

    dm = np.arange(12, dtype=float).reshape(3, 4) / 100
    ans = _client(handler, model="excavator").decide_transition(
        depth_map=dm, target_fill=0.65, remaining_stroke=0.12)
    assert seen == [{"depth_map": dm.tolist(), "target_fill": 0.65, "remaining_stroke": 0.12,
                     "model": "excavator"}]
    assert ans.decision == "drag"
    np.testing.assert_array_equal(ans.action, [0.01, 0.02, 0.03])
    assert (ans.scoop_cost, ans.drag_step, ans.model_version) == (0.031, 0.03, "v0007")
    assert ans.drag_costs == [(0.03, 0.02), (0.06, None)]


def test_optimise_scoop_reads_action_mean_variance_status_version() -> None:
    client = _client(lambda r: httpx.Response(200, json=SCOOP))
    ans = client.optimise_scoop(soil_state=[0.1, -0.2], target_fill=0.65)
    np.testing.assert_array_equal(ans.action, [0.02, 0.04, 0.01])
    assert (ans.mean, ans.variance, ans.status, ans.model_version) == (0.64, 0.002, "max_iter",
                                                                        "v0007")


def test_predict_fill_reads_mean_and_variance_per_item() -> None:
    bodies: list[dict] = []

    def handler(request: httpx.Request) -> httpx.Response:
        bodies.append(json.loads(request.content))
        return httpx.Response(200, json={"fill": [{"mean": 0.4, "variance": 0.01},
                                                  {"mean": 0.7, "variance": 0.02}]})

    out = _client(handler).predict_fill([[0, 0, 0], [0.01, 0.02, 0.03]],
                                        soil_states=[[0.1, 0.2], [0.3, 0.4]])
    assert [(f.mean, f.variance) for f in out] == [(0.4, 0.01), (0.7, 0.02)]
    assert bodies[0]["fill"][1] == {"soil_state": [0.3, 0.4], "action": [0.01, 0.02, 0.03]}


def test_a_missing_contract_field_raises_service_contract_error() -> None:
    broken = {k: v for k, v in DECIDE.items() if k != "scoop_cost"}
    with pytest.raises(ServiceContractError, match="scoop_cost"):
        _client(lambda r: httpx.Response(200, json=broken)).decide_transition(
            soil_state=[0.0], target_fill=0.5, remaining_stroke=0.1)


def test_a_decision_outside_scoop_or_drag_raises_service_contract_error() -> None:
    odd = {**DECIDE, "decision": "dig"}
    with pytest.raises(ServiceContractError, match="decision"):
        _client(lambda r: httpx.Response(200, json=odd)).decide_transition(
            soil_state=[0.0], target_fill=0.5, remaining_stroke=0.1)


def test_unavailable_answers_are_retried_until_one_succeeds() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        if len(calls) < 3:
            return _error(503, "not_ready", "loading")
        return httpx.Response(200, json=SCOOP)

    client = _client(handler)
    assert client.optimise_scoop(soil_state=[0.0], target_fill=0.5).status == "max_iter"
    assert len(calls) == 3


def test_retries_are_bounded_then_service_unavailable() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        return _error(503, "not_ready", "no model loaded")

    with pytest.raises(ServiceUnavailable, match="no model loaded"):
        _client(handler).optimise_scoop(soil_state=[0.0], target_fill=0.5)
    assert len(calls) == 1 + FAST.retries


def test_transport_errors_are_retried() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        if len(calls) == 1:
            raise httpx.ConnectError("connection refused", request=request)
        return httpx.Response(200, json=SCOOP)

    _client(handler).optimise_scoop(soil_state=[0.0], target_fill=0.5)
    assert len(calls) == 2


def test_a_rejected_request_is_not_retried_and_names_the_field() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        return _error(422, "invalid_input", "depth_map must be 24×32", "depth_map")

    with pytest.raises(ServiceRejected) as err:
        _client(handler).optimise_scoop(depth_map=np.zeros((2, 2)), target_fill=0.5)
    assert len(calls) == 1
    assert err.value.status == 422 and err.value.field == "depth_map"
    assert "24×32" in err.value.message


def test_the_bearer_token_is_sent() -> None:
    auth: list[str | None] = []

    def handler(request: httpx.Request) -> httpx.Response:
        auth.append(request.headers.get("Authorization"))
        return httpx.Response(200, json=SCOOP)

    _client(handler, token="s3cret-token").optimise_scoop(soil_state=[0.0], target_fill=0.5)
    assert auth == ["Bearer s3cret-token"]


def test_a_slow_server_is_abandoned_at_the_deadline() -> None:
    release = threading.Event()

    def handler(request: httpx.Request) -> httpx.Response:
        release.wait(10.0)
        return httpx.Response(200, json=SCOOP)

    client = _client(handler)
    try:
        with pytest.raises(ServiceUnavailable, match=r"within 0\.3 s"):
            client.optimise_scoop(soil_state=[0.0], target_fill=0.5, deadline_s=0.3)
    finally:
        release.set()


@pytest.fixture()
def silent_server() -> Iterator[str]:
    """A TCP server on loopback that accepts and never answers."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    conns: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                conns.append(srv.accept()[0])
            except OSError:
                continue

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.getsockname()[1]}"
    stop.set()
    t.join()
    for c in conns:
        c.close()
    srv.close()


def test_a_silent_real_server_gives_service_unavailable(silent_server: str) -> None:
    settings = ServiceClientSettings(read_timeout_s=0.2, deadline_s=1.0, retries=1,
                                     backoff_s=0.01)
    with ServiceClient(silent_server, settings=settings) as client:
        with pytest.raises(ServiceUnavailable, match="timed out"):
            client.decide_transition(soil_state=[0.0], target_fill=0.5, remaining_stroke=0.1)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_probe_of_a_closed_port_says_unreachable() -> None:
    with ServiceClient(f"http://127.0.0.1:{_closed_port()}", settings=FAST) as client:
        with pytest.raises(ServiceUnavailable, match="unreachable"):
            client.probe()


def test_probe_waits_for_readiness() -> None:
    start = time.monotonic()

    def handler(request: httpx.Request) -> httpx.Response:
        assert request.url.path == "/readyz"
        if time.monotonic() - start < 0.3:
            return _error(503, "not_ready", "loading")
        return httpx.Response(200, json={"status": "ready", "models": []})

    _client(handler).probe(timeout_s=5.0)


def test_probe_of_a_never_ready_service_raises_not_ready() -> None:
    client = _client(lambda r: _error(503, "not_ready", "loading"))
    with pytest.raises(ServiceUnavailable, match="not ready"):
        client.probe(timeout_s=0.3)


def test_a_server_error_is_a_service_error_not_retried() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        return _error(500, "internal", "boom")

    with pytest.raises(ServiceError, match="boom") as err:
        _client(handler).optimise_scoop(soil_state=[0.0], target_fill=0.5)
    assert not isinstance(err.value, ServiceRejected | ServiceUnavailable)
    assert len(calls) == 1


@pytest.mark.parametrize("url", ["", "localhost:8000", "ftp://host", "http://", "http://h:99999",
                                 "http://host:8000/?q=1", "http://host:0"])
def test_malformed_service_urls_raise_input_error(url: str) -> None:
    with pytest.raises(InputError, match="service URL"):
        check_base_url(url)


def test_bad_call_arguments_raise_input_error_before_any_request() -> None:
    calls: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return httpx.Response(200, json=DECIDE)

    client = _client(handler)
    with pytest.raises(InputError, match="exactly one"):
        client.decide_transition(target_fill=0.5, remaining_stroke=0.1)
    with pytest.raises(InputError, match="depth_map"):
        client.decide_transition(depth_map=np.full((2, 2), np.nan), target_fill=0.5,
                                 remaining_stroke=0.1)
    with pytest.raises(InputError, match="remaining_stroke"):
        client.decide_transition(soil_state=[0.0], target_fill=0.5, remaining_stroke=-1.0)
    assert calls == []


def test_bad_settings_raise_input_error() -> None:
    with pytest.raises(InputError, match="deadline_s"):
        ServiceClientSettings(deadline_s=0)
    with pytest.raises(InputError, match="retries"):
        ServiceClientSettings(retries=-1)


def test_check_access_asks_for_the_named_model_and_maps_a_bad_token() -> None:
    paths: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        paths.append(request.url.path)
        if request.headers.get("Authorization") != "Bearer good-token":
            return _error(403, "forbidden", "the bearer token is not accepted", "Authorization")
        return httpx.Response(200, json=INFO)

    facts = _client(handler, token="good-token", model="excavator").check_access()
    assert facts == ModelFacts(name="excavator", drag_step=0.03, depth_map_shape=(24, 32),
                               max_samples=256, max_drag_options=64)
    with pytest.raises(ServiceRejected, match="not accepted") as err:
        _client(handler, token="bad-token-x").check_access()
    assert err.value.status == 403
    assert paths == ["/v1/models/excavator", "/v1/models"]


INFO = {"name": "excavator", "version": "v0007", "drag_step": 0.03, "depth_map_shape": [24, 32],
        "limits": {"max_batch": 256, "max_samples": 256, "max_drag_options": 64,
                   "max_trajectory_points": 1000}}


def test_check_access_without_a_model_reads_the_first_listed_model() -> None:
    other = {**INFO, "name": "loader", "drag_step": 0.05}

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, json={"models": [INFO, other]})

    assert _client(handler).check_access().name == "excavator"


@pytest.mark.parametrize("broken", [{"drag_step": 0}, {"depth_map_shape": [24]},
                                    {"limits": {"max_samples": "many"}}])
def test_check_access_refuses_model_facts_outside_the_contract(broken: dict) -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, json={**INFO, **broken})

    with pytest.raises(ServiceContractError):
        _client(handler, model="excavator").check_access()


def test_a_refused_connection_is_reported_as_such_not_as_the_deadline() -> None:
    settings = ServiceClientSettings(deadline_s=30.0, retries=2, backoff_s=0.01)
    with ServiceClient(f"http://127.0.0.1:{_closed_port()}", settings=settings) as client:
        with pytest.raises(ServiceUnavailable) as err:
            client.decide_transition(soil_state=[0.0], target_fill=0.5, remaining_stroke=0.1)
    message = err.value.message
    assert "failed POST /v1/decide-transition 3 times in " in message
    assert "(deadline 30 s): unreachable (ConnectError" in message
    assert "no answer" not in message


@pytest.fixture()
def slow_ready_server() -> Iterator[str]:
    """An HTTP server whose /readyz answers 200 only after the client has waited a while."""
    import http.server

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:
            time.sleep(0.2)
            raw = b'{"status": "ready", "models": []}'
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(raw)))
            self.end_headers()
            self.wfile.write(raw)

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_the_readiness_probe_waits_by_its_own_budget_not_the_calls_deadline(
        slow_ready_server: str) -> None:
    # --deadline 0.001 makes every control call's read timeout 1 ms; the probe waits its 5 s
    settings = ServiceClientSettings(deadline_s=0.001, read_timeout_s=0.001)
    with ServiceClient(slow_ready_server, settings=settings) as client:
        client.probe()
        assert client.is_ready()


def test_a_service_url_with_credentials_is_refused() -> None:
    with pytest.raises(InputError, match=r"must not carry credentials \(user:password@ before "
                                         r"svc\.test:8000\): give the bearer token with --token"):
        ServiceClient("http://edge:s3cret@svc.test:8000", token="the-real-token")
