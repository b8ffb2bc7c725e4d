"""The model registry: the bundle sets under ``MODEL_DIR/<name>/<version>/`` and the active one.

Each name has at most one *active* version: the newest (string order) that loads and passes the
checks of :func:`validate_bundle`. A reload loads and checks the newest version on disk beside the
active one and swaps it in under a lock; a failed load keeps the old one serving and records why.
Readers take a reference to an immutable :class:`LoadedModel`, so a swap never disturbs a request
in progress.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from bucketfill.core.errors import BucketfillError, BundleError
from bucketfill.service.errors import ApiError

if TYPE_CHECKING:
    from bucketfill.models.bundleset import ControllerBundle

logger = logging.getLogger("bucketfill.service")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
#: An absolute path of two or more parts in a message (reduced to its last part in answers).
_ABS_PATH = re.compile(r"(?<![\w.~-])/(?:[^\s/:'\",;()]+/)+([^\s/:'\",;()]+)")

VersionStatus = Literal["active", "not_loaded", "invalid"]


@dataclass(frozen=True)
class LoadedModel:
    """One loaded, checked bundle set."""

    name: str
    version: str
    path: Path
    bundle: ControllerBundle
    loaded_at: str  # ISO 8601, UTC
    load_seconds: float


@dataclass
class VersionRecord:
    """What the registry knows of one version directory."""

    version: str
    status: VersionStatus
    error: str | None = None


@dataclass
class ReloadOutcome:
    """A successful reload: the version now active and the one it replaced (None if new)."""

    model: LoadedModel
    previous_version: str | None


@dataclass
class _Entry:
    versions: dict[str, VersionRecord] = field(default_factory=dict)
    active: LoadedModel | None = None


def valid_name(name: str) -> bool:
    """True for a model or version name the registry accepts (no path tricks)."""
    return bool(_NAME.match(name)) and name not in (".", "..")


def validate_bundle(bundle: ControllerBundle, name: str, version: str) -> None:
    """Check a loaded bundle set before it may serve; raises :class:`BundleError` saying why.

    The checks: its name and version match its directory, the declared shapes are consistent,
    the action box is finite and non-empty, and one fill and one soil prediction at the centre of
    the box (soil state 0, the encoder's mean map) come out finite. The trial predictions also
    warm the models' caches before concurrent requests arrive.
    """
    if bundle.name != name or bundle.version != version:
        raise BundleError(
            f"bundle in {name}/{version} says it is {bundle.name}/{bundle.version}",
            field="manifest",
        )
    n_s = len(bundle.soil_names)
    if n_s < 1:
        raise BundleError("bundle has no soil-state components", field="soil_names")
    bounds = np.asarray(bundle.action_bounds, dtype=float)
    if bounds.shape != (len(bundle.action_names), 2) or not np.all(np.isfinite(bounds)):
        raise BundleError(f"action_bounds must be finite, shape (n_u, 2), got {bounds.shape}")
    if np.any(bounds[:, 0] > bounds[:, 1]):
        raise BundleError("action_bounds has a minimum above its maximum", field="action_bounds")
    if not (math.isfinite(bundle.drag_step) and bundle.drag_step > 0):
        raise BundleError(f"drag_step must be positive, got {bundle.drag_step}", field="drag_step")
    h, w = bundle.depth_map_shape
    if h < 1 or w < 1:
        raise BundleError(f"bad depth_map_shape {bundle.depth_map_shape}", field="depth_map_shape")
    s = np.zeros((1, n_s))
    u = bounds.mean(axis=1)[None, :]
    pred = bundle.predict_fill(s, u, depth=0.0, dragged=0.0)  # a "seed" model ignores both
    values = np.concatenate([np.ravel(pred.mean), np.ravel(pred.var)])
    if values.shape != (2,) or not np.all(np.isfinite(values)) or float(pred.var[0]) < 0:
        raise BundleError("the fill model gives a non-finite prediction at the box centre")
    mean, var = bundle.predict_soil(s, np.array([bundle.drag_step]))
    if np.shape(mean) != (1, n_s) or not np.all(np.isfinite(mean)) or not np.all(
        np.isfinite(var)
    ):
        raise BundleError("the soil models give a non-finite prediction at state 0")
    enc = bundle.encode(np.zeros((1, h, w)))
    if np.shape(enc) != (1, n_s) or not np.all(np.isfinite(enc)):
        raise BundleError("the encoder gives a non-finite or misshaped soil state")


def load_bundle(path: Path) -> ControllerBundle:
    """Load one bundle set from disk (:meth:`ControllerBundle.load`; raises BundleError)."""
    from bucketfill.models.bundleset import ControllerBundle

    return ControllerBundle.load(path)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


class ModelRegistry:
    """Bundle sets by name; the active version of each.

    ``on_activate(name, old_version, new_version)`` is called after each swap (metrics).
    ``loader(path)`` loads one bundle set (default :meth:`ControllerBundle.load`).
    """

    def __init__(
        self,
        root: Path,
        on_activate: Callable[[str, str | None, str], None] | None = None,
        on_load: Callable[[str, bool], None] | None = None,
        loader: Callable[[Path], ControllerBundle] = load_bundle,
    ) -> None:
        self.root = Path(root)
        self._entries: dict[str, _Entry] = {}
        self._lock = threading.Lock()
        self._reload_locks: dict[str, threading.Lock] = {}
        self._on_activate = on_activate
        self._on_load = on_load
        self._loader = loader
        self.loaded = threading.Event()  # set once the first full load has finished
        self.load_error: str | None = None

    def public(self, message: str) -> str:
        """``message`` as clients may see it: files under the model directory named relative to
        it (``excavator/v0002/manifest.json``), any other absolute path cut to its last part
        (``…/name``). The server's log keeps the full text."""
        prefixes = {str(self.root), str(self.root.absolute()), str(self.root.resolve())}
        for prefix in sorted(prefixes, key=len, reverse=True):
            message = re.sub(r"(?<![\w.~/-])" + re.escape(prefix.rstrip("/")) + "/", "",
                             message)
        return _ABS_PATH.sub(lambda m: "…/" + m.group(1), message)

    # ------------------------------------------------------------------ disk
    def _versions_on_disk(self, name: str) -> list[str]:
        directory = self.root / name
        if not directory.is_dir():
            return []
        return sorted(
            (p.name for p in directory.iterdir() if p.is_dir() and valid_name(p.name)),
            reverse=True,
        )

    def _names_on_disk(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and valid_name(p.name))

    def _load_one(self, name: str, version: str) -> LoadedModel:
        path = self.root / name / version
        start = time.perf_counter()
        try:
            bundle = self._loader(path)
            validate_bundle(bundle, name, version)
        except BucketfillError as exc:
            if self._on_load:
                self._on_load(name, False)
            logger.warning("bundle set %s failed to load: %s", path, exc.message)
            raise BundleError(f"{name}/{version}: {self.public(exc.message)}",
                              field=exc.field) from exc
        except Exception as exc:  # a corrupt file can make any library raise
            if self._on_load:
                self._on_load(name, False)
            logger.warning("bundle set %s failed to load: %s: %s", path, type(exc).__name__, exc)
            raise BundleError(
                f"{name}/{version}: {type(exc).__name__}: {self.public(str(exc))}") from exc
        if self._on_load:
            self._on_load(name, True)
        return LoadedModel(
            name=name,
            version=version,
            path=path,
            bundle=bundle,
            loaded_at=_now(),
            load_seconds=time.perf_counter() - start,
        )

    def _reload_lock(self, name: str) -> threading.Lock:
        with self._lock:
            return self._reload_locks.setdefault(name, threading.Lock())

    def _activate(self, model: LoadedModel) -> str | None:
        with self._lock:
            entry = self._entries.setdefault(model.name, _Entry())
            previous = entry.active
            if previous is not None and previous.version in entry.versions:
                entry.versions[previous.version].status = "not_loaded"
            entry.versions[model.version] = VersionRecord(model.version, "active")
            entry.active = model
        old = previous.version if previous else None
        if self._on_activate:
            self._on_activate(model.name, old, model.version)
        return old

    def _record(self, name: str, version: str, status: VersionStatus, error: str | None) -> None:
        with self._lock:
            entry = self._entries.setdefault(name, _Entry())
            entry.versions[version] = VersionRecord(version, status, error)

    def _forget_deleted(self, name: str, on_disk: list[str]) -> None:
        """Drop the records of versions whose directories are gone (the active one stays: it
        serves from memory until another replaces it)."""
        with self._lock:
            entry = self._entries.get(name)
            if entry is None:
                return
            active = entry.active.version if entry.active is not None else None
            for version in list(entry.versions):
                if version not in on_disk and version != active:
                    del entry.versions[version]

    # ------------------------------------------------------------------ loading
    def load_all(self) -> None:
        """Load every name under the root: the newest valid version of each becomes active."""
        try:
            if not self.root.is_dir():
                self.load_error = f"model directory {self.root} does not exist"
                logger.error(self.load_error)
                return
            for name in self._names_on_disk():
                self._load_name(name)
            for name in set(self.names()) - set(self._names_on_disk()):
                self._forget_deleted(name, [])
        finally:
            self.loaded.set()

    def _load_name(self, name: str) -> None:
        with self._reload_lock(name):
            self._forget_deleted(name, self._versions_on_disk(name))
            for version in self._versions_on_disk(name):
                self._record(name, version, "not_loaded", None)
            activated = False
            for version in self._versions_on_disk(name):
                if activated:
                    break
                try:
                    model = self._load_one(name, version)
                except BundleError as exc:
                    logger.warning("skipping invalid bundle set: %s", exc.message)
                    self._record(name, version, "invalid", exc.message)
                    continue
                self._activate(model)
                activated = True
                logger.info("model %s version %s active", name, version)

    def reload(self, name: str) -> ReloadOutcome:
        """Load the newest version of ``name`` on disk beside the active one and swap it in.

        Raises :class:`ApiError` 404 when the name is unknown both here and on disk, and 409
        (code ``reload_failed``) when the load or its checks fail; the old version keeps serving.
        """
        if not valid_name(name):
            raise ApiError(404, "model_not_found", f"no model named {name!r}", "name")
        with self._reload_lock(name):
            versions = self._versions_on_disk(name)
            self._forget_deleted(name, versions)
            with self._lock:
                entry = self._entries.get(name)
                current = entry.active if entry else None
            if not versions:
                if current is None:
                    raise ApiError(404, "model_not_found", f"no model named {name!r}", "name")
                raise ApiError(
                    409,
                    "reload_failed",
                    f"no versions of {name!r} found in the model directory; "
                    f"version {current.version} keeps serving",
                    "name",
                )
            newest = versions[0]
            for version in versions:
                with self._lock:
                    known = version in self._entries.get(name, _Entry()).versions
                if not known:
                    self._record(name, version, "not_loaded", None)
            try:
                model = self._load_one(name, newest)
            except BundleError as exc:
                self._record(name, newest, "invalid", exc.message)
                keeps = (
                    f"; version {current.version} keeps serving"
                    if current
                    else "; no version is serving"
                )
                raise ApiError(409, "reload_failed", exc.message + keeps, exc.field) from exc
            previous = self._activate(model)
            logger.info("model %s reloaded: %s -> %s", name, previous, model.version)
            return ReloadOutcome(model=model, previous_version=previous)

    def reload_all(self) -> dict[str, str]:
        """Reload every name on disk (SIGHUP); returns name -> 'ok' or the reason it failed."""
        outcome: dict[str, str] = {}
        for name in sorted(set(self._names_on_disk()) | set(self.names())):
            try:
                self.reload(name)
                outcome[name] = "ok"
            except ApiError as exc:
                logger.error("reload of %s failed: %s", name, exc.message)
                outcome[name] = exc.message
        return outcome

    # ------------------------------------------------------------------ reading
    @property
    def ready(self) -> bool:
        """True once the first load finished and at least one model is active."""
        return self.loaded.is_set() and bool(self.active_models())

    def names(self) -> list[str]:
        """Every name the registry knows (active or not), sorted."""
        with self._lock:
            return sorted(self._entries)

    def active_models(self) -> list[LoadedModel]:
        """The active model of each name, sorted by name."""
        with self._lock:
            return [
                e.active for _, e in sorted(self._entries.items()) if e.active is not None
            ]

    def versions(self, name: str) -> list[VersionRecord]:
        """The version records of ``name``, newest first (empty if unknown)."""
        with self._lock:
            entry = self._entries.get(name)
            if entry is None:
                return []
            return [
                VersionRecord(v.version, v.status, v.error)
                for _, v in sorted(entry.versions.items(), reverse=True)
            ]

    def get(self, name: str | None) -> LoadedModel:
        """The active model of ``name`` (None: the first active one by name).

        Raises :class:`ApiError` 503 ``not_ready`` while nothing is loaded and 404
        ``model_not_found`` for a name without an active version.
        """
        active = self.active_models()
        if name is None:
            if not active:
                raise ApiError(503, "not_ready", self.not_ready_reason())
            return active[0]
        with self._lock:
            entry = self._entries.get(name)
            model = entry.active if entry else None
        if model is None:
            if not active:
                raise ApiError(503, "not_ready", self.not_ready_reason())
            known = ", ".join(m.name for m in active)
            raise ApiError(
                404, "model_not_found", f"no active model named {name!r} (active: {known})", "model"
            )
        return model

    def not_ready_reason(self) -> str:
        """Why the registry is not ready, in a sentence."""
        if not self.loaded.is_set():
            return "models are still loading"
        if self.load_error:
            return self.public(self.load_error)
        invalid = [
            f"{name}/{r.version}: {r.error}"
            for name in self.names()
            for r in self.versions(name)
            if r.status == "invalid"
        ]
        if invalid:
            return "no valid model bundle set: " + "; ".join(invalid)
        return "no model bundle sets found in the model directory"

    def describe(self) -> dict[str, Any]:
        """A summary for logs: name -> active version."""
        return {m.name: m.version for m in self.active_models()}
