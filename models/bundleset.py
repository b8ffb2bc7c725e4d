"""The controller bundle set: everything the service needs to answer for one trained system.

On disk, ``ROOT/<name>/<version>/`` (``version`` a sortable string; the newest valid one is
active) holds:

- ``manifest.json``: schema version (2), kind ``"controller-bundle"``, name, version,
  created-at, ``soil_names``, ``action_names``, the rig the data came from under ``"rig"`` (one
  flat :meth:`bucketfill.core.rig.RigSpec.to_dict`: bucket, drag step, scoop box = the action
  bounds, scoop angles, depth-map grid, …), the data set's provenance under ``"dataset"``, the
  model kind of the GPs, training metrics, the training-data hash, and the list of sub-bundles
  (read and checked in one place, :mod:`bucketfill.models.bundlecheck`, which also reads the
  nested version 1);
- ``encoder/``: the PCA soil-state encoder (a model bundle of kind ``"pca-encoder"``);
- ``fill/``: the fill-factor model over ``x = [s, u]``;
- ``soil_0/`` … ``soil_{n_s-1}/``: one soil-state model per encoder component over
  ``ξ = [s′, v]``.

Loading validates every part (each sub-bundle checks its own arrays) and the consistency between
them (input dimensions, component count, bounds), and raises :class:`BundleError` naming the
problem. No code is ever run from a bundle.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import torch

from bucketfill.core.errors import BundleError, InputError
from bucketfill.models import compiled, control
from bucketfill.models.bundle import check_seal, read_bundle, seal_manifest, write_bundle
from bucketfill.models.bundlecheck import (
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    check_controller_manifest,
    flat_manifest,
    manifest_rig,
    part_digests,
)
from bucketfill.models.control import ControlSettings, ScoopResult, TransitionDecision
from bucketfill.models.encoder import PCAEncoder
from bucketfill.models.gp import VHGPR, HomoscedasticGP
from bucketfill.models.predictive import central_interval
from bucketfill.models.sparse import SparseVHGPR

KIND = "controller-bundle"
ACTION_NAMES = ["u1", "u2", "u3"]
FILL_INPUTS = ("seed", "proprio")
"""What the fill model reads besides the scoop action: ``"seed"`` the soil state s only
(METHOD §1, x = [s, u]); ``"proprio"`` also what the arm knows of itself, the penetration depth
and the length dragged so far (x = [s, depth, dragged, u], metres) — a departure from the seed:
two PCA components alias states with different amounts of soil already in the bucket, and the
arm knows both lengths exactly."""
PROPRIO_NAMES = ["depth", "dragged"]
GPModel: TypeAlias = VHGPR | HomoscedasticGP | SparseVHGPR
"""The GP models a bundle set holds (one kind for the fill and the soil models)."""
_MODEL_CLASSES: dict[str, type[VHGPR] | type[HomoscedasticGP] | type[SparseVHGPR]] = {
    "vhgpr": VHGPR,
    "homoscedastic": HomoscedasticGP,
    "sparse-vhgpr": SparseVHGPR,
}


@dataclass(frozen=True)
class FillPrediction:
    """Predictive moments of the fill factor (each (b,)): E[y], V[y] and the latent parts."""

    mean: np.ndarray
    var: np.ndarray
    a: np.ndarray
    c2: np.ndarray
    mu: np.ndarray
    s2: np.ndarray

    def interval(self, probability: float) -> tuple[np.ndarray, np.ndarray]:
        """Central predictive interval (lower, upper) (b,) of ``probability``: the exact
        quantiles of the Gauss–Hermite mixture (see :mod:`bucketfill.models.predictive`)."""
        return central_interval(self.a, self.c2, self.mu, self.s2, probability)


def _finite_array(name: str, value: Any, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric: {exc}", field=name) from exc
    if arr.ndim == len(shape_tail):
        arr = arr[None]
    if arr.ndim != len(shape_tail) + 1 or arr.shape[1:] != shape_tail:
        raise InputError(
            f"{name} must have shape (batch, {', '.join(map(str, shape_tail))}), got {arr.shape}",
            field=name,
        )
    if arr.shape[0] == 0:
        raise InputError(f"{name} is empty", field=name)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or infinite values", field=name)
    return arr


class ControllerBundle:
    """A loaded bundle set: the encoder, the fill model, the soil models and their limits."""

    def __init__(
        self,
        *,
        name: str,
        version: str,
        manifest: dict[str, Any],
        encoder: PCAEncoder,
        fill_model: GPModel,
        soil_models: list[GPModel],
        settings: ControlSettings | None = None,
    ) -> None:
        self.name = name
        self.version = version
        self.manifest = manifest
        self.encoder = encoder
        self.fill_model = fill_model
        self.soil_models = soil_models
        self.settings = settings or ControlSettings()
        self.rig = manifest_rig(manifest)
        self.action_bounds = self.rig.scoop_box_array
        self.drag_step = float(self.rig.drag_step)
        self.depth_map_shape = (int(self.rig.spec.rows), int(self.rig.spec.cols))
        self.soil_names = list(manifest["soil_names"])
        self.action_names = list(ACTION_NAMES)
        self.metrics: dict[str, Any] = dict(manifest.get("metrics", {}))
        self.model_kind = str(manifest.get("model_kind", "vhgpr"))
        self.fill_inputs = str(manifest.get("fill_inputs", "seed"))
        self.proprio_names = list(PROPRIO_NAMES) if self.fill_inputs == "proprio" else []

    @property
    def n_soil(self) -> int:
        return len(self.soil_names)

    # -- inputs --------------------------------------------------------------------------------

    def check_soil(self, S: Any, name: str = "soil_state") -> np.ndarray:
        return _finite_array(name, S, (self.n_soil,))

    @property
    def needs_proprio(self) -> bool:
        """Whether the fill model reads the arm's depth and dragged length (``"proprio"``)."""
        return bool(self.proprio_names)

    def fill_state(self, S: Any, depth: Any = None, dragged: Any = None) -> np.ndarray:
        """The fill model's state rows (b, n_s [+ 2]): soil states ``S`` (b, n_s), and for a
        ``"proprio"`` model the penetration depth and dragged length (scalars or (b,), m),
        which it then requires. A ``"seed"`` model ignores them."""
        S = self.check_soil(S)
        if not self.needs_proprio:
            return S
        if depth is None or dragged is None:
            raise InputError(
                "this model reads the arm's state: give the penetration depth and the length "
                "dragged so far (m)", field="penetration_depth" if depth is None
                else "dragged_length")
        cols = []
        for name, value in (("penetration_depth", depth), ("dragged_length", dragged)):
            try:
                arr = np.broadcast_to(np.asarray(value, dtype=np.float64).reshape(-1),
                                      (S.shape[0],))
            except (TypeError, ValueError) as exc:
                raise InputError(f"{name} must be one number or one per soil state: {exc}",
                                 field=name) from exc
            if not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise InputError(f"{name} must be finite and >= 0 (m)", field=name)
            cols.append(arr)
        return np.column_stack([S, *cols])

    def check_actions(self, U: Any, bounds: np.ndarray | None = None) -> np.ndarray:
        U = _finite_array("action", U, (3,))
        b = self.action_bounds if bounds is None else bounds
        tol = 1e-9
        bad = (U < b[:, 0] - tol) | (U > b[:, 1] + tol)
        if np.any(bad):
            i, j = np.argwhere(bad)[0]
            raise InputError(
                f"action {ACTION_NAMES[j]}={U[i, j]:.6g} of item {i} is outside the model's "
                f"bounds [{b[j, 0]:.6g}, {b[j, 1]:.6g}]",
                field="action",
            )
        return U

    def check_bounds(self, bounds: Any | None) -> np.ndarray:
        """Tighter action bounds (3, 2) than the model's, or the model's own when ``None``."""
        if bounds is None:
            return self.action_bounds.copy()
        b = control.check_bounds(bounds)
        tol = 1e-9
        if np.any(b[:, 0] < self.action_bounds[:, 0] - tol) or np.any(
            b[:, 1] > self.action_bounds[:, 1] + tol
        ):
            raise InputError(
                f"bounds must lie within the model's action bounds {self.action_bounds.tolist()}",
                field="bounds",
            )
        return b

    # -- answers -------------------------------------------------------------------------------

    def encode(self, maps: Any) -> np.ndarray:
        """Soil states (b, n_s) of depth maps (b, rows, cols) (metres relative to bucket centre)."""
        maps = _finite_array("depth_map", maps, self.depth_map_shape)
        return np.asarray(self.encoder.transform(maps), dtype=np.float64)

    def predict_fill(self, S: Any, U: Any, depth: Any = None, dragged: Any = None
                     ) -> FillPrediction:
        """Predictive moments of the fill of actions ``U`` (b, 3) from soil states ``S`` (b, n_s)
        (and the arm's depth and dragged length for a ``"proprio"`` model, see
        :meth:`fill_state`)."""
        S = self.fill_state(S, depth, dragged)
        U = self.check_actions(U)
        if S.shape[0] != U.shape[0]:
            raise InputError(
                f"soil_state and action batches differ: {S.shape[0]} and {U.shape[0]}",
                field="action",
            )
        with torch.no_grad():
            lat = self.fill_model.latent(torch.as_tensor(np.hstack([S, U])))
            var = lat.variance
        return FillPrediction(
            mean=lat.a.numpy().copy(),
            var=var.numpy().copy(),
            a=lat.a.numpy().copy(),
            c2=lat.c2.numpy().copy(),
            mu=lat.mu.numpy().copy(),
            s2=lat.s2.numpy().copy(),
        )

    def predict_soil(self, S: Any, V: Any) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean and variance (b, n_s) of the soil state after dragging ``V`` (b,) m."""
        S = self.check_soil(S)
        V = np.asarray(V, dtype=np.float64).reshape(-1)
        if V.shape[0] != S.shape[0]:
            raise InputError(
                f"soil_state and drag_length batches differ: {S.shape[0]} and {V.shape[0]}",
                field="drag_length",
            )
        if not np.all(np.isfinite(V)) or np.any(V < 0):
            raise InputError("drag_length must be finite and >= 0", field="drag_length")
        with torch.no_grad():
            mean, var = control.soil_predictive(
                self.soil_models, torch.as_tensor(np.column_stack([S, V]))
            )
        return mean.numpy().copy(), var.numpy().copy()

    def optimise_scoop(self, S: Any, y_d: float, bounds: Any | None = None, depth: Any = None,
                       dragged: Any = None, should_stop: control.StopCheck | None = None
                       ) -> list[ScoopResult]:
        """``should_stop``: see :func:`bucketfill.models.control.minimise_on_unit_box`."""
        S = self.fill_state(S, depth, dragged)
        return control.optimise_scoop(
            self.fill_model, S, y_d, self.check_bounds(bounds), settings=self.settings,
            should_stop=should_stop,
        )

    def prepare_starts(self, targets: Any, bounds: Any | None = None) -> list[float]:
        """Solve the scoop optimiser's amortised starts for ``targets`` now
        (:func:`bucketfill.models.control.prepare_starts`); the grid targets solved."""
        n_x = np.asarray(self.fill_model.train_X).shape[1] - 3  # the state columns
        return control.prepare_starts(self.fill_model, n_x, list(targets),
                                      self.check_bounds(bounds), self.settings)

    def decide_transition(
        self,
        s: Any,
        y_d: float,
        remaining_stroke: float,
        k: int | None = None,
        bounds: Any | None = None,
        depth: float | None = None,
        dragged: float | None = None,
        should_stop: control.StopCheck | None = None,
    ) -> TransitionDecision:
        """``should_stop``: see :func:`bucketfill.models.control.decide_transition`."""
        s = self.check_soil(s)
        if s.shape[0] != 1:
            raise InputError("decide_transition takes one soil state", field="soil_state")
        proprio = self.fill_state(s, depth, dragged)[:, self.n_soil:] if self.needs_proprio \
            else None
        return control.decide_transition(
            self.fill_model,
            self.soil_models,
            s,
            y_d,
            remaining_stroke,
            self.drag_step,
            self.check_bounds(bounds),
            k=k,
            settings=self.settings,
            proprio=proprio,
            should_stop=should_stop,
        )

    # -- disk ----------------------------------------------------------------------------------

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], settings: ControlSettings | None = None
    ) -> ControllerBundle:
        root = Path(path)
        mpath = root / "manifest.json"
        if not mpath.is_file():
            raise BundleError(f"{root}: no manifest.json (not a controller bundle)")
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise BundleError(f"{mpath}: unreadable manifest: {exc}") from exc
        if not isinstance(manifest, dict):
            raise BundleError(f"{mpath}: manifest is not a JSON object")
        if manifest.get("kind") != KIND:
            raise BundleError(f"{mpath}: kind is {manifest.get('kind')!r}, expected {KIND!r}")
        if manifest.get("schema_version") not in READABLE_VERSIONS:
            raise BundleError(
                f"{mpath}: schema version {manifest.get('schema_version')!r} is not one of "
                f"{list(READABLE_VERSIONS)}"
            )
        try:
            sealed = manifest
            if manifest["schema_version"] != SCHEMA_VERSION:
                check_seal(sealed, f"{root.name}/manifest.json")  # the file as written
                manifest = flat_manifest(sealed)
            check_controller_manifest(root, manifest, sealed=sealed)
        except BundleError as exc:
            raise BundleError(f"{mpath}: {exc.message}", field=exc.field) from exc
        try:
            return cls._from_manifest(root, manifest, settings)
        except BundleError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise BundleError(f"{root}: malformed controller manifest: {exc!r}") from exc

    @classmethod
    def _from_manifest(
        cls, root: Path, manifest: dict[str, Any], settings: ControlSettings | None
    ) -> ControllerBundle:
        model_kind = manifest["model_kind"]
        model_cls = _MODEL_CLASSES.get(model_kind)
        if model_cls is None:
            raise BundleError(f"{root}: unknown model kind {model_kind!r}")
        soil_names = list(manifest["soil_names"])
        n_s = len(soil_names)
        rig = manifest_rig(manifest)
        encoder = load_encoder(root / "encoder")
        if encoder.k != n_s:
            raise BundleError(f"{root}: encoder has {encoder.k} components, manifest names {n_s}")
        shape = tuple(rig.spec.shape)
        if encoder.map_shape is None or tuple(encoder.map_shape) != shape:
            raise BundleError(f"{root}: encoder map shape {encoder.map_shape} != manifest {shape}")
        fill_inputs = manifest.get("fill_inputs", "seed")
        if fill_inputs not in FILL_INPUTS:
            raise BundleError(f"{root}: fill_inputs must be one of {FILL_INPUTS}, got "
                              f"{fill_inputs!r}")
        n_p = len(PROPRIO_NAMES) if fill_inputs == "proprio" else 0
        fill = model_cls.load(root / "fill")
        if fill.n_inputs != n_s + n_p + 3:
            raise BundleError(f"{root}: fill model has {fill.n_inputs} inputs, expected "
                              f"{n_s + n_p + 3} (fill_inputs {fill_inputs!r})")
        soil: list[GPModel] = []
        for j in range(n_s):
            mdl = model_cls.load(root / f"soil_{j}")
            if mdl.n_inputs != n_s + 1:
                raise BundleError(
                    f"{root}: soil model {j} has {mdl.n_inputs} inputs, expected {n_s + 1}"
                )
            soil.append(mdl)
        return cls(
            name=str(manifest["name"]),
            version=str(manifest["version"]),
            manifest=manifest,
            encoder=encoder,
            fill_model=fill,
            soil_models=soil,
            settings=settings,
        )


def load_prepared(path: str | os.PathLike[str], settings: ControlSettings | None = None,
                  prepare_targets: Sequence[float] = ()) -> ControllerBundle:
    """:meth:`ControllerBundle.load`, then the amortised starts of ``prepare_targets`` solved:
    the bundle set as a service serves it (its registry and its decision processes alike)."""
    bundle = ControllerBundle.load(path, settings=settings)
    if bundle.settings.engine == "compiled":
        compiled.warm()  # compiled (or loaded from numba's cache) before the first request
    if prepare_targets:
        bundle.prepare_starts(list(prepare_targets))
    return bundle


ENCODER_KIND = "pca_encoder"


def save_encoder(encoder: PCAEncoder, path: str | os.PathLike[str]) -> Path:
    """Store a fitted PCA encoder as a model bundle of kind ``pca_encoder``."""
    return write_bundle(path, ENCODER_KIND, encoder.to_arrays(), {"encoder": encoder.meta()})


def load_encoder(path: str | os.PathLike[str]) -> PCAEncoder:
    arrays, manifest = read_bundle(path, ENCODER_KIND)
    meta = manifest.get("encoder")
    if not isinstance(meta, dict):
        raise BundleError(f"{path}: encoder bundle has no 'encoder' description")
    return PCAEncoder.from_arrays(arrays, meta)


def write_bundle_set(
    root: str | os.PathLike[str],
    *,
    name: str,
    version: str,
    manifest: dict[str, Any],
    encoder: PCAEncoder,
    fill_model: GPModel,
    soil_models: list[GPModel],
) -> Path:
    """Write a bundle set into a temporary folder beside its target, then rename it in place."""
    if not name or "/" in name or name.startswith("."):
        raise InputError(f"invalid bundle name {name!r}", field="name")
    parent = Path(root) / name
    parent.mkdir(parents=True, exist_ok=True)
    final = parent / version
    if final.exists():
        raise BundleError(f"{final} exists already: bundle versions are immutable")
    tmp = Path(tempfile.mkdtemp(prefix=f".{version}.", dir=parent))
    try:
        save_encoder(encoder, tmp / "encoder")
        fill_model.save(tmp / "fill")
        for j, mdl in enumerate(soil_models):
            mdl.save(tmp / f"soil_{j}")
        full = flat_manifest(manifest)
        full.update(
            schema_version=SCHEMA_VERSION,
            kind=KIND,
            name=name,
            version=version,
            parts=["encoder", "fill"] + [f"soil_{j}" for j in range(len(soil_models))],
        )
        full["parts_sha256"] = part_digests(tmp, full["parts"])
        full = seal_manifest(full)
        check_controller_manifest(tmp, full)  # what load checks, refused before it is written
        with open(tmp / "manifest.json", "w") as fh:
            json.dump(full, fh, indent=2, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def find_bundle_sets(root: str | os.PathLike[str]) -> dict[str, list[Path]]:
    """Candidate bundle-set folders under ``root``: name -> version folders, oldest first."""
    out: dict[str, list[Path]] = {}
    base = Path(root)
    if not base.is_dir():
        return out
    for name_dir in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")):
        versions = sorted(
            (p for p in name_dir.iterdir() if p.is_dir() and not p.name.startswith(".")),
            key=lambda p: p.name,
        )
        if versions:
            out[name_dir.name] = versions
    return out
