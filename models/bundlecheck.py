"""The integrity and range checks of a controller bundle set's top manifest.

A bundle set (:mod:`bucketfill.models.bundleset`) is one directory: a top ``manifest.json`` and
one sub-bundle per part (``encoder``, ``fill``, ``soil_<j>``), each sealed by
:func:`bucketfill.models.bundle.seal_manifest` (its manifest digest covers its weights). The top
manifest records the digest of every part (``parts_sha256``) and is sealed itself, so its
``manifest_sha256`` is the digest of the whole set: no field of any manifest, and no weight,
changes without the load noticing.

The seal proves the manifest is the one training wrote, not that training wrote sense, so every
field is also range-checked at load (:func:`check_controller_manifest`): lengths in metres, the
shapes the service accepts, names it can route. Each failure is a :class:`BundleError` naming
the field.

The manifest is read in one place, here. Schema version 2 (written now) holds one flat rig
description, ``rig`` (:meth:`bucketfill.core.rig.RigSpec.to_dict`: bucket, density, stroke, drag
step, scoop box, scoop angles, depth-map grid, penetration depths, and the rest of the world
under its ``world``), and the data set's provenance, ``dataset`` (its format, version and
seed); the bundle's action box, drag step and depth-map shape are the rig's. Version 1 stored
the whole data-set manifest under ``world`` (which held its own ``world``) beside top-level
``action_bounds``, ``drag_step`` and ``depth_map_shape``; :func:`flat_manifest` turns it into
version 2 on read (after its seal is checked; the file is left as it is).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import BundleError, InputError
from bucketfill.core.rig import RigSpec, rig_of_dataset
from bucketfill.models.bundle import DIGEST_FIELD, check_seal, read_manifest

#: The controller bundle set's manifest schema written now; :data:`READABLE_VERSIONS` are read.
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
#: Version 1's fields that version 2 keeps in ``rig`` (and ``dataset``).
_V1_FIELDS = ("world", "action_bounds", "drag_step", "depth_map_shape")
#: What the provenance of the data set records of its manifest.
_PROVENANCE = ("format", "version", "seed")

#: Plausible ranges of the top-manifest fields (metres, radians). Far outside any excavator the
#: models are for; a value beyond them is an edit or a bug, not a rig.
DRAG_STEP_RANGE_M = (1e-4, 1.0)
#: The largest |bound| of a scoop action u1..u3 (m) and the smallest width of its box (m).
ACTION_LIMIT_M = 2.0
#: Sides of the depth-map grid (cells), soil-state components, and the scoop end angle (rad).
MAP_SIDE_RANGE = (2, 512)
MAX_SOIL_COMPONENTS = 64
MAX_ABS_ANGLE_RAD = 2 * math.pi
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def part_digests(root: Path, parts: list[str]) -> dict[str, str]:
    """The sealed digest of each part's sub-bundle manifest under ``root``."""
    return {part: str(read_manifest(root / part)[DIGEST_FIELD]) for part in parts}


def flat_manifest(manifest: dict[str, Any]) -> dict[str, Any]:
    """``manifest`` in the flat form of version 2: a version-1 manifest (or a writer's manifest
    that carries the data set's manifest under ``world``) gets ``rig`` and ``dataset`` from the
    data set's manifest instead of its ``world``, ``action_bounds``, ``drag_step`` and
    ``depth_map_shape`` (which must agree with the rig); other fields are kept. A manifest
    already flat is returned as it is. Raises :class:`BundleError` naming the field."""
    if "rig" in manifest and not any(k in manifest for k in _V1_FIELDS):
        return dict(manifest)
    data = manifest.get("world")
    try:
        rig = rig_of_dataset(data)
    except InputError as exc:
        raise BundleError(f"world: {exc.message}", field=f"world.{exc.field}") from None
    checks = (("action_bounds", rig.scoop_box_array, manifest.get("action_bounds")),
              ("drag_step", rig.drag_step, manifest.get("drag_step")),
              ("depth_map_shape", list(rig.spec.shape), manifest.get("depth_map_shape")))
    for key, want, got in checks:
        try:
            same = got is None or bool(np.array_equal(np.asarray(got, dtype=float), want))
        except (TypeError, ValueError):
            same = False
        if not same:
            raise BundleError(f"{key} {got!r} is not the data set's {np.asarray(want).tolist()}",
                              field=key)
    out = {k: v for k, v in manifest.items() if k not in _V1_FIELDS}
    assert isinstance(data, dict)
    out["rig"] = rig.to_dict()
    out["dataset"] = {k: data.get(k) for k in _PROVENANCE}
    if "schema_version" in out:
        out["schema_version"] = SCHEMA_VERSION
    return out


def manifest_rig(manifest: dict[str, Any]) -> RigSpec:
    """The rig of a flat manifest; :class:`BundleError` naming the malformed field."""
    try:
        return RigSpec.from_dict(manifest.get("rig"))
    except InputError as exc:
        raise BundleError(f"rig: {exc.message}", field=f"rig.{exc.field or ''}".rstrip("."))\
            from None


def check_controller_manifest(root: Path, manifest: dict[str, Any],
                              sealed: dict[str, Any] | None = None) -> None:
    """Verify the top manifest of the bundle set at ``root`` (flat, version 2): the seal of the
    manifest as written (``sealed``, default ``manifest`` itself; a version-1 file is checked
    as it is, then read through :func:`flat_manifest`), the digests of its parts, and every
    field's range. Raises :class:`BundleError` naming the first problem."""
    check_seal(manifest if sealed is None else sealed, f"{root.name}/manifest.json")
    for key in ("name", "version"):
        v = manifest.get(key)
        if not isinstance(v, str) or not _NAME.match(v):
            raise BundleError(f"{key} must be a name of letters, digits, '.', '_', '-', got "
                              f"{v!r}", field=key)
    names = manifest.get("soil_names")
    if not isinstance(names, list) or not 1 <= len(names) <= MAX_SOIL_COMPONENTS or \
            not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names):
        raise BundleError(f"soil_names must be 1 to {MAX_SOIL_COMPONENTS} distinct names",
                          field="soil_names")
    rig = manifest_rig(manifest)
    bounds = rig.scoop_box_array
    if np.any(np.abs(bounds) > ACTION_LIMIT_M):
        raise BundleError(f"rig.scoop_box must be three [min, max] rows (m) within "
                          f"±{ACTION_LIMIT_M:g} m, got {bounds.tolist()!r}", field="rig.scoop_box")
    lo, hi = DRAG_STEP_RANGE_M
    if not lo <= rig.drag_step <= hi:
        raise BundleError(f"rig.drag_step must be in [{lo:g}, {hi:g}] m, got {rig.drag_step:g}",
                          field="rig.drag_step")
    lo_side, hi_side = MAP_SIDE_RANGE
    if not all(lo_side <= v <= hi_side for v in rig.spec.shape):
        raise BundleError(f"rig.depth_map must be of {lo_side} to {hi_side} cells a side, got "
                          f"{list(rig.spec.shape)!r}", field="rig.depth_map")
    for key in ("theta_end", "theta_start"):
        v = getattr(rig, key)
        if not abs(v) <= MAX_ABS_ANGLE_RAD:
            raise BundleError(f"rig.{key} must be an angle within ±2π rad, got {v!r}",
                              field=f"rig.{key}")
    if not isinstance(manifest.get("dataset", {}), dict):
        raise BundleError("dataset must be a JSON object", field="dataset")
    for key in ("metrics", "training"):
        if not isinstance(manifest.get(key, {}), dict):
            raise BundleError(f"{key} must be a JSON object", field=key)
    parts = manifest.get("parts")
    if not isinstance(parts, list) or parts[:2] != ["encoder", "fill"] or not all(
            isinstance(p, str) and re.fullmatch(r"soil_[0-9]{1,2}", p) for p in parts[2:]):
        raise BundleError(f"parts must be ['encoder', 'fill', 'soil_0', ...], got {parts!r}",
                          field="parts")
    recorded = manifest.get("parts_sha256")
    if not isinstance(recorded, dict) or sorted(recorded) != sorted(parts):
        raise BundleError("parts_sha256 must hold the digest of every part", field="parts_sha256")
    actual = part_digests(root, parts)
    for part in parts:
        if recorded[part] != actual[part]:
            raise BundleError(f"part {part} is not the one this bundle set was written with "
                              "(its manifest digest differs)", field="parts_sha256")
