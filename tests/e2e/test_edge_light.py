"""The edge install carries no torch (README, "Set up": the two installs).

The edge client runs here in a subprocess where the modules of the ``full`` extra cannot be
imported: a ``sitecustomize`` on ``PYTHONPATH`` puts a finder first on ``sys.meta_path`` that
refuses them (and writes each refused name to a file), so the subprocess behaves as a venv
with ``pip install 'bucketfill[edge]'`` only. The service it talks to is the real one, started
from the full install (``bucketfill serve`` under uvicorn, tests/e2e/conftest.py).

- ``bucketfill-edge run --robot sim --camera sim`` completes its trials, never asks for a
  refused module, and logs the same fills as the same command in the full install;
- with the service killed mid-trial the local heuristic finishes the trial (degraded);
- ``bucketfill`` commands that need the full install say so in one line naming the extra;
  ``bucketfill sim collect`` works without it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from bucketfill.client.store import TrialStore
from bucketfill.experiments.demo import serve

pytestmark = pytest.mark.slow

#: The top-level modules that only the ``full`` extra (pyproject.toml) brings.
FULL_ONLY = ("torch", "gpytorch", "linear_operator", "fastapi", "starlette", "uvicorn",
             "pydantic", "pydantic_settings", "prometheus_client", "matplotlib", "safetensors",
             "threadpoolctl")

SITECUSTOMIZE = '''\
"""Test harness: the modules named in BUCKETFILL_REFUSE cannot be imported."""
import os
import sys

_REFUSED = frozenset(os.environ["BUCKETFILL_REFUSE"].split(","))
_LOG = os.environ["BUCKETFILL_REFUSED_LOG"]


class _RefuseFullInstall:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in _REFUSED:
            with open(_LOG, "a", encoding="utf-8") as f:
                f.write(name + "\\n")
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, _RefuseFullInstall())
'''


class EdgeOnly:
    """Environment and helpers for subprocesses that see an edge install only."""

    def __init__(self, root: Path) -> None:
        site = root / "site"
        site.mkdir()
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE, encoding="utf-8")
        self.refused_log = root / "refused.txt"
        self.env = {**os.environ, "PYTHONPATH": str(site), "PYTHONUNBUFFERED": "1",
                    "BUCKETFILL_REFUSE": ",".join(FULL_ONLY),
                    "BUCKETFILL_REFUSED_LOG": str(self.refused_log)}
        self.env.pop("BUCKETFILL_TOKEN", None)

    def refused(self) -> list[str]:
        if not self.refused_log.exists():
            return []
        return self.refused_log.read_text(encoding="utf-8").split()


def _script(name: str) -> str:
    """The console script ``name`` of this venv (the entry point, as installed)."""
    path = Path(sys.executable).with_name(name)
    assert path.is_file(), f"{name} is not installed next to {sys.executable}"
    return str(path)


@pytest.fixture
def edge_only(tmp_path: Path) -> EdgeOnly:
    return EdgeOnly(tmp_path)


def _run_args(url: str, log: Path, *extra: str) -> list[str]:
    return ["run", "--robot", "sim", "--camera", "sim", "--service", url, "--model", "e2e",
            "--target", "0.65", "--trials", "2", "--seed", "3", "--log", str(log),
            "--no-progress", *extra]


def test_the_refusing_finder_makes_the_full_install_unimportable(edge_only: EdgeOnly) -> None:
    code = ("import importlib, sys\n"
            f"for name in {FULL_ONLY!r} + ('bucketfill.models.gp', 'bucketfill.service.app'):\n"
            "    try:\n"
            "        importlib.import_module(name)\n"
            "    except ModuleNotFoundError as exc:\n"
            "        print(name, exc.name.partition('.')[0])\n"
            "import bucketfill.client.cli, bucketfill.sim.devices, bucketfill.core.heuristic\n")
    proc = subprocess.run([sys.executable, "-c", code], env=edge_only.env, capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    refused = dict(line.split() for line in proc.stdout.splitlines())
    assert refused.keys() == {*FULL_ONLY, "bucketfill.models.gp", "bucketfill.service.app"}
    assert all(refused[m] == m for m in FULL_ONLY)
    # the models and the service fail on a module of the full extra
    assert refused["bucketfill.models.gp"] in FULL_ONLY
    assert refused["bucketfill.service.app"] in FULL_ONLY


def test_edge_run_on_the_sim_rig_completes_without_the_full_install(
        service_url: str, edge_only: EdgeOnly, tmp_path: Path) -> None:
    light_log, full_log = tmp_path / "light.sqlite", tmp_path / "full.sqlite"
    light = subprocess.run([_script("bucketfill-edge"), *_run_args(service_url, light_log)],
                           env=edge_only.env, capture_output=True, text=True, timeout=300,
                           check=False)
    assert light.returncode == 0, light.stderr
    assert edge_only.refused() == []
    assert "target trials" in light.stdout and " 0.650      2    2" in light.stdout
    # the same command in the full install: the same trials
    full = subprocess.run([_script("bucketfill-edge"), *_run_args(service_url, full_log)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert full.returncode == 0, full.stderr
    with TrialStore(light_log) as a, TrialStore(full_log) as b:
        light_trials, full_trials = a.trials(), b.trials()
        assert [t.status for t in light_trials] == ["ok", "ok"]
        assert all(0.0 < (t.fill_factor or 0.0) < 1.5 for t in light_trials)
        assert [t.fill_factor for t in light_trials] == [t.fill_factor for t in full_trials]
        decided = {s.decision["controller"] for t in light_trials for s in a.steps(t.id)
                   if s.kind == "decide" and s.decision}
        assert decided == {"vhgpr"}


def test_the_local_heuristic_finishes_a_trial_without_the_full_install(
        e2e_model_dir: Path, edge_only: EdgeOnly, tmp_path: Path) -> None:
    log = tmp_path / "log.sqlite"
    with serve(e2e_model_dir, timeout_s=120.0) as (url, service):
        # a large target: the first decision is to drag, so the trial goes on after the kill
        args = [*_run_args(url, log, "--fallback", "heuristic", "--deadline", "5", "--trace")]
        args[args.index("--target") + 1], args[args.index("--trials") + 1] = "0.95", "1"
        client = subprocess.Popen([_script("bucketfill-edge"), *args], env=edge_only.env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        traced: list[dict[str, Any]] = []
        assert client.stderr is not None
        try:
            for line in client.stderr:
                if line.startswith("{"):
                    traced.append(json.loads(line))
                    if traced[-1]["kind"] == "decide" and service.poll() is None:
                        service.send_signal(signal.SIGKILL)
                        service.wait(timeout=30)
            client.wait(timeout=120)
        finally:
            if client.poll() is None:
                client.kill()
                client.wait()
    assert service.returncode == -signal.SIGKILL
    assert client.returncode == 0
    assert edge_only.refused() == []
    with TrialStore(log) as store:
        (trial,) = store.trials()
        assert trial.status == "degraded"
        assert any("fallback heuristic" in f for f in trial.faults)
        decide = [s.decision["controller"] for s in store.steps(trial.id)
                  if s.kind == "decide" and s.decision]
        assert decide[0] == "vhgpr" and decide[-1] == "heuristic"
        assert [s.kind for s in store.steps(trial.id)][-2:] == ["scoop", "weigh"]


@pytest.mark.parametrize("argv", [
    ["serve", "--model-dir", "models"],
    ["train", "--help"],
    ["demo", "--no-progress"],  # imports the models only once it runs
], ids=lambda argv: argv[0])
def test_a_full_install_command_is_one_line_naming_the_extra(
        edge_only: EdgeOnly, tmp_path: Path, argv: list[str]) -> None:
    proc = subprocess.run([_script("bucketfill"), *argv], env=edge_only.env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120, check=False)
    err = [x for x in proc.stderr.splitlines() if x.strip()]
    assert proc.returncode == 1
    assert len(err) == 1, proc.stderr
    # the first module of the full extra that the command's imports reach
    missing = next(m for m in FULL_ONLY if f"(no module {m!r})" in err[0])
    assert err[0] == (f"Error: 'bucketfill {argv[0]}' needs the full install (no module "
                      f"{missing!r}): install the CPU torch first, then pip install "
                      "'bucketfill[full]' (README, Set up)")
    assert edge_only.refused()[0] == missing


def test_sim_collect_runs_without_the_full_install(edge_only: EdgeOnly, tmp_path: Path) -> None:
    out = tmp_path / "trials"
    proc = subprocess.run([_script("bucketfill"), "sim", "collect", "--trials", "3", "--out",
                           str(out), "--no-progress"], env=edge_only.env, capture_output=True,
                          text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"3 trials written, 0 already present; 3 in {out}")
    assert edge_only.refused() == []
