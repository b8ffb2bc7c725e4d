"""``bucketfill-edge run --wait-ready SECONDS`` and ``ServiceClient.wait_ready``: a client that
starts before the service (a container start without ordering) waits for ``/readyz`` with
back-off up to its deadline, then fails with one line (exit 2, nothing moved).

The servers are real HTTP servers on loopback (stdlib, in a thread): one whose port opens only
after a while and then answers 503 before 200 (the service loading its bundles), one that
never becomes ready, one that answers 404 (a wrong URL: waiting does not help).
"""

from __future__ import annotations

import http.server
import json
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from bucketfill.client import service_client as sc
from bucketfill.client.cli import main
from bucketfill.client.service_client import (
    ServiceClient,
    ServiceClientSettings,
    ServiceRejected,
    ServiceUnavailable,
)
from bucketfill.sim import devices as sim_backend

MODEL = {"name": "excavator", "version": "v0001", "drag_step": 0.03, "depth_map_shape": [24, 32],
         "limits": {"max_batch": 256, "max_samples": 256, "max_drag_options": 64,
                    "max_trajectory_points": 1000}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LateService:
    """An HTTP server on ``port`` that opens its port ``open_after_s`` after :meth:`start`,
    then answers ``/readyz`` 503 for its first ``not_ready`` asks and 200 after (never, with
    ``not_ready=None``); ``readyz_status`` replaces both by one fixed status. It lists
    :data:`MODEL` and answers 500 to control requests. ``paths``: the paths asked, in order."""

    open_after_s: float = 0.0
    not_ready: int | None = 0
    readyz_status: int | None = None
    port: int = field(default_factory=_free_port)
    paths: list[str] = field(default_factory=list)
    opened_at: float | None = None

    def __post_init__(self) -> None:
        self._server: http.server.ThreadingHTTPServer | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> LateService:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        if self._stop.wait(self.open_after_s):
            return
        owner = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def _send(self, status: int, body: object) -> None:
                raw = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(raw)))
                self.end_headers()
                self.wfile.write(raw)

            def do_GET(self) -> None:
                owner.paths.append(self.path)
                if self.path == "/readyz":
                    asked = owner.paths.count("/readyz")
                    status = owner.readyz_status
                    if status is None:
                        ready = owner.not_ready is not None and asked > owner.not_ready
                        status = 200 if ready else 503
                    if status == 200:
                        self._send(200, {"status": "ready", "models": []})
                    else:
                        self._send(status, {"error": {"code": "not_ready", "field": None,
                                                      "message": "loading the bundles"}})
                elif self.path == "/v1/models":
                    self._send(200, {"models": [MODEL]})
                else:
                    self._send(404, {"error": {"code": "not_found", "message": "no",
                                               "field": None}})

            def do_POST(self) -> None:
                owner.paths.append(self.path)
                self._send(500, {"error": {"code": "internal_error", "message": "unexpected",
                                           "field": None}})

        server = http.server.ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self.opened_at = time.monotonic()
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        self._stop.wait()
        server.shutdown()
        server.server_close()


@pytest.fixture()
def late() -> Iterator[list[LateService]]:
    """Servers started by the test; closed after it."""
    made: list[LateService] = []
    yield made
    for s in made:
        s.close()


def _client(url: str, **settings: float) -> ServiceClient:
    return ServiceClient(url, settings=ServiceClientSettings(
        connect_timeout_s=1.0, backoff_s=settings.pop("backoff_s", 0.05),
        probe_timeout_s=settings.pop("probe_timeout_s", 2.0), **settings))


@pytest.fixture()
def connects(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Records every connect of a sim robot (the arm can only move once connected)."""
    calls: list[str] = []
    original = sim_backend.SimRobot.connect

    def connect(self: sim_backend.SimRobot) -> None:
        calls.append("connect")
        original(self)

    monkeypatch.setattr(sim_backend.SimRobot, "connect", connect)
    return calls


def _run(url: str, tmp_path: Path, extra: list[str],
         capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    rc = main(["run", "--service", url, "--target", "0.65", "--log",
               str(tmp_path / "log.sqlite"), "--trials", "1", "--no-progress", *extra])
    return rc, [line for line in capsys.readouterr().err.splitlines() if line.strip()]


# --------------------------------------------------------------------------- the client
def test_wait_ready_waits_for_a_port_that_opens_late_then_for_503_to_turn_200(
        late: list[LateService]) -> None:
    svc = LateService(open_after_s=0.8, not_ready=2).start()
    late.append(svc)
    t0 = time.monotonic()
    waited = _client(svc.url).wait_ready(20.0)
    assert svc.opened_at is not None and svc.opened_at > t0  # refused before it opened
    assert time.monotonic() >= svc.opened_at
    assert waited >= 0.8 - 0.05
    assert svc.paths == ["/readyz"] * 3  # 503, 503, then 200


def test_wait_ready_of_a_service_that_never_becomes_ready_names_the_503(
        late: list[LateService]) -> None:
    svc = LateService(not_ready=None).start()
    late.append(svc)
    with pytest.raises(ServiceUnavailable) as err:
        _client(svc.url).wait_ready(1.0)
    assert err.value.message == (f"service {svc.url} is not ready after 1 s: GET /readyz "
                                 "answers 503 (not ready)")
    assert len(svc.paths) >= 2 and set(svc.paths) == {"/readyz"}


def test_wait_ready_of_a_port_that_never_opens_says_unreachable() -> None:
    url = f"http://127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    with pytest.raises(ServiceUnavailable) as err:
        _client(url).wait_ready(0.8)
    assert time.monotonic() - t0 >= 0.8 - 0.05  # kept asking until the deadline
    assert err.value.message.startswith(f"service {url} is not ready after 0.8 s: "
                                        "unreachable (ConnectError")


def test_wait_ready_does_not_wait_on_an_answer_that_waiting_cannot_change(
        late: list[LateService]) -> None:
    svc = LateService(readyz_status=404).start()
    late.append(svc)
    with pytest.raises(ServiceRejected) as err:
        _client(svc.url).wait_ready(30.0)
    assert err.value.status == 404
    assert svc.paths == ["/readyz"]


def test_wait_ready_backs_off_doubling_up_to_the_cap(late: list[LateService],
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    svc = LateService(not_ready=5).start()
    late.append(svc)
    pauses: list[float] = []
    real_sleep = time.sleep

    def sleep(s: float) -> None:
        pauses.append(s)
        real_sleep(0.001)

    monkeypatch.setattr(sc.time, "sleep", sleep)
    _client(svc.url, backoff_s=0.25).wait_ready(60.0, max_pause_s=1.0)
    assert pauses == [0.25, 0.5, 1.0, 1.0, 1.0]
    assert svc.paths == ["/readyz"] * 6


def test_wait_ready_tells_once_that_it_waits(late: list[LateService]) -> None:
    svc = LateService(not_ready=3).start()
    late.append(svc)
    told: list[str] = []
    _client(svc.url).wait_ready(20.0, on_wait=told.append)
    assert told == [f"service {svc.url} is not ready yet (GET /readyz answers 503 (not ready)); "
                    "waiting up to 20 s"]


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_wait_ready_refuses_a_deadline_that_is_not_positive(bad: float) -> None:
    with pytest.raises(sc.InputError, match="timeout_s must be a finite number"):
        _client("http://127.0.0.1:9").wait_ready(bad)


# --------------------------------------------------------------------------- the command
def test_run_waits_for_a_service_that_starts_after_it_then_runs_the_trial(
        tmp_path: Path, connects: list[str], late: list[LateService],
        capsys: pytest.CaptureFixture[str]) -> None:
    svc = LateService(open_after_s=1.0, not_ready=2).start()
    late.append(svc)
    rc, err = _run(svc.url, tmp_path, ["--wait-ready", "30"], capsys)
    # the start-up passed: the arm connected and the service was asked for the decision; its
    # 500 then ends the trial (fallback stop, exit 1), which is not what this test is about
    assert rc == 1 and connects == ["connect"], err
    assert svc.paths[:5] == ["/readyz", "/readyz", "/readyz", "/v1/models",
                             "/v1/decide-transition"]


def test_run_against_a_service_that_never_becomes_ready_fails_in_one_line(
        tmp_path: Path, connects: list[str], late: list[LateService],
        capsys: pytest.CaptureFixture[str]) -> None:
    svc = LateService(not_ready=None).start()
    late.append(svc)
    rc, err = _run(svc.url, tmp_path, ["--wait-ready", "1.5"], capsys)
    assert rc == 2
    assert err == [f"error: service {svc.url} is not ready after 1.5 s: GET /readyz answers "
                   "503 (not ready)"]
    assert connects == [] and not (tmp_path / "log.sqlite").exists()
    assert set(svc.paths) == {"/readyz"}


def test_run_against_a_port_that_never_opens_fails_unreachable_with_the_old_exit_status(
        tmp_path: Path, connects: list[str], capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    url = f"http://127.0.0.1:{_free_port()}"
    monkeypatch.setenv("BUCKETFILL_WAIT_READY", "0.5")  # the environment sets the wait
    rc, err = _run(url, tmp_path, [], capsys)
    assert rc == 2 and len(err) == 1
    assert err[0].startswith(f"error: service {url} is not ready after 0.5 s: unreachable (")
    assert connects == [] and not (tmp_path / "log.sqlite").exists()


def test_run_with_wait_ready_zero_asks_once(tmp_path: Path, connects: list[str],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    url = f"http://127.0.0.1:{_free_port()}"
    rc, err = _run(url, tmp_path, ["--wait-ready", "0"], capsys)
    assert rc == 2 and len(err) == 1
    assert err[0].startswith(f"error: service {url} is unreachable: ")
    assert connects == []


@pytest.mark.parametrize("bad", ["-1", "nan", "inf"])
def test_run_refuses_a_wait_that_is_not_a_number_of_seconds(
        bad: str, tmp_path: Path, connects: list[str],
        capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run("http://127.0.0.1:9", tmp_path, ["--wait-ready", bad], capsys)
    assert rc == 2
    assert err == [f"error (wait_ready): --wait-ready must be a number of seconds >= 0, got {bad}"]
    assert connects == [] and not (tmp_path / "log.sqlite").exists()

