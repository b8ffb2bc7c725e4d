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
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import BundleError
from bucketfill.models.bundle import DIGEST_FIELD, check_seal, read_manifest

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


def _number(manifest: dict[str, Any], key: str) -> float:
    v = manifest.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise BundleError(f"{key} must be a finite number, got {v!r}", field=key)
    return float(v)


def check_controller_manifest(root: Path, manifest: dict[str, Any]) -> None:
    """Verify the top manifest of the bundle set at ``root``: its seal, the digests of its
    parts, and every field's range. Raises :class:`BundleError` naming the first problem."""
    check_seal(manifest, f"{root.name}/manifest.json")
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
    try:
        bounds = np.asarray(manifest.get("action_bounds"), dtype=np.float64)
    except (TypeError, ValueError):
        bounds = np.zeros(0)
    if bounds.shape != (3, 2) or not np.all(np.isfinite(bounds)) or \
            np.any(np.abs(bounds) > ACTION_LIMIT_M) or np.any(bounds[:, 0] > bounds[:, 1]):
        raise BundleError(f"action_bounds must be three [min, max] rows (m) within "
                          f"±{ACTION_LIMIT_M:g} m, got {manifest.get('action_bounds')!r}",
                          field="action_bounds")
    step = _number(manifest, "drag_step")
    lo, hi = DRAG_STEP_RANGE_M
    if not lo <= step <= hi:
        raise BundleError(f"drag_step must be in [{lo:g}, {hi:g}] m, got {step:g}",
                          field="drag_step")
    shape = manifest.get("depth_map_shape")
    lo_side, hi_side = MAP_SIDE_RANGE
    if not isinstance(shape, list) or len(shape) != 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) and lo_side <= v <= hi_side
            for v in shape):
        raise BundleError(f"depth_map_shape must be [rows, cols] of {lo_side} to {hi_side} "
                          f"cells, got {shape!r}", field="depth_map_shape")
    world = manifest.get("world", {})
    if not isinstance(world, dict):
        raise BundleError("world must be a JSON object", field="world")
    for key in ("theta_end", "theta_start"):
        v = world.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not abs(v) <= MAX_ABS_ANGLE_RAD):
            raise BundleError(f"world.{key} must be an angle within ±2π rad, got {v!r}",
                              field=f"world.{key}")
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
