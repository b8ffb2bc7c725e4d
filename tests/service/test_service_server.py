"""The service under real uvicorn (``bucketfill serve`` in a subprocess on loopback)."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from service_fixtures import NAME, VERSION, add_version, served

from bucketfill.cli import main as cli_main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(bundle_root: Path) -> Iterator[str]:
    with served(bundle_root, env={"BUCKETFILL_MAX_BODY_BYTES": "4096"}) as (url, _proc):
        yield url


def test_serve_answers_ready_with_model_over_http(server: str):
    response = httpx.get(f"{server}/readyz", headers={"X-Request-ID": "probe-1"})
    assert response.status_code == 200
    assert response.json()["models"] == [{"name": NAME, "version": VERSION}]
    assert response.headers["X-Request-ID"] == "probe-1"


def test_chunked_body_over_limit_gets_413_over_http(server: str):
    def chunks() -> Iterator[bytes]:
        for _ in range(20):
            yield b" " * 512

    response = httpx.post(
        f"{server}/v1/predict", content=chunks(), headers={"content-type": "application/json"}
    )
    assert response.status_code == 413
    assert response.json()["error"]["code"] == "payload_too_large"


def test_server_keeps_serving_after_refusals(server: str):
    json_header = {"content-type": "application/json"}
    httpx.post(f"{server}/v1/predict", content=b"{bad", headers=json_header)
    httpx.post(f"{server}/v1/predict", content=b" " * 10_000)
    assert httpx.get(f"{server}/healthz").status_code == 200


def test_sighup_reloads_newest_version(model_dir: Path):
    with served(model_dir) as (url, proc):
        add_version(model_dir, NAME, VERSION, VERSION + "-hup")
        proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 60
        version = None
        while time.monotonic() < deadline:
            version = httpx.get(f"{url}/v1/models/{NAME}").json()["version"]
            if version == VERSION + "-hup":
                break
            time.sleep(0.2)
        assert version == VERSION + "-hup"


def test_serve_without_model_dir_fails_with_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    code = cli_main(["serve", "--model-dir", str(tmp_path / "absent")])
    assert code == 2
    assert "model directory" in capsys.readouterr().err


def test_serve_bad_port_fails_with_clear_error(
    bundle_root: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.setenv("BUCKETFILL_WORKERS", "0")
    code = cli_main(["serve", "--model-dir", str(bundle_root)])
    assert code == 2
    assert "BUCKETFILL_WORKERS" in capsys.readouterr().err


