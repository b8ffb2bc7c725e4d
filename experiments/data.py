"""Training data and trained controllers for the experiments.

- :func:`ensure_data`: the trial data set to train on — a given folder (``--data``), or random
  simulator trials collected into the report folder (resumable: a rerun completes it).
- :func:`train_controllers`: one bundle set per model kind (``vhgpr``, ``homoscedastic`` by
  default; ``sparse-vhgpr`` on request) on the same data with the same sizes, into
  ``ROOT/<kind>/<version>/``; :func:`load_controllers` loads the newest version of each from such
  a root (``--bundles``).
- :func:`world_params`: the simulator parameters a data set was collected with.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from bucketfill.core.errors import BundleError, InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.experiments.settings import DataSettings
from bucketfill.models.bundleset import ControllerBundle, find_bundle_sets
from bucketfill.sim.params import WorldParams

Echo = Callable[[str], None]
MODEL_KINDS: tuple[str, ...] = ("vhgpr", "homoscedastic", "sparse-vhgpr")
"""The model kinds a controller's bundle set can be trained as (``bucketfill train --model``)."""
DEFAULT_KINDS: tuple[str, ...] = ("vhgpr", "homoscedastic")
"""The kinds trained or loaded when none are named."""


def _quiet(_msg: str) -> None:
    return None


def ensure_data(out: Path, data: str | Path | None, settings: DataSettings, *,
                progress: bool = False, echo: Echo = _quiet) -> Path:
    """The data set folder: ``data`` when given (it must hold trials), else ``out/trials``
    filled with ``settings.trials`` simulator trials seeded ``settings.seed``."""
    from bucketfill.sim.collector import collect

    if data is not None:
        path = Path(data)
        try:
            ds = TrialDataset(path)
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"--data {path}: not a trial data set ({exc})", field="data") from exc
        if len(ds) < 4:
            raise InputError(f"--data {path}: {len(ds)} trials, training needs at least 4",
                             field="data")
        echo(f"[data] using {len(ds)} trials from {path}")
        return path
    path = out / "trials"
    res = collect(path, settings.trials, seed=settings.seed,
                  settings=settings.design(),
                  progress=progress)
    echo(f"[data] {settings.trials} simulator trials in {path} ({res.written} collected now, "
         f"{res.skipped} found)")
    return path


def world_params(data: str | Path) -> WorldParams:
    """The world parameters stored in a simulator data set's manifest (defaults otherwise)."""
    world = TrialDataset(data).manifest.get("world")
    if isinstance(world, dict) and world:
        try:
            return WorldParams.from_dict(world)
        except InputError:
            return WorldParams()
    return WorldParams()


def train_controllers(data: Path, root: Path, settings: DataSettings,
                      kinds: Sequence[str] = DEFAULT_KINDS, *,
                      echo: Echo = _quiet) -> dict[str, ControllerBundle]:
    """Train one bundle set per model kind on ``data`` into ``root/<kind>/`` and load them."""
    from bucketfill.models.training import TrainConfig, train_bundle_set

    out: dict[str, ControllerBundle] = {}
    for kind in kinds:
        if kind not in MODEL_KINDS:
            raise InputError(f"model kind must be one of {MODEL_KINDS}, got {kind!r}",
                             field="model_kind")
        cfg = TrainConfig(fill_points=settings.fill_points, soil_points=settings.soil_points,
                          model_kind=kind, seed=settings.seed)
        path = train_bundle_set(data, root, name=kind, config=cfg,
                                log=lambda m, k=kind: echo(f"[train {k}] {m}"))
        out[kind] = ControllerBundle.load(path)
    return out


def load_controllers(root: str | Path, kinds: Sequence[str] = DEFAULT_KINDS,
                     ) -> dict[str, ControllerBundle]:
    """The newest bundle set of each kind under ``root`` (``root/<kind>/<version>/``)."""
    sets = find_bundle_sets(root)
    out: dict[str, ControllerBundle] = {}
    for kind in kinds:
        versions = sets.get(kind)
        if not versions:
            raise InputError(f"--bundles {root}: no bundle set named {kind!r} (expected "
                             f"{root}/{kind}/<version>/)", field="bundles")
        try:
            bundle = ControllerBundle.load(versions[-1])
        except BundleError as exc:
            raise InputError(f"--bundles {root}: {exc.message}", field="bundles") from exc
        if bundle.model_kind != kind:
            raise InputError(f"--bundles {versions[-1]}: model kind {bundle.model_kind!r}, "
                             f"expected {kind!r}", field="bundles")
        out[kind] = bundle
    return out
