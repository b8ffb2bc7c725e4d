"""The controller bundle set's manifest: sealed by the set's digest (its parts' digests
included) and range-checked at load, on copies of the session's real bundle set."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from service_fixtures import NAME, VERSION

from bucketfill.core.errors import BundleError
from bucketfill.models.bundle import seal_manifest
from bucketfill.models.bundleset import ControllerBundle


@pytest.fixture()
def copy(tmp_path: Path, bundle_root: Path) -> Path:
    return Path(shutil.copytree(bundle_root / NAME / VERSION, tmp_path / VERSION))


def _edit(path: Path, change: Callable[[dict[str, Any]], None], *, reseal: bool) -> None:
    file = path / "manifest.json"
    manifest = json.loads(file.read_text())
    change(manifest)
    file.write_text(json.dumps(seal_manifest(manifest) if reseal else manifest))


def _set(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    return lambda m: m.__setitem__(key, value)


def test_a_sound_copy_loads(copy: Path) -> None:
    assert ControllerBundle.load(copy).drag_step > 0


def test_a_drag_step_edited_into_the_manifest_is_refused(copy: Path) -> None:
    _edit(copy, _set("drag_step", 1e-300), reseal=False)
    with pytest.raises(BundleError, match=r"manifest\.json: the manifest does not match its "
                                          "manifest_sha256"):
        ControllerBundle.load(copy)


def test_a_manifest_stripped_of_its_seal_is_refused(copy: Path) -> None:
    _edit(copy, lambda m: m.pop("manifest_sha256"), reseal=False)
    with pytest.raises(BundleError, match="carries no manifest_sha256"):
        ControllerBundle.load(copy)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("drag_step", 1e-300, r"drag_step must be in \[0.0001, 1\] m, got 1e-300"),
    ("drag_step", 5.0, r"drag_step must be in \[0.0001, 1\] m, got 5"),
    ("action_bounds", [[-1e300, 1e300]] * 3, r"action_bounds must be three \[min, max\] rows"),
    ("depth_map_shape", [24, 100000], r"depth_map_shape must be \[rows, cols\] of 2 to 512"),
    ("soil_names", ["pc1", "pc1"], "soil_names must be 1 to 64 distinct names"),
    ("version", "../v0002", "version must be a name"),
    ("parts", ["fill", "encoder"], r"parts must be \['encoder', 'fill', 'soil_0', \.\.\.\]"),
])
def test_every_field_is_range_checked_even_under_a_valid_seal(
        copy: Path, key: str, value: Any, message: str) -> None:
    _edit(copy, _set(key, value), reseal=True)
    with pytest.raises(BundleError, match=message) as err:
        ControllerBundle.load(copy)
    assert err.value.field == key


def test_a_part_replaced_by_another_sealed_part_is_refused(copy: Path) -> None:
    # the fill model's own manifest edited and sealed again: the set's digest still differs
    _edit(copy / "fill", _set("metrics", {"edited": True}), reseal=True)
    with pytest.raises(BundleError, match="part fill is not the one this bundle set was "
                                          "written with"):
        ControllerBundle.load(copy)
