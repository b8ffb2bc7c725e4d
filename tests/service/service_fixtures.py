"""Shared helpers of the service and contract tests (imported by both conftest files).

The bundle set is REAL: simulator trials collected with ``bucketfill.sim`` and models trained
with ``bucketfill train``'s own function, small enough to train in seconds, built once per test
session under pytest's base temporary directory.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

from bucketfill.experiments import demo
from bucketfill.models.bundle import seal_manifest

NAME = "excavator"
VERSION = "v0001"
N_TRIALS = 60
FILL_POINTS = 100
SOIL_POINTS = 200


def collect_trials(out: Path, n_trials: int, seed: int) -> None:
    """Collect simulator trials into the data set folder ``out`` (``bucketfill sim collect``)."""
    from bucketfill.sim.collector import collect

    collect(out, trials=n_trials, seed=seed, progress=False)


def build_bundle_root(base: Path) -> Path:
    """A bundle root with one trained set ``NAME/VERSION`` under ``base`` (built once)."""
    root = base / "bundles"
    if (root / NAME / VERSION / "manifest.json").is_file():
        return root
    from bucketfill.models.training import TrainConfig, train_bundle_set

    data = base / "trials"
    if not data.exists():
        collect_trials(data, N_TRIALS, seed=0)
    train_bundle_set(
        data,
        root,
        name=NAME,
        version=VERSION,
        config=TrainConfig(fill_points=FILL_POINTS, soil_points=SOIL_POINTS, seed=0),
    )
    return root


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    return demo.free_port()


@contextlib.contextmanager
def served(
    model_dir: Path, env: dict[str, str] | None = None, timeout_s: float = 120.0
) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """Run ``bucketfill serve`` on a free loopback port until ready; yield (base URL, process).

    The demo's launcher, the way users start the service (a real uvicorn subprocess).
    """
    with demo.serve(model_dir, env=env, timeout_s=timeout_s) as (url, proc):
        yield url, proc


def add_version(model_dir: Path, name: str, source: str, version: str) -> Path:
    """Copy version ``source`` of ``name`` to a new version (the manifest renamed to match)."""
    target = model_dir / name / version
    shutil.copytree(model_dir / name / source, target)
    manifest = json.loads((target / "manifest.json").read_text())
    manifest["version"] = version
    (target / "manifest.json").write_text(json.dumps(seal_manifest(manifest)))
    return target


def break_version(path: Path) -> None:
    """Damage a bundle set on disk: truncate its manifest."""
    text = (path / "manifest.json").read_text()
    (path / "manifest.json").write_text(text[: len(text) // 2])
