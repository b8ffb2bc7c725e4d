"""Probes of the hardened HTTP edge under real uvicorn (``bucketfill serve`` on loopback): head
size (431), head and body deadlines (408), the connection cap and admission under saturation
(503 overloaded). Deadlines are small and set here; answers are awaited within the deadline
plus a generous margin, never timed more tightly."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_fixtures import arm_state, served

from bucketfill.models.bundleset import ControllerBundle

pytestmark = pytest.mark.slow

HEAD_LIMIT = 8192
DEADLINE_S = 1.0
MARGIN_S = 20.0
MAX_CONNECTIONS = 16


@pytest.fixture(scope="module")
def edge(bundle_root: Path) -> Iterator[tuple[str, int, int]]:
    """(host, port, server pid) of a service with small edge limits and a one-slot lane."""
    env = {
        "BUCKETFILL_MAX_HEADER_BYTES": str(HEAD_LIMIT),
        "BUCKETFILL_HEADER_TIMEOUT_S": str(DEADLINE_S),
        "BUCKETFILL_BODY_TIMEOUT_S": str(DEADLINE_S),
        "BUCKETFILL_MAX_CONNECTIONS": str(MAX_CONNECTIONS),
        "BUCKETFILL_MODEL_CONCURRENCY": "1",
        "BUCKETFILL_MODEL_QUEUE": "0",
        # the slow decision path keeps the saturating request running while the probes come
        # (the fast path's largest decision takes a few tenths of a second on this bundle)
        "BUCKETFILL_DECISION_HESSIAN": "fd",
        "BUCKETFILL_DECISION_WARM_START": "option",
    }
    with served(bundle_root, env=env) as (url, proc):
        host, port = url.removeprefix("http://").split(":")
        yield host, int(port), proc.pid


def _rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(status.split("VmRSS:")[1].split()[0]) / 1024


def _read_all(sock: socket.socket) -> bytes:
    out = b""
    try:
        while chunk := sock.recv(65536):
            out += chunk
    except OSError:  # reset after the answer, or no answer at all
        pass
    return out


def _exchange(edge: tuple[str, int, int], data: bytes) -> bytes:
    """Send ``data`` on a new connection (the server may cut it off) and read the answer."""
    with socket.create_connection(edge[:2], timeout=DEADLINE_S + MARGIN_S) as sock:
        try:
            sock.sendall(data)
        except OSError:
            pass
        return _read_all(sock)


def _status_and_error(answer: bytes) -> tuple[int, dict[str, Any]]:
    head, _, body = answer.partition(b"\r\n\r\n")
    status = int(head.split(b" ")[1])
    return status, json.loads(body)["error"]


def _get(path: str = "/healthz") -> bytes:
    return f"GET {path} HTTP/1.1\r\nHost: probe\r\nConnection: close\r\n\r\n".encode()


def test_complete_head_over_the_limit_gets_431(edge: tuple[str, int, int]):
    answer = _exchange(edge, _get().replace(b"\r\n\r\n", b"\r\nX-Big: " + b"a" * 2 * HEAD_LIMIT
                                            + b"\r\n\r\n"))
    status, error = _status_and_error(answer)
    assert status == 431
    assert error["code"] == "header_too_large"


def test_huge_heads_are_cut_off_and_rss_does_not_grow(edge: tuple[str, int, int]):
    before = _rss_mb(edge[2])
    for _ in range(8):  # unterminated 20 MB heads: refused (431) or cut off, never buffered
        answer = _exchange(edge, b"GET /healthz HTTP/1.1\r\nX-Big: " + b"a" * 20_000_000)
        assert answer == b"" or _status_and_error(answer)[0] == 431
    after = _rss_mb(edge[2])
    assert after - before < 64  # 8 buffered heads would be 160 MB
    assert httpx.get(f"http://{edge[0]}:{edge[1]}/healthz").status_code == 200


def test_slow_head_gets_408_within_the_deadline(edge: tuple[str, int, int]):
    with socket.create_connection(edge[:2], timeout=DEADLINE_S + MARGIN_S) as sock:
        start = time.monotonic()
        sock.sendall(b"GET /healthz HTTP/1.1\r\n")
        try:
            for _ in range(int(4 * DEADLINE_S / 0.2)):  # a header line every 0.2 s, never done
                time.sleep(0.2)
                sock.sendall(b"X-Slow: 1\r\n")
        except OSError:
            pass
        answer = _read_all(sock)
        elapsed = time.monotonic() - start
    status, error = _status_and_error(answer)
    assert (status, error["code"]) == (408, "request_timeout")
    assert elapsed < DEADLINE_S + MARGIN_S


def test_silent_connection_gets_408_and_is_closed(edge: tuple[str, int, int]):
    with socket.create_connection(edge[:2], timeout=DEADLINE_S + MARGIN_S) as sock:
        answer = _read_all(sock)
    assert _status_and_error(answer)[0] == 408


def test_slow_body_gets_408_within_the_deadline(edge: tuple[str, int, int]):
    with socket.create_connection(edge[:2], timeout=DEADLINE_S + MARGIN_S) as sock:
        start = time.monotonic()
        sock.sendall(b"POST /v1/predict HTTP/1.1\r\nHost: probe\r\nContent-Type: application/json"
                     b"\r\nContent-Length: 1000\r\n\r\n{")
        try:
            for _ in range(int(4 * DEADLINE_S / 0.2)):  # a byte every 0.2 s
                time.sleep(0.2)
                sock.sendall(b" ")
        except OSError:
            pass
        answer = _read_all(sock)
        elapsed = time.monotonic() - start
    status, error = _status_and_error(answer)
    assert (status, error["code"]) == (408, "request_timeout")
    assert b"connection: close" in answer.lower()
    assert elapsed < DEADLINE_S + MARGIN_S


def test_connection_over_the_cap_gets_503_overloaded(edge: tuple[str, int, int]):
    held = [socket.create_connection(edge[:2]) for _ in range(MAX_CONNECTIONS)]
    try:
        answer = _exchange(edge, _get())
    finally:
        for sock in held:
            sock.close()
    status, error = _status_and_error(answer)
    assert (status, error["code"]) == (503, "overloaded")
    assert b"retry-after: 1" in answer.lower()
    give_up = time.monotonic() + MARGIN_S  # the held connections close; service again
    while time.monotonic() < give_up:
        if _exchange(edge, _get()).startswith(b"HTTP/1.1 200"):
            break
        time.sleep(0.1)
    else:
        pytest.fail("no 200 after the held connections closed")


def test_saturated_model_refuses_at_once_and_light_requests_are_answered(
    edge: tuple[str, int, int], bundle: ControllerBundle
):
    url = f"http://{edge[0]}:{edge[1]}"
    X = bundle.fill_model.train_X
    soil = [float(v) for v in X[len(X) // 2, : bundle.n_soil]]
    heavy = {"soil_state": soil, **arm_state(bundle), "target_fill": 0.65,
             "remaining_stroke": 64.5 * bundle.drag_step, "samples": 256}
    seen: dict[str, Any] = {}
    for _ in range(3):  # the heavy request must still be running when the others arrive
        done = threading.Event()

        def run_heavy(done: threading.Event = done) -> None:
            httpx.post(f"{url}/v1/decide-transition", json=heavy, timeout=120)
            done.set()

        worker = threading.Thread(target=run_heavy)
        worker.start()
        time.sleep(0.3)
        refused = httpx.post(f"{url}/v1/decide-transition", json=heavy, timeout=MARGIN_S)
        light = httpx.get(f"{url}/v1/models", timeout=MARGIN_S)
        still_running = not done.is_set()
        worker.join()
        if still_running and refused.status_code == 503:
            seen = {"refused": refused, "light": light}
            break
    assert seen, "the heavy request never overlapped the probes"
    assert seen["refused"].json()["error"]["code"] == "overloaded"
    assert seen["refused"].headers["Retry-After"] == "1"
    assert seen["light"].status_code == 200
