"""Helpers of the deployment tests: the compose file resolved by ``docker-compose config``, the
Dockerfiles' instructions, and the mapping of container paths onto this machine.

The container commands run outside Docker with only these replacements (README, "Deployment"):

- image paths that a Dockerfile ``COPY`` fills from the repository map to those repository files;
- volume paths (``/models``, ``/data``) and image data paths map to temporary folders;
- the service port ``8000`` maps to a free port, ``http://service:8000`` to that port on
  127.0.0.1, and the URSim controller address 127.0.0.1 to a loopback address of the test's own.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import socket
import subprocess
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker-compose.yml"
ENV_EXAMPLE = REPO / ".env.example"
SERVICE_DOCKERFILE = REPO / "docker" / "service.Dockerfile"
EDGE_DOCKERFILE = REPO / "docker" / "edge.Dockerfile"
PROFILES = ("sim", "ursim")

APT_HINT = ("Debian's docker-compose package is missing: install it with `apt-get update && "
            "apt-get install -y docker-compose` (the set-up must provide it; the deployment "
            "tests do not skip without it)")


def compose_binary() -> str:
    """The ``docker-compose`` binary; FAILS the calling test when it is not installed."""
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.fail(APT_HINT, pytrace=False)
    return exe


def clean_env() -> dict[str, str]:
    """An environment without any variable the compose file substitutes (no BUCKETFILL_*, ...),
    so the checks see the compose file's own defaults or the env file given."""
    keep = ("PATH", "HOME", "LANG", "LC_ALL", "TMPDIR")
    return {k: v for k, v in os.environ.items() if k in keep}


def run_compose(*args: str, env_file: Path, compose_file: Path = COMPOSE_FILE,
                profiles: tuple[str, ...] = ()) -> subprocess.CompletedProcess[str]:
    cmd = [compose_binary(), "--file", str(compose_file),
           "--project-directory", str(compose_file.parent), "--env-file", str(env_file)]
    for p in profiles:
        cmd += ["--profile", p]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, env=clean_env(),
                          timeout=120, check=False)


def resolved_config(env_file: Path, profiles: tuple[str, ...] = PROFILES) -> dict[str, Any]:
    """The compose file as ``docker-compose config`` resolves it (variables substituted)."""
    proc = run_compose("config", env_file=env_file, profiles=profiles)
    if proc.returncode != 0:
        pytest.fail(f"docker-compose config failed: {proc.stderr}", pytrace=False)
    data = yaml.safe_load(proc.stdout)
    assert isinstance(data, dict)
    return data


def write_env(path: Path, values: dict[str, str]) -> Path:
    path.write_text("".join(f"{k}={v}\n" for k, v in values.items()), encoding="utf-8")
    return path


def env_file_values(path: Path) -> dict[str, str]:
    """KEY=VALUE lines of an env file (comments and blank lines skipped)."""
    out: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        key, sep, value = text.partition("=")
        assert sep, f"{path}: line without '=': {line!r}"
        out[key.strip()] = value.strip()
    return out


# --------------------------------------------------------------------------- Dockerfiles
def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    current = ""
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not current and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        current += line
        word, _, rest = current.partition(" ")
        out.append((word.upper(), rest.strip()))
        current = ""
    return out


def final_stage(path: Path) -> list[tuple[str, str]]:
    """The instructions of the Dockerfile's last stage."""
    ins = dockerfile_instructions(path)
    start = max(i for i, (word, _) in enumerate(ins) if word == "FROM")
    return ins[start:]


def exec_form(path: Path, instruction: str) -> list[str]:
    """The last ``instruction`` (ENTRYPOINT / CMD) of the final stage, which must be exec form."""
    found = [rest for word, rest in final_stage(path) if word == instruction]
    assert found, f"{path.name} has no {instruction}"
    value = json.loads(found[-1])
    assert isinstance(value, list) and all(isinstance(v, str) for v in value)
    return value


def copied_files(path: Path) -> dict[str, Path]:
    """Image path -> repository file, for every ``COPY`` of repository files (no ``--from``)."""
    out: dict[str, Path] = {}
    for word, rest in dockerfile_instructions(path):
        if word != "COPY":
            continue
        parts = shlex.split(rest)
        if any(p.startswith("--from") for p in parts):
            continue
        parts = [p for p in parts if not p.startswith("--")]
        *sources, dest = parts
        for src in sources:
            target = dest.rstrip("/") + "/" + Path(src).name if dest.endswith("/") else dest
            out[target] = REPO / src
    return out


def image_env(path: Path) -> dict[str, str]:
    """``ENV`` of the final stage (KEY=VALUE form)."""
    env: dict[str, str] = {}
    for word, rest in final_stage(path):
        if word == "ENV":
            for item in shlex.split(rest):
                key, _, value = item.partition("=")
                env[key] = value
    return env


def replace_args(args: list[str], mapping: dict[str, str]) -> list[str]:
    """Each argument equal to a key of ``mapping`` replaced by its value (whole arguments only)."""
    return [mapping.get(a, a) for a in args]


# --------------------------------------------------------------------------- fake dashboard
@dataclass
class FakeDashboard:
    """A dashboard server on ``host``:``port`` (default 127.0.0.1, any free port), in a thread."""

    host: str = "127.0.0.1"
    port: int = 0

    mode: str = "POWER_OFF"
    safety: str = "NORMAL"
    polls_per_step: int = 3
    """robotmode polls after a command before the mode changes."""
    refuse: set[str] = field(default_factory=set)
    stuck: bool = False
    """True: power on is accepted but the arm never leaves POWER_ON."""
    boot_modes: list[str] = field(default_factory=list)
    """Modes reported (one per poll) before ``mode``, as while the controller boots."""
    commands: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._srv = socket.socket()
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((self.host, self.port))
        self.port = self._srv.getsockname()[1]
        self._pending: list[str] = []
        self._countdown = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def start(self) -> FakeDashboard:
        self._srv.listen(4)
        self._srv.settimeout(0.1)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._srv.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            with conn:
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        conn.settimeout(0.1)
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(1024)
            except TimeoutError:
                continue
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, _, buf = buf.partition(b"\n")
                cmd = line.decode().strip()
                self.commands.append(cmd)
                conn.sendall(self._reply(cmd).encode() + b"\n")

    def _advance(self) -> None:
        if self.boot_modes:
            return
        if self._pending:
            self._countdown -= 1
            if self._countdown <= 0:
                self.mode = self._pending.pop(0)
                self._countdown = self.polls_per_step

    def _reply(self, cmd: str) -> str:
        if cmd in self.refuse:
            return ("Command is not allowed due to safety reasons, please switch robot to "
                    "Remote Control mode and reconnect to port 29999")
        if cmd == "robotmode":
            if self.boot_modes:
                return f"Robotmode: {self.boot_modes.pop(0)}"
            self._advance()
            return f"Robotmode: {self.mode}"
        if cmd == "safetystatus":
            return f"Safetystatus: {self.safety}"
        if cmd == "power on":
            self._pending = ["POWER_ON"] if self.stuck else ["POWER_ON", "IDLE"]
            self._countdown = self.polls_per_step
            return "Powering on"
        if cmd == "brake release":
            if self.mode != "IDLE":
                return "Brake release failed"
            self._pending = ["RUNNING"]
            self._countdown = self.polls_per_step
            return "Brake releasing"
        if cmd == "unlock protective stop":
            self.safety = "NORMAL"
            return "Protective stop releasing"
        return f"could not understand: '{cmd}'"
