"""The deployment for real: both images built by scripts/build_images.sh (buildah, from the
unchanged Dockerfiles) and the compose file's ``sim`` profile run with podman-compose.

Through the service's published port (a free one): ``/readyz`` 200 with the image's seed bundle,
and a full-stroke ``decide-transition`` (remaining stroke 0.36 m, the rig's whole stroke). The
service container runs as the image's non-root user and its HEALTHCHECK passes. The edge
container starts with the service (podman-compose ignores ``service_healthy``), waits for it
(``--wait-ready``), runs its trials and exits 0; its log volume, exported with
``bucketfill-edge export`` in the edge image, holds those trials with the service's model.
``down`` leaves no container, pod, volume or network of the project.

What the test made is removed at its end: the stack, its volumes, both images. The bootstrapped
base image (and its cached root file system) stays for the next run: the build script rebuilds
it only when its recipe changes.

Skipped only where the container tools are missing (scripts/setup.sh installs them on Debian,
as root). The seed bundle is trained at small sizes (build arguments): the build is the normal
one otherwise.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from deploy_helpers import COMPOSE_FILE, REPO, write_env

from bucketfill.core.trials import TrialDataset
from bucketfill.service.schemas import DecideTransitionResponse, ModelsResponse

SMALL_BUNDLE = {"BUNDLE_TRIALS": "10", "BUNDLE_FILL_POINTS": "20", "BUNDLE_SOIL_POINTS": "30",
                "BUNDLE_SEED": "3"}
EDGE_TRIALS = 2
FULL_STROKE = 0.36
"""The lab rig's stroke (core/rigs/ur10e-lab.json), which the simulated world shares (m)."""
SERVICE_USER = "10001"
BASE_IMAGE = "localhost/python:3.11-slim-bookworm"
# hang guards, not speed goals
BUILD_GUARD_S = 1500
READY_GUARD_S = 240.0
EDGE_GUARD_S = 600

TOOLS = ("buildah", "podman", "mmdebstrap")


def _venv_bin() -> str:
    return str(Path(sys.executable).parent)


def _podman_compose() -> str | None:
    return shutil.which("podman-compose", path=_venv_bin() + os.pathsep + os.environ["PATH"])


def _missing_tools() -> list[str]:
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if _podman_compose() is None:
        missing.append("podman-compose")
    return missing


pytestmark = [
    pytest.mark.slow,
    pytest.mark.timeout(BUILD_GUARD_S + EDGE_GUARD_S),
    pytest.mark.skipif(bool(_missing_tools()),
                       reason=f"container tools missing: {', '.join(_missing_tools())} "
                              "(scripts/setup.sh installs them on Debian as root)"),
]


def _env() -> dict[str, str]:
    """This environment without any variable the compose file or the build script reads (so
    both see only what the test gives), the venv's bin first on PATH."""
    reads = ("BUCKETFILL_", "BUNDLE_", "EDGE_", "URSIM_", "PYTHON_IMAGE", "TORCH_")
    env = {k: v for k, v in os.environ.items() if not k.startswith(reads)}
    env["PATH"] = _venv_bin() + os.pathsep + env.get("PATH", "")
    return env


def _run(cmd: list[str], *, timeout: float = 120, check: bool = True
         ) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=timeout,
                          check=False, cwd=REPO)
    if check and proc.returncode != 0:
        pytest.fail(f"{' '.join(cmd[:4])} ... exited {proc.returncode}:\n"
                    f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}", pytrace=False)
    return proc


def _podman(*args: str, check: bool = True, timeout: float = 120
            ) -> subprocess.CompletedProcess[str]:
    return _run(["podman", *args], check=check, timeout=timeout)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Stack:
    project: str
    env_file: Path
    service_image: str
    edge_image: str
    token: str
    url: str
    build_log: str
    build_s: float
    up_s: float
    ready_at: float = 0.0
    """Wall-clock time (s since the epoch) when the test first saw /readyz 200."""

    def compose(self, *args: str, timeout: float = 300, check: bool = True
                ) -> subprocess.CompletedProcess[str]:
        exe = _podman_compose()
        assert exe is not None
        return _run([exe, "--project-name", self.project, "--env-file", str(self.env_file),
                     "--file", str(COMPOSE_FILE), "--profile", "sim", *args],
                    timeout=timeout, check=check)

    def container(self, service: str) -> dict[str, Any]:
        """``podman inspect`` of the project's container of ``service``."""
        proc = _podman("ps", "--all", "--format", "json", "--filter",
                       f"label=io.podman.compose.project={self.project}", "--filter",
                       f"label=com.docker.compose.service={service}")
        found = json.loads(proc.stdout or "[]")
        assert len(found) == 1, f"{len(found)} containers of {service}: {proc.stdout}"
        (data,) = json.loads(_podman("inspect", found[0]["Id"]).stdout)
        return dict(data)

    def leftovers(self) -> dict[str, list[str]]:
        """The project's containers, pods, volumes and networks that still exist."""
        label = f"label=io.podman.compose.project={self.project}"
        out = {
            "containers": _podman("ps", "--all", "--format", "{{.Names}}", "--filter",
                                  label).stdout.split(),
            "pods": [p for p in _podman("pod", "ps", "--format", "{{.Name}}").stdout.split()
                     if self.project in p],
            "volumes": [v for v in _podman("volume", "ls", "--format", "{{.Name}}").stdout.split()
                        if v.startswith(f"{self.project}_")],
            "networks": [n for n in _podman("network", "ls", "--format", "{{.Name}}"
                                            ).stdout.split() if n.startswith(f"{self.project}_")],
        }
        return out


def _remove(stack: Stack) -> None:
    """Everything the test made: the stack with its volumes, then both images."""
    stack.compose("down", "--volumes", check=False)
    for image in (stack.service_image, stack.edge_image):
        _podman("rmi", "--force", image, check=False)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tag = "test-" + secrets.token_hex(4)
    service_image = f"localhost/bucketfill-service:{tag}"
    edge_image = f"localhost/bucketfill-edge:{tag}"
    build = [str(REPO / "scripts" / "build_images.sh"), "--engine", "buildah", "--base",
             "bootstrap", "--parallel", "--service-tag", service_image, "--edge-tag", edge_image]
    for name, value in SMALL_BUNDLE.items():
        build += ["--build-arg", f"{name}={value}"]
    token = "tok-" + secrets.token_urlsafe(16)
    port = _free_port()
    env_file = write_env(tmp_path_factory.mktemp("stack") / "stack.env", {
        "BUCKETFILL_SERVICE_IMAGE": service_image, "BUCKETFILL_EDGE_IMAGE": edge_image,
        "BUCKETFILL_PUBLISH_PORT": str(port), "BUCKETFILL_AUTH_TOKENS": token,
        "BUCKETFILL_TOKEN": token, "EDGE_TRIALS": str(EDGE_TRIALS)})
    made = Stack(project=f"bftest{tag[5:]}", env_file=env_file, service_image=service_image,
                 edge_image=edge_image, token=token, url=f"http://127.0.0.1:{port}",
                 build_log="", build_s=0.0, up_s=0.0)
    try:
        t0 = time.monotonic()
        proc = _run(build, timeout=BUILD_GUARD_S)
        made.build_s = time.monotonic() - t0
        made.build_log = proc.stderr
        t0 = time.monotonic()
        made.compose("up", "--detach", "--no-build")
        deadline = time.monotonic() + READY_GUARD_S
        while True:
            try:
                if httpx.get(f"{made.url}/readyz", timeout=5).status_code == 200:
                    made.ready_at = time.time()
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                logs = _podman("logs", made.container("service")["Id"], check=False)
                pytest.fail(f"the service is not ready after {READY_GUARD_S:g} s:\n"
                            f"{logs.stdout[-2000:]}{logs.stderr[-2000:]}", pytrace=False)
            time.sleep(1.0)
        made.up_s = time.monotonic() - t0
        yield made
    finally:
        _remove(made)


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _epoch(stamp: str) -> float:
    """podman's RFC 3339 time (nanoseconds, Z) as seconds since the epoch."""
    whole, _, rest = stamp.rstrip("Z").partition(".")
    fraction = "".join(c for c in rest if c.isdigit())
    when = datetime.fromisoformat(whole).replace(tzinfo=UTC)
    return when.timestamp() + (float("0." + fraction) if fraction else 0.0)


def _edge_finished(stack: Stack) -> dict[str, Any]:
    """The edge container once it has exited (its trials done)."""
    edge = stack.container("edge")
    _podman("wait", edge["Id"], timeout=EDGE_GUARD_S)
    return stack.container("edge")


# --------------------------------------------------------------------------- the build
def test_the_build_script_built_both_images_on_the_cached_base(stack: Stack) -> None:
    assert "[build_images] engine: buildah" in stack.build_log
    assert "[build_images] base: " in stack.build_log
    for image in (stack.service_image, stack.edge_image):
        (info,) = json.loads(_podman("image", "inspect", image).stdout)
        assert info["Size"] > 100e6
    (base,) = json.loads(_podman("image", "inspect", BASE_IMAGE).stdout)
    assert base["Labels"]["org.bucketfill.base-recipe"]
    print(f"build {stack.build_s:.0f} s, up to ready {stack.up_s:.0f} s")


# --------------------------------------------------------------------------- the service
def test_the_service_answers_readyz_through_the_published_port(stack: Stack) -> None:
    r = httpx.get(f"{stack.url}/readyz", timeout=10)
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ready"
    assert [m["name"] for m in body["models"]] == ["bucketfill"]


def test_the_service_decides_a_full_stroke_transition_through_the_published_port(
        stack: Stack) -> None:
    models = ModelsResponse.model_validate(
        httpx.get(f"{stack.url}/v1/models", headers=_auth(stack.token), timeout=10).json())
    info = models.models[0]
    request: dict[str, Any] = {"soil_state": [0.0] * len(info.soil_names), "target_fill": 0.65,
                               "remaining_stroke": FULL_STROKE, "samples": 16}
    if info.fill_inputs == "proprio":
        request.update(penetration_depth=0.03, dragged_length=0.0)
    r = httpx.post(f"{stack.url}/v1/decide-transition", json=request,
                   headers=_auth(stack.token), timeout=120)
    assert r.status_code == 200, r.text
    answer = DecideTransitionResponse.model_validate(r.json())
    assert answer.model.name == info.name
    assert answer.decision in ("scoop", "drag")
    assert answer.drag_step == pytest.approx(0.03)
    lengths = [o.length for o in answer.drag_options]
    # one option per whole drag step in the stroke: 0.03, 0.06, ..., 0.36 m
    assert lengths == pytest.approx([0.03 * k for k in range(1, 13)])
    assert all(o.cost is None or np.isfinite(o.cost) for o in answer.drag_options)
    for value, (lo, hi) in zip(answer.scoop.action, info.action_bounds, strict=True):
        assert lo - 1e-9 <= value <= hi + 1e-9
    # without the token the published port refuses the API
    assert httpx.post(f"{stack.url}/v1/decide-transition", json=request,
                      timeout=30).status_code == 401


def test_the_service_container_decides_concurrent_requests_in_its_decision_process(
        stack: Stack) -> None:
    """The compose default MODEL_PROCESSES=1: concurrent decisions are handed to a child
    process inside the container (fork server, shared memory, the non-root user), and the
    answers are the same decision."""
    import concurrent.futures

    models = ModelsResponse.model_validate(
        httpx.get(f"{stack.url}/v1/models", headers=_auth(stack.token), timeout=10).json())
    info = models.models[0]
    request: dict[str, Any] = {"soil_state": [0.0] * len(info.soil_names), "target_fill": 0.65,
                               "remaining_stroke": FULL_STROKE}
    if info.fill_inputs == "proprio":
        request.update(penetration_depth=0.03, dragged_length=0.0)

    def runs() -> dict[str, float]:
        text = httpx.get(f"{stack.url}/metrics", timeout=10).text
        out: dict[str, float] = {}
        for line in text.splitlines():
            if line.startswith("bucketfill_decision_runs_total{"):
                where = line.split('where="', 1)[1].split('"', 1)[0]
                out[where] = out.get(where, 0.0) + float(line.rsplit(" ", 1)[1])
        return out

    def decide(_: int) -> dict[str, Any]:
        r = httpx.post(f"{stack.url}/v1/decide-transition", json=request,
                       headers=_auth(stack.token), timeout=120)
        assert r.status_code == 200, r.text
        return r.json()  # type: ignore[no-any-return]

    deadline = time.monotonic() + 180
    answers: list[dict[str, Any]] = []
    # the child loads the bundle set after the service is ready; until then decisions stay in
    # the worker's thread, so send rounds of four until one of ours was handed over (the edge
    # container's decisions may have reached the child before: count from now)
    before = runs().get("child", 0.0)
    while not answers or runs().get("child", 0.0) <= before:
        assert time.monotonic() < deadline, f"no decision reached the child: {runs()}"
        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            answers += list(pool.map(decide, range(4)))
    # every answer the same costs to round-off (thread or child), so the same decision unless
    # scooping and the best drag tie to round-off
    seen = [(a["decision"], a["scoop_cost"], min((o["cost"] for o in a["drag_options"]
                                                   if o["cost"] is not None), default=None))
            for a in answers]
    first = answers[0]
    for a in answers:
        assert a["scoop_cost"] == pytest.approx(first["scoop_cost"], rel=1e-9), seen
        assert [o["cost"] for o in a["drag_options"]] == pytest.approx(
            [o["cost"] for o in first["drag_options"]], rel=1e-9), seen
    _, scoop, drag = seen[0]
    if drag is None or abs(scoop - drag) > 1e-9 * abs(scoop):
        assert len({a["decision"] for a in answers}) == 1, seen


def test_the_service_container_runs_as_its_non_root_user(stack: Stack) -> None:
    service = stack.container("service")
    assert service["Config"]["User"] == f"{SERVICE_USER}:{SERVICE_USER}"
    # the server process itself (the entry point execs it as PID 1)
    status = _podman("exec", service["Id"], "cat", "/proc/1/status").stdout
    uids = next(line.split()[1:] for line in status.splitlines() if line.startswith("Uid:"))
    assert uids == [SERVICE_USER] * 4
    cmdline = _podman("exec", service["Id"], "cat", "/proc/1/cmdline").stdout.split("\0")
    assert "serve" in cmdline and "/models" in cmdline


def test_the_service_containers_healthcheck_passes(stack: Stack) -> None:
    service = stack.container("service")
    check = service["Config"]["Healthcheck"]
    assert "/readyz" in " ".join(check["Test"])
    # podman runs health checks by systemd timers; without systemd they are run on demand
    proc = _podman("healthcheck", "run", service["Id"], check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert stack.container("service")["State"]["Health"]["Status"] == "healthy"


# --------------------------------------------------------------------------- the edge
def test_the_edge_container_waited_for_the_service_and_finished_its_trials(
        stack: Stack) -> None:
    edge = _edge_finished(stack)
    logs = _podman("logs", edge["Id"])
    assert edge["State"]["ExitCode"] == 0, logs.stdout[-2000:] + logs.stderr[-2000:]
    # podman-compose ignores `service_healthy`: the edge started before the service was
    # ready (it would have exited 2, "unreachable", without --wait-ready) and waited for it
    assert _epoch(edge["State"]["StartedAt"]) < stack.ready_at
    command = edge["Config"]["Cmd"]
    assert command[command.index("--wait-ready") + 1] == "120"
    assert command[command.index("--service") + 1] == "http://service:8000"
    assert "trial" in logs.stdout  # the summary table


def test_the_edge_log_volume_exports_the_trials_decided_by_the_service(
        stack: Stack, tmp_path: Path) -> None:
    edge = _edge_finished(stack)
    (volume,) = [m["Name"] for m in edge["Mounts"] if m["Destination"] == "/data"]
    ready = httpx.get(f"{stack.url}/readyz", timeout=10).json()
    version = ready["models"][0]["version"]
    out = tmp_path / "export"
    out.mkdir()
    out.chmod(0o777)  # written by the edge image's user
    proc = _podman("run", "--rm", "--volume", f"{volume}:/data", "--volume",
                   f"{out}:/export", stack.edge_image, "export", "--log",
                   "/data/sim-trials.sqlite", "--out", "/export/trials", timeout=300)
    assert proc.stdout.startswith(f"{EDGE_TRIALS} trials written to /export/trials, ")
    data = TrialDataset(out / "trials")
    assert len(data) == EDGE_TRIALS
    # a trial row carries the model version known when it starts: none before the first
    # decision, then the version of the service's seeded bundle
    assert [r.meta["model_version"] for r in data] == [None, version]
    box = data.scoop_box
    for record in data:
        assert record.meta["status"] == "ok"
        assert record.meta["target"] == pytest.approx(0.65)
        assert record.drag_depth == pytest.approx(0.03)
        assert record.maps.shape == (len(record.drag_lengths) + 1, 24, 32)
        assert np.all(record.drag_lengths == pytest.approx(0.03))
        assert 0.0 <= record.fill_factor <= 1.5
        assert np.all(record.u >= box[:, 0] - 1e-9) and np.all(record.u <= box[:, 1] + 1e-9)


# --------------------------------------------------------------------------- down
def test_down_leaves_nothing_running_and_the_test_images_go_the_base_stays(
        stack: Stack) -> None:
    _edge_finished(stack)
    assert stack.leftovers()["containers"]  # up to here the stack exists
    stack.compose("down", "--volumes")
    assert stack.leftovers() == {"containers": [], "pods": [], "volumes": [], "networks": []}
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{stack.url}/readyz", timeout=5)
    _remove(stack)
    for image in (stack.service_image, stack.edge_image):
        assert _podman("image", "exists", image, check=False).returncode == 1
    assert _podman("image", "exists", BASE_IMAGE, check=False).returncode == 0
