"""scripts/build_images.sh: which engine it picks and the exact build commands it runs, with
stand-in ``docker`` / ``buildah`` / ``podman`` programs first on PATH that record their
arguments (the real builds run in test_compose_stack.py); and bad usage refused in one line
before anything is built."""

from __future__ import annotations

import os
import shlex
import subprocess
from pathlib import Path

import pytest
from deploy_helpers import REPO

SCRIPT = REPO / "scripts" / "build_images.sh"
CONTAINER_TOOLS = {"docker", "buildah", "podman", "mmdebstrap"}

RECORDER = """#!/bin/sh
# records its command line; answers what build_images.sh asks of it
printf '%s\\n' "$(basename "$0") $*" >> "$TOOL_LOG"
case "$(basename "$0") $1 $2" in
  "docker info "*) exit "${DOCKER_INFO_RC:-0}" ;;
  "docker image inspect"|"podman image inspect") echo 1230000000 ;;
esac
exit 0
"""


def _tools(tmp_path: Path, names: tuple[str, ...]) -> Path:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name in names:
        exe = bin_dir / name
        exe.write_text(RECORDER, encoding="utf-8")
        exe.chmod(0o755)
    return bin_dir


@pytest.fixture(scope="module", autouse=True)
def _system_path(tmp_path_factory: pytest.TempPathFactory) -> None:
    """A folder of links to this machine's programs less the container tools: the script finds
    only the stand-ins, so no test here can start a real build."""
    system = tmp_path_factory.mktemp("system-bin")
    for folder in (Path("/usr/bin"), Path("/bin")):
        for exe in folder.iterdir():
            if exe.name not in CONTAINER_TOOLS and not (system / exe.name).exists():
                (system / exe.name).symlink_to(exe)
    SYSTEM_PATH[:] = [str(system)]


SYSTEM_PATH: list[str] = []


def _run(args: list[str], tmp_path: Path, tools: tuple[str, ...] = ("docker",),
         **env: str) -> tuple[subprocess.CompletedProcess[str], list[list[str]]]:
    bin_dir = _tools(tmp_path, tools)
    log = tmp_path / "tools.log"
    base = {k: v for k, v in os.environ.items()
            if not k.startswith(("BUCKETFILL_", "BUNDLE_", "PYTHON_IMAGE", "TORCH_"))}
    assert SYSTEM_PATH, "the _system_path fixture has not run"
    base.update(PATH=f"{bin_dir}{os.pathsep}{SYSTEM_PATH[0]}", TOOL_LOG=str(log), **env)
    proc = subprocess.run([str(SCRIPT), *args], capture_output=True, text=True, env=base,
                          timeout=60, check=False, cwd=tmp_path)
    calls = [shlex.split(line) for line in log.read_text().splitlines()] if log.exists() else []
    return proc, calls


def _builds(calls: list[list[str]]) -> list[list[str]]:
    return [c for c in calls if c[:2] in (["docker", "build"], ["buildah", "bud"])]


def test_with_a_docker_engine_it_runs_docker_build_with_the_dockerfiles_and_arguments(
        tmp_path: Path) -> None:
    proc, calls = _run(["--base", "pull", "--build-arg", "BUNDLE_TRIALS=12",
                        "--service-tag", "svc:t", "--edge-tag", "edge:t"], tmp_path,
                       BUNDLE_SEED="5")
    assert proc.returncode == 0, proc.stderr
    assert ["docker", "pull", "--quiet", "python:3.11-slim-bookworm"] in calls
    service, edge = _builds(calls)
    assert service[:7] == ["docker", "build", "-f", "docker/service.Dockerfile", "-t", "svc:t",
                           "--target"]
    assert service[-1] == "."
    args = {service[i + 1] for i, a in enumerate(service) if a == "--build-arg"}
    assert args == {"BUNDLE_TRIALS=12", "BUNDLE_SEED=5"}  # the option and the environment
    assert edge == ["docker", "build", "-f", "docker/edge.Dockerfile", "-t", "edge:t", "."]
    assert "[build_images] service svc:t: built in " in proc.stderr
    assert "1.23 GB" in proc.stderr


def test_without_a_docker_engine_it_builds_with_buildah_in_the_docker_format(
        tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    (wheels / "torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl").write_bytes(b"")
    proc, calls = _run(["--only", "service", "--build-arg", "PYTHON_IMAGE=my/base:1"], tmp_path,
                       tools=("docker", "buildah", "podman"), DOCKER_INFO_RC="1",
                       WHEELS_DIR=str(wheels))
    assert proc.returncode == 0, proc.stderr
    assert "[build_images] engine: buildah" in proc.stderr
    (build,) = _builds(calls)
    assert build[:6] == ["buildah", "bud", "--isolation", "chroot", "--layers=false",
                         "--format"] and build[6] == "docker"
    mounts = [build[i + 1] for i, a in enumerate(build) if a == "-v"]
    assert f"{wheels}:/opt/bucketfill-wheels:ro" in mounts
    assert "/etc/ssl/certs/ca-certificates.crt:/etc/ssl/certs/ca-certificates.crt:ro" in mounts
    assert any(m.endswith(":/etc/pip.conf:ro") for m in mounts)
    args = {build[i + 1] for i, a in enumerate(build) if a == "--build-arg"}
    # the local CPU wheel is found: torch from PyPI's index plus that folder, not PyTorch's
    assert args == {"PYTHON_IMAGE=my/base:1", "TORCH_INDEX_URL=https://pypi.org/simple"}
    assert not any(c[:2] == ["buildah", "pull"] for c in calls)  # a given base is used as is


BAD = {
    "unknown engine": (["--engine", "lxc"], "--engine must be auto, docker or buildah"),
    "unknown base": (["--base", "scratch"], "--base must be auto, pull or bootstrap"),
    "unknown image": (["--only", "ursim"], "--only must be service or edge"),
    "unknown argument": (["--build-arg", "WORKERS=4"], "unknown build argument 'WORKERS'"),
    "argument without value": (["--build-arg", "BUNDLE_SEED"], "must be NAME=VALUE"),
    "non-numeric size": (["--build-arg", "BUNDLE_FILL_POINTS=many"],
                         "BUNDLE_FILL_POINTS must be a non-negative integer, got 'many'"),
    "too few trials": (["--build-arg", "BUNDLE_TRIALS=3"], "BUNDLE_TRIALS must be at least 4"),
    "unknown option": (["--push"], "unknown option '--push'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_usage_is_one_line_and_nothing_is_built(case: str, tmp_path: Path) -> None:
    args, expected = BAD[case]
    proc, calls = _run(args, tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0]
    assert calls == []


def test_no_engine_at_all_is_one_line(tmp_path: Path) -> None:
    # only a docker client whose engine does not answer
    proc, calls = _run([], tmp_path, tools=("docker",), DOCKER_INFO_RC="1")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: no container engine: neither a Docker engine answers (docker info) nor is "
        "buildah installed (scripts/setup.sh installs buildah on Debian)"]
    assert _builds(calls) == []


def test_a_bad_size_in_the_environment_is_refused_like_the_option(tmp_path: Path) -> None:
    proc, _ = _run([], tmp_path, BUNDLE_SOIL_POINTS="-1")
    assert proc.returncode == 2
    assert "BUNDLE_SOIL_POINTS must be a non-negative integer, got '-1'" in proc.stderr


def test_help_documents_every_build_argument(tmp_path: Path) -> None:
    proc, _ = _run(["--help"], tmp_path)
    assert proc.returncode == 0
    for name in ("PYTHON_IMAGE", "TORCH_VERSION", "TORCH_INDEX_URL", "BUNDLE_TRIALS",
                 "BUNDLE_FILL_POINTS", "BUNDLE_SOIL_POINTS", "BUNDLE_SEED"):
        assert f"  {name} " in proc.stdout


def test_buildah_builds_on_the_pulled_base_by_its_full_name(tmp_path: Path) -> None:
    proc, calls = _run(["--base", "auto"], tmp_path, tools=("docker", "buildah", "podman"),
                       DOCKER_INFO_RC="1", WHEELS_DIR="")
    assert proc.returncode == 0, proc.stderr
    assert ["buildah", "pull", "--quiet", "docker.io/library/python:3.11-slim-bookworm"] in calls
    assert "[build_images] base: pulled python:3.11-slim-bookworm" in proc.stderr
    service, edge = _builds(calls)
    for build in (service, edge):
        assert "PYTHON_IMAGE=docker.io/library/python:3.11-slim-bookworm" in build
        assert not any(a.startswith("TORCH_INDEX_URL=") for a in build)  # no local wheels
