"""Bundles on disk: a directory holding safetensors weights and a JSON manifest.

A small reusable layer (used by the GP models, the PCA encoder and the controller bundle set):

- :func:`write_bundle(dir, kind, arrays, manifest)` writes ``weights.safetensors`` (numpy arrays
  by name) and ``manifest.json`` (the caller's manifest plus the reserved fields below) into a
  temporary sibling directory and renames it into place, so a reader never sees half a bundle.
- :func:`read_bundle(dir, expected_kind)` returns ``(arrays, manifest)`` or raises
  :class:`~bucketfill.core.errors.BundleError` naming the problem: missing directory or file,
  unreadable or non-object JSON, another schema version, another kind, a weights file whose
  sha256 differs from the manifest's (truncated or edited), arrays whose names, dtypes, shapes or
  per-array sha256 disagree with the manifest.

Loading never runs code: safetensors and JSON only, no pickle.

Reserved manifest fields (written by this module, refused in the caller's manifest):
``schema_version``, ``kind``, ``created_at`` (UTC ISO 8601), ``library_versions``, ``arrays``
({name: {dtype, shape, sha256}}), ``weights_file``, ``weights_sha256``, ``manifest_sha256``.

``manifest_sha256`` seals the manifest: the sha256 of its canonical JSON (sorted keys, no
spaces) without that field (:func:`manifest_digest`). The weights are covered through
``weights_sha256``, so the seal is the bundle's one digest; an edited manifest (a changed
number, a removed field) no longer matches it and the bundle is refused.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib.metadata
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import safetensors.numpy

from bucketfill.core.errors import BundleError, InputError

SCHEMA_VERSION = 1
MANIFEST_FILE = "manifest.json"
WEIGHTS_FILE = "weights.safetensors"
DIGEST_FIELD = "manifest_sha256"
RESERVED = frozenset({"schema_version", "kind", "created_at", "library_versions", "arrays",
                      "weights_file", "weights_sha256", DIGEST_FIELD})
_LIBRARIES = ("bucketfill", "torch", "gpytorch", "numpy", "scipy", "safetensors")


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def manifest_digest(manifest: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of ``manifest`` without its ``manifest_sha256`` field.

    Raises ``ValueError`` for a manifest that is not strict JSON (NaN, infinities)."""
    body = {k: v for k, v in manifest.items() if k != DIGEST_FIELD}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False,
                      ensure_ascii=True)
    return _sha256_bytes(text.encode("ascii"))


def seal_manifest(manifest: dict[str, Any]) -> dict[str, Any]:
    """``manifest`` with its ``manifest_sha256`` (see :func:`manifest_digest`)."""
    return {**manifest, DIGEST_FIELD: manifest_digest(manifest)}


def check_seal(manifest: dict[str, Any], where: str) -> None:
    """Raise ``BundleError`` unless ``manifest`` carries the digest of its own content."""
    got = manifest.get(DIGEST_FIELD)
    if not isinstance(got, str):
        raise BundleError(f"{where}: the manifest carries no {DIGEST_FIELD} (written before "
                          "manifests were sealed, or edited): write the bundle again")
    try:
        want = manifest_digest(manifest)
    except (TypeError, ValueError):
        want = None
    if got != want:
        raise BundleError(f"{where}: the manifest does not match its {DIGEST_FIELD} (edited "
                          "or damaged)")


def array_sha256(array: np.ndarray) -> str:
    """sha256 of an array's C-order bytes."""
    return _sha256_bytes(np.asarray(array).tobytes(order="C"))


def library_versions() -> dict[str, str]:
    """Installed versions of the libraries a bundle depends on."""
    out = {}
    for name in _LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def write_bundle(
    path: str | os.PathLike[str],
    kind: str,
    arrays: dict[str, np.ndarray],
    manifest: dict[str, Any],
) -> Path:
    """Write a bundle directory atomically; returns its path.

    Args:
        path: the bundle directory. If it exists it must be an earlier bundle (it holds a
            manifest.json) or empty; it is replaced only once the new bundle is complete.
        kind: what the bundle holds ("vhgpr", "homoscedastic", "pca_encoder", ...).
        arrays: name -> numpy array (numeric dtypes; float64 for model parameters).
        manifest: JSON-serialisable fields; keys in ``RESERVED`` are refused.

    Raises ``InputError`` for a bad kind, bad arrays, reserved or non-JSON manifest fields or a
    target that is a non-empty non-bundle directory (nothing is written then).
    """
    if not isinstance(kind, str) or not kind:
        raise InputError("bundle kind must be a non-empty string", field="kind")
    clash = RESERVED & set(manifest)
    if clash:
        raise InputError(f"manifest uses reserved fields {sorted(clash)}", field="manifest")
    target = Path(path)
    if target.exists():
        if not target.is_dir():
            raise InputError(f"{target} exists and is not a directory", field="path")
        if any(target.iterdir()) and not (target / MANIFEST_FILE).is_file():
            raise InputError(f"{target} is a non-empty directory that is not a bundle; "
                             "refusing to overwrite it", field="path")
    clean: dict[str, np.ndarray] = {}
    for name, value in arrays.items():
        arr = np.asarray(value)
        if not arr.flags.c_contiguous:
            arr = arr.copy(order="C")
        if arr.dtype.kind not in "biuf":
            raise InputError(f"array {name!r} has unsupported dtype {arr.dtype}", field=name)
        clean[name] = arr
    described = {
        name: {"dtype": str(arr.dtype), "shape": list(arr.shape), "sha256": array_sha256(arr)}
        for name, arr in clean.items()
    }
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        weights = tmp / WEIGHTS_FILE
        safetensors.numpy.save_file(clean, str(weights))
        full = {
            "schema_version": SCHEMA_VERSION,
            "kind": kind,
            "created_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "library_versions": library_versions(),
            "weights_file": WEIGHTS_FILE,
            "weights_sha256": _sha256_bytes(weights.read_bytes()),
            "arrays": described,
            **manifest,
        }
        try:
            text = json.dumps(seal_manifest(full), indent=2, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise InputError(f"manifest is not JSON-serialisable: {exc}", field="manifest") from exc
        (tmp / MANIFEST_FILE).write_text(text + "\n", encoding="utf-8")
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            old.rmdir()
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a bundle directory (schema checked), without reading the weights."""
    root = Path(path)
    if not root.is_dir():
        raise BundleError(f"bundle directory {root} does not exist")
    mpath = root / MANIFEST_FILE
    if not mpath.is_file():
        raise BundleError(f"bundle {root} has no {MANIFEST_FILE}")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{mpath} is not valid JSON (truncated or edited?): {exc}") from exc
    if not isinstance(manifest, dict):
        raise BundleError(f"{mpath} does not hold a JSON object")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise BundleError(
            f"bundle {root} has schema version {version!r}; this bucketfill reads "
            f"version {SCHEMA_VERSION}"
        )
    check_seal(manifest, str(mpath))
    return manifest


def read_bundle(
    path: str | os.PathLike[str], expected_kind: str
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read and verify a bundle directory; returns (arrays, manifest).

    Raises ``BundleError`` naming the problem (see the module docstring).
    """
    root = Path(path)
    manifest = read_manifest(root)
    kind = manifest.get("kind")
    if kind != expected_kind:
        raise BundleError(f"bundle {root} holds a {kind!r}, expected a {expected_kind!r}")
    described = manifest.get("arrays")
    if not isinstance(described, dict):
        raise BundleError(f"bundle {root} manifest has no 'arrays' table")
    weights = root / str(manifest.get("weights_file", WEIGHTS_FILE))
    if not weights.is_file():
        raise BundleError(f"bundle {root} has no weights file {weights.name}")
    data = weights.read_bytes()
    if _sha256_bytes(data) != manifest.get("weights_sha256"):
        raise BundleError(f"weights file {weights} does not match the manifest's sha256 "
                          "(truncated or edited)")
    try:
        arrays = safetensors.numpy.load(data)
    except (safetensors.SafetensorError, ValueError, OSError) as exc:
        raise BundleError(f"weights file {weights} cannot be read: {exc}") from exc
    if set(arrays) != set(described):
        missing = sorted(set(described) - set(arrays))
        extra = sorted(set(arrays) - set(described))
        raise BundleError(f"bundle arrays disagree with the manifest: missing {missing}, "
                          f"unlisted {extra}")
    for name, arr in arrays.items():
        spec = described[name]
        if not isinstance(spec, dict):
            raise BundleError(f"manifest entry for array {name!r} is not an object")
        if str(arr.dtype) != spec.get("dtype") or list(arr.shape) != spec.get("shape"):
            raise BundleError(
                f"array {name!r} is {arr.dtype}{list(arr.shape)} but the manifest says "
                f"{spec.get('dtype')}{spec.get('shape')}"
            )
        if array_sha256(arr) != spec.get("sha256"):
            raise BundleError(f"array {name!r} does not match its sha256 in the manifest")
    return arrays, manifest
