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

import numpy as np

from bucketfill.experiments import demo
from bucketfill.models.bundle import seal_manifest
from bucketfill.models.bundleset import ControllerBundle

NAME = "excavator"
VERSION = "v0001"
N_TRIALS = 60
FILL_POINTS = 100
SOIL_POINTS = 200


def collect_trials(out: Path, n_trials: int, seed: int) -> None:
    """Collect simulator trials into the data set folder ``out`` (``bucketfill sim collect``)."""
    from bucketfill.sim.collector import collect

    collect(out, trials=n_trials, seed=seed, progress=False)


def build_bundle_root(base: Path, fill_inputs: str = "proprio") -> Path:
    """A bundle root with one trained set ``NAME/VERSION`` under ``base`` (built once).

    ``fill_inputs`` is what the fill model reads: ``"proprio"`` (what ``bucketfill train`` trains
    by default: the soil state, the arm's penetration depth and dragged length, and the action),
    under ``base / "bundles"``; or the seed's ``"seed"`` (soil state and action only), under
    ``base / "bundles-seed"``. Both are trained on the same simulator trials ``base / "trials"``.
    """
    root = base / ("bundles" if fill_inputs == "proprio" else f"bundles-{fill_inputs}")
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
        config=TrainConfig(fill_points=FILL_POINTS, soil_points=SOIL_POINTS, seed=0,
                           fill_inputs=fill_inputs),
    )
    return root


def arm_state(bundle: ControllerBundle) -> dict[str, float]:
    """The request fields ``penetration_depth`` and ``dragged_length`` (m) of the fill model's
    middle training point, the row whose soil state the tests send; empty for a model that does
    not read them (``fill_inputs`` ``"seed"``)."""
    if not bundle.needs_proprio:
        return {}
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    depth, dragged = X[len(X) // 2, bundle.n_soil:bundle.n_soil + 2]
    return {"penetration_depth": float(depth), "dragged_length": float(dragged)}


def bundle_arm(fields: dict[str, float]) -> dict[str, float]:
    """The same arm state as keyword arguments of the bundle's calls (``depth``, ``dragged``)."""
    if not fields:
        return {}
    return {"depth": fields["penetration_depth"], "dragged": fields["dragged_length"]}


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    return demo.free_port()


@contextlib.contextmanager
def served(
    model_dir: Path, env: dict[str, str] | None = None, timeout_s: float = 120.0,
    log_path: Path | None = None,
) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """Run ``bucketfill serve`` on a free loopback port until ready; yield (base URL, process).

    The demo's launcher, the way users start the service (a real uvicorn subprocess);
    ``log_path``: where its output goes (else a temporary file).
    """
    with demo.serve(model_dir, env=env, timeout_s=timeout_s, log_path=log_path) as (url, proc):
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
