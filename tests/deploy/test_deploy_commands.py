"""The containers' exact command lines, read from the compose file and the Dockerfiles, run
outside Docker on this machine (the path and port mapping of deploy_helpers' docstring).

- ``service``: entry point (seeds the empty model folder from the image's bundle set) +
  ``bucketfill serve ...``; /readyz 200, a valid decide-transition answer, the token enforced.
- ``edge`` (profile sim): ``bucketfill-edge run --robot sim ...`` against it; the trials finish
  and are logged.
- ``edge-ursim`` (profile ursim): the entry point powers on and releases the brakes of a fake
  dashboard, then the trial command runs and reaches the robot connection.

The bundle set is built once per session with scripts/build_image_bundle.sh at small sizes.
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from deploy_helpers import (
    EDGE_DOCKERFILE,
    REPO,
    SERVICE_DOCKERFILE,
    FakeDashboard,
    copied_files,
    exec_form,
    image_env,
    resolved_config,
    write_env,
)

from bucketfill.service.schemas import DecideTransitionResponse, ModelsResponse

pytestmark = pytest.mark.slow

SMALL_BUNDLE = {"BUNDLE_TRIALS": "10", "BUNDLE_FILL_POINTS": "20", "BUNDLE_SOIL_POINTS": "30",
                "BUNDLE_SEED": "3"}
EDGE_TRIALS = 2
READY_GUARD_S = 180.0
"""Hang guard of the start-up (not a speed goal): give up waiting for /readyz after this."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env_with_venv(extra: dict[str, str]) -> dict[str, str]:
    """This environment without BUCKETFILL_* variables, the venv's bin first on PATH, + extra."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("BUCKETFILL_")}
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env.update(extra)
    return env


def _flag(args: list[str], flag: str, value: str) -> list[str]:
    """``args`` with the value after ``flag`` replaced (the flag must be there)."""
    i = args.index(flag)
    return [*args[: i + 1], value, *args[i + 2:]]


def _host_path(image_path: str, dockerfile: Path) -> str:
    """A file the Dockerfile COPYs into the image -> that file in the repository."""
    files = copied_files(dockerfile)
    assert image_path in files, f"{image_path} is not copied by {dockerfile.name}"
    assert files[image_path].is_file()
    return str(files[image_path])


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def image_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The image's seed bundle set, built by the documented script (small sizes)."""
    out = tmp_path_factory.mktemp("seed-models")
    proc = subprocess.run([str(REPO / "scripts" / "build_image_bundle.sh"), str(out)],
                          env=_env_with_venv(SMALL_BUNDLE), capture_output=True, text=True,
                          timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    manifests = list(out.glob("*/*/manifest.json"))
    assert len(manifests) == 1, proc.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def stack_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The compose file resolved with an env file that sets a token and the trial count."""
    token = "tok-" + secrets.token_urlsafe(16)
    env_file = write_env(tmp_path_factory.mktemp("env") / "deploy.env", {
        "BUCKETFILL_AUTH_TOKENS": token, "BUCKETFILL_TOKEN": token,
        "EDGE_TRIALS": str(EDGE_TRIALS)})
    return {"token": token, "config": resolved_config(env_file)}


class RunningService:
    def __init__(self, proc: subprocess.Popen[str], port: int, model_dir: Path,
                 token: str, log: Path) -> None:
        self.proc, self.port, self.model_dir, self.token, self.log = (proc, port, model_dir,
                                                                      token, log)
        self.url = f"http://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def service(image_bundle: Path, stack_env: dict[str, Any],
            tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningService]:
    svc = stack_env["config"]["services"]["service"]
    entrypoint = exec_form(SERVICE_DOCKERFILE, "ENTRYPOINT")
    command = list(svc["command"])
    # the exact command line, with the model dir and port mapped onto this machine
    model_dir = tmp_path_factory.mktemp("models-volume")
    port = _free_port()
    entry = [entrypoint[0], _host_path(entrypoint[1], SERVICE_DOCKERFILE), *entrypoint[2:]]
    command = _flag(_flag(command, "--model-dir", str(model_dir)), "--port", str(port))
    img = image_env(SERVICE_DOCKERFILE)
    assert img["BUCKETFILL_SEED_TARGET"] == "/models"
    env = _env_with_venv({str(k): str(v) for k, v in svc["environment"].items()})
    env.update(BUCKETFILL_SEED_MODELS=str(image_bundle), BUCKETFILL_SEED_TARGET=str(model_dir))
    log = tmp_path_factory.mktemp("service-log") / "service.log"
    with log.open("w") as out:
        proc = subprocess.Popen([*entry, *command], env=env, stdout=out,
                                stderr=subprocess.STDOUT, text=True)
    running = RunningService(proc, port, model_dir, stack_env["token"], log)
    try:
        deadline = time.monotonic() + READY_GUARD_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"service exited with {proc.returncode}: {log.read_text()[-3000:]}")
            try:
                if httpx.get(f"{running.url}/readyz", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"service not ready: {log.read_text()[-3000:]}")
            time.sleep(0.25)
        yield running
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


# --------------------------------------------------------------------------- service
def test_service_container_command_seeds_the_empty_model_volume(service: RunningService,
                                                                image_bundle: Path) -> None:
    seeded = sorted(p.relative_to(service.model_dir) for p in
                    service.model_dir.glob("*/*/manifest.json"))
    original = sorted(p.relative_to(image_bundle) for p in image_bundle.glob("*/*/manifest.json"))
    assert seeded == original and len(seeded) == 1
    assert "seeded" in service.log.read_text()


def test_service_container_command_answers_readyz_with_the_seeded_model(
        service: RunningService, image_bundle: Path) -> None:
    r = httpx.get(f"{service.url}/readyz", timeout=10)
    assert r.status_code == 200
    (manifest,) = image_bundle.glob("*/*/manifest.json")
    body = r.json()
    assert body["status"] == "ready"
    assert body["models"] == [{"name": manifest.parent.parent.name,
                               "version": manifest.parent.name}]


def test_service_container_command_gives_a_valid_decide_transition(
        service: RunningService) -> None:
    models = ModelsResponse.model_validate(
        httpx.get(f"{service.url}/v1/models", headers=_auth(service.token), timeout=10).json())
    info = models.models[0]
    request = {"soil_state": [0.0] * len(info.soil_names), "target_fill": 0.65,
               "remaining_stroke": 0.2, "samples": 16}
    if info.fill_inputs == "proprio":  # the image's bundle reads the arm's state
        request.update(penetration_depth=0.03, dragged_length=0.0)
    r = httpx.post(f"{service.url}/v1/decide-transition", json=request,
                   headers=_auth(service.token), timeout=120)
    assert r.status_code == 200, r.text
    answer = DecideTransitionResponse.model_validate(r.json())
    assert answer.model.name == info.name
    assert answer.decision in ("scoop", "drag")
    assert (answer.drag is not None) == (answer.decision == "drag")
    assert answer.drag_step == pytest.approx(info.drag_step)
    for value, (lo, hi) in zip(answer.scoop.action, info.action_bounds, strict=True):
        assert lo - 1e-9 <= value <= hi + 1e-9
    assert answer.scoop_cost >= 0.0
    assert all(o.length > 0 for o in answer.drag_options)


def test_service_container_command_enforces_the_env_file_token(service: RunningService) -> None:
    r = httpx.get(f"{service.url}/v1/models", timeout=10)
    assert r.status_code == 401
    wrong = httpx.get(f"{service.url}/v1/models", headers=_auth("not-the-token-000"), timeout=10)
    assert wrong.status_code == 403


# --------------------------------------------------------------------------- edge (sim)
def test_edge_container_command_runs_simulated_trials_against_the_service(
        service: RunningService, stack_env: dict[str, Any], tmp_path: Path) -> None:
    edge = stack_env["config"]["services"]["edge"]
    log_path = tmp_path / "sim-trials.sqlite"
    command = [*exec_form(EDGE_DOCKERFILE, "ENTRYPOINT"), *edge["command"]]
    command = _flag(_flag(command, "--service", service.url), "--log", str(log_path))
    env = _env_with_venv({str(k): str(v) for k, v in edge["environment"].items()})
    assert env["BUCKETFILL_TOKEN"] == service.token
    proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with sqlite3.connect(log_path) as db:
        rows = db.execute("SELECT id, status, target, fill_factor FROM trials").fetchall()
        decides = db.execute("SELECT trial_id, decision FROM steps WHERE kind = 'decide'"
                             ).fetchall()
    assert len(rows) == EDGE_TRIALS
    for _, status, target, fill in rows:
        assert status == "ok"
        assert target == pytest.approx(0.65)
        assert fill is not None and 0.0 <= fill <= 1.5
    # every trial was decided by the service's seeded model
    (manifest,) = service.model_dir.glob("*/*/manifest.json")
    assert {tid for tid, _ in decides} == {r[0] for r in rows}
    for _, decision in decides:
        d = json.loads(decision)
        assert d["endpoint"] == "decide-transition"
        assert d["model_version"] == manifest.parent.name


# --------------------------------------------------------------------------- edge (URSim)
def test_edge_ursim_container_command_starts_the_robot_before_the_trial(
        service: RunningService, stack_env: dict[str, Any], tmp_path: Path) -> None:
    edge = stack_env["config"]["services"]["edge-ursim"]
    # the replay recording, made as the edge Dockerfile makes it
    replay = tmp_path / "sim-soil.npz"
    pose_file = tmp_path / "start-pose.txt"
    subprocess.run([sys.executable, _host_path("/opt/bucketfill/record_sim_depth.py",
                                               EDGE_DOCKERFILE), str(replay),
                    "--pose-file", str(pose_file)], check=True, timeout=120,
                   capture_output=True)
    # the controller: a fake dashboard on a loopback address of this test's own (port 29999);
    # nothing listens on its RTDE port, so the trial stops at the robot connection
    host = "127." + ".".join(str(secrets.randbelow(200) + 20) for _ in range(3))
    fake = FakeDashboard(host=host, port=29999, polls_per_step=2).start()
    try:
        entry = exec_form(EDGE_DOCKERFILE, "ENTRYPOINT")
        assert entry == ["bucketfill-edge"]
        entrypoint = list(edge["entrypoint"])
        entrypoint[1] = _host_path(entrypoint[1], EDGE_DOCKERFILE)
        command = list(edge["command"])
        assert command[command.index("--robot-host") + 1] == edge["environment"]["URSIM_HOST"]
        command = _flag(command, "--robot-host", host)
        command = _flag(command, "--replay", str(replay))
        command = _flag(_flag(command, "--service", service.url), "--log",
                        str(tmp_path / "ursim.sqlite"))
        env = _env_with_venv({str(k): str(v) for k, v in edge["environment"].items()})
        env["URSIM_HOST"] = host
        proc = subprocess.run([*entrypoint, *command], env=env, capture_output=True, text=True,
                              timeout=300, check=False)
    finally:
        fake.close()
    actions = [c for c in fake.commands if c not in ("robotmode", "safetystatus")]
    assert actions[:2] == ["power on", "brake release"], proc.stderr[-3000:]
    assert fake.mode == "RUNNING"
    assert proc.stdout.splitlines()[0] == "RUNNING"  # the start-up's answer, then the trial
    # the trial command line was accepted and got as far as the controller's RTDE port
    assert proc.returncode != 0
    assert "30004" in proc.stderr, proc.stderr[-3000:]


def test_edge_ursim_default_start_pose_is_the_recordings_start_pose(
        stack_env: dict[str, Any], tmp_path: Path) -> None:
    edge = stack_env["config"]["services"]["edge-ursim"]
    command = edge["command"]
    pose = [float(v) for v in command[command.index("--start-pose") + 1].split(",")]
    proc = subprocess.run([sys.executable, str(REPO / "docker" / "record_sim_depth.py"),
                           str(tmp_path / "r.npz")], capture_output=True, text=True,
                          check=True, timeout=120)
    recorded = [float(v) for v in proc.stdout.strip().split(",")]
    assert pose == pytest.approx(recorded, abs=1e-4)


def test_image_bundle_script_refuses_too_few_trials(tmp_path: Path) -> None:
    proc = subprocess.run([str(REPO / "scripts" / "build_image_bundle.sh"), str(tmp_path)],
                          env=_env_with_venv({"BUNDLE_TRIALS": "3"}), capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert "BUNDLE_TRIALS must be at least 4" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_image_bundle_script_refuses_a_non_numeric_size(tmp_path: Path) -> None:
    proc = subprocess.run([str(REPO / "scripts" / "build_image_bundle.sh"), str(tmp_path)],
                          env=_env_with_venv({"BUNDLE_FILL_POINTS": "lots"}),
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert "BUNDLE_FILL_POINTS must be a non-negative integer, got 'lots'" in proc.stderr
