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


def _set_path(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """Set ``value`` at a dotted ``path`` of the manifest (``rig.depth_map.cols``)."""
    *parents, last = path.split(".")

    def change(m: dict[str, Any]) -> None:
        for key in parents:
            m = m[key]
        m[last] = value
    return change


@pytest.mark.parametrize(("path", "value", "message", "field"), [
    ("rig.drag_step", 1e-300, r"rig.drag_step must be in \[0.0001, 1\] m, got 1e-300",
     "rig.drag_step"),
    ("rig.drag_step", 5.0, r"rig: drag_step must not exceed the stroke", "rig.drag_step"),
    ("rig.scoop_box", [[-1e300, 1e300]] * 3, r"rig.scoop_box must be three \[min, max\] rows",
     "rig.scoop_box"),
    ("rig.depth_map.cols", 100000, r"rig.depth_map must be of 2 to 512 cells a side",
     "rig.depth_map"),
    ("rig.theta_end", 100.0, r"rig.theta_end must be an angle within ±2π rad", "rig.theta_end"),
    ("rig.stroke", None, r"rig: stroke must be a finite number", "rig.stroke"),
    ("rig.wheels", 4, r"rig: unknown rig field\(s\): wheels", "rig.wheels"),
    ("soil_names", ["pc1", "pc1"], "soil_names must be 1 to 64 distinct names", "soil_names"),
    ("version", "../v0002", "version must be a name", "version"),
    ("parts", ["fill", "encoder"], r"parts must be \['encoder', 'fill', 'soil_0', \.\.\.\]",
     "parts"),
])
def test_every_field_is_range_checked_even_under_a_valid_seal(
        copy: Path, path: str, value: Any, message: str, field: str) -> None:
    _edit(copy, _set_path(path, value), reseal=True)
    with pytest.raises(BundleError, match=message) as err:
        ControllerBundle.load(copy)
    assert err.value.field == field


def test_the_manifest_holds_one_flat_rig_and_the_data_sets_provenance(copy: Path) -> None:
    manifest = json.loads((copy / "manifest.json").read_text())
    assert manifest["schema_version"] == 2
    assert not {"world", "action_bounds", "drag_step", "depth_map_shape"} & set(manifest)
    rig = manifest["rig"]
    assert set(rig) == {"bucket", "density", "stroke", "drag_step", "scoop_box", "theta_start",
                        "theta_end", "depth_map", "depth_range", "world"}
    # the simulator's other parameters, none of the rig's facts again
    assert not {"drag_step", "scoop_box", "bucket", "stroke", "depth_max"} & set(rig["world"])
    assert manifest["dataset"]["format"] == "bucketfill-trials"
    bundle = ControllerBundle.load(copy)
    assert bundle.drag_step == rig["drag_step"] == bundle.rig.drag_step
    assert bundle.action_bounds.tolist() == rig["scoop_box"]
    assert list(bundle.depth_map_shape) == [rig["depth_map"]["rows"], rig["depth_map"]["cols"]]


def test_a_part_replaced_by_another_sealed_part_is_refused(copy: Path) -> None:
    # the fill model's own manifest edited and sealed again: the set's digest still differs
    _edit(copy / "fill", _set("metrics", {"edited": True}), reseal=True)
    with pytest.raises(BundleError, match="part fill is not the one this bundle set was "
                                          "written with"):
        ControllerBundle.load(copy)


V1 = Path(__file__).parent / "data" / "controller-bundle-v1"
"""A bundle set written by bucketfill before the flat manifest (schema version 1: the data set's
manifest under ``world``, which holds the simulator's parameters under its own ``world``)."""


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_a_version_1_bundle_is_read_through_the_migration_and_left_as_it_is() -> None:
    before = _tree_bytes(V1)
    old = json.loads((V1 / "manifest.json").read_text())
    assert old["schema_version"] == 1 and "rig" not in old
    bundle = ControllerBundle.load(V1)
    assert _tree_bytes(V1) == before  # migrated on read, never written
    assert bundle.manifest["schema_version"] == 2 and "world" not in bundle.manifest
    assert bundle.drag_step == old["drag_step"] == old["world"]["drag_step"]
    assert bundle.action_bounds.tolist() == old["action_bounds"] == old["world"]["scoop_box"]
    assert list(bundle.depth_map_shape) == old["depth_map_shape"]
    assert bundle.rig.theta_end == old["world"]["world"]["theta_end"]
    assert bundle.rig.depth_range == (old["world"]["world"]["depth_min"],
                                      old["world"]["world"]["depth_max"])
    assert bundle.manifest["dataset"] == {"format": "bucketfill-trials", "version": 1,
                                          "seed": old["world"]["seed"]}
    assert bundle.manifest["metrics"] == old["metrics"]
    pred = bundle.predict_fill([[0.0] * bundle.n_soil], [bundle.action_bounds.mean(axis=1)],
                               depth=0.02, dragged=0.0)
    assert pred.mean.shape == (1,) and float(pred.var[0]) > 0


def test_a_version_1_bundle_whose_rig_disagrees_with_its_model_facts_is_refused(
        tmp_path: Path) -> None:
    copy = Path(shutil.copytree(V1, tmp_path / "v1"))
    _edit(copy, _set_path("world.drag_step", 0.05), reseal=True)
    with pytest.raises(BundleError, match=r"drag_step 0.03 is not the data set's 0.05") as err:
        ControllerBundle.load(copy)
    assert err.value.field == "drag_step"


def test_an_edited_version_1_bundle_is_refused_by_its_seal(tmp_path: Path) -> None:
    copy = Path(shutil.copytree(V1, tmp_path / "v1"))
    _edit(copy, _set_path("world.world.theta_end", 0.5), reseal=False)
    with pytest.raises(BundleError, match="does not match its manifest_sha256"):
        ControllerBundle.load(copy)
