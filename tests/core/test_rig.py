"""The rig description: the lab rig file, rig files in general, and the simulator's rig."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketGeometry, DepthMapSpec
from bucketfill.core.rig import LAB_RIG, RIGS_DIR, RigSpec, available_rigs, load_rig
from bucketfill.sim.params import WorldParams


def test_the_lab_rig_file_is_shipped_and_named() -> None:
    assert (RIGS_DIR / "ur10e-lab.json").is_file()
    assert LAB_RIG in available_rigs()


def test_the_lab_rig_holds_the_ur10e_bucket_stroke_box_and_grid() -> None:
    rig = load_rig(LAB_RIG)
    assert rig.bucket == BucketGeometry.lab()
    assert rig.density == 900.0
    assert rig.stroke == 0.36 and rig.drag_step == 0.03 and rig.max_drag_steps == 12
    assert rig.scoop_box == ((0.0, 0.03), (0.0, 0.06), (0.0, 0.06))
    assert rig.theta_start == 0.0 and rig.theta_end == 0.75
    assert rig.spec == DepthMapSpec() and rig.spec.shape == (24, 32)
    assert rig.depth_range == (0.005, 0.06)
    assert rig.world == {"rig": "ur10e"}


def test_the_default_simulated_world_is_the_lab_rig() -> None:
    sim = WorldParams().rig_spec()
    lab = load_rig(LAB_RIG)
    assert dataclasses.replace(sim, world=lab.world) == lab
    assert sim.world == WorldParams().to_dict()


def test_the_simulators_rig_follows_its_parameters() -> None:
    params = dataclasses.replace(WorldParams(), drag_step=0.04, depth_max=0.05)
    spec = DepthMapSpec(rows=12, cols=16)
    rig = params.rig_spec(spec)
    assert rig.drag_step == 0.04 and rig.depth_range == (0.005, 0.05) and rig.spec is spec
    assert RigSpec.from_world_params(params, spec=spec) == rig


def test_a_rig_round_trips_through_its_dictionary_and_json() -> None:
    rig = dataclasses.replace(load_rig(LAB_RIG), world={"rig": "ur10e", "host": "10.0.0.2"})
    again = RigSpec.from_dict(json.loads(json.dumps(rig.to_dict())))
    assert again == rig
    np.testing.assert_array_equal(again.scoop_box_array, rig.scoop_box_array)


def test_a_rig_file_is_read_from_a_path(tmp_path: Path) -> None:
    d = load_rig(LAB_RIG).to_dict()
    d["drag_step"] = 0.02
    path = tmp_path / "bench.json"
    path.write_text(json.dumps(d))
    rig = load_rig(path)
    assert rig.drag_step == 0.02 and rig.max_drag_steps == 18


def test_a_missing_rig_file_names_the_shipped_rigs(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="ur10e-lab"):
        load_rig("no-such-rig")
    with pytest.raises(InputError, match="no rig file"):
        load_rig(tmp_path / "absent.json")


def test_a_rig_file_that_is_not_json_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text("{ not json")
    with pytest.raises(InputError, match="not JSON"):
        load_rig(path)


@pytest.mark.parametrize(("change", "field"), [
    ({"drag_stp": 0.03}, "drag_stp"),
    ({"stroke": "long"}, "stroke"),
    ({"drag_step": 0.5}, "drag_step"),
    ({"scoop_box": [[0.0, 0.03], [0.0, 0.06]]}, "scoop_box"),
    ({"depth_range": [0.06, 0.005]}, "depth_range"),
    ({"bucket": {"width": 0.15}}, "bucket"),
])
def test_a_malformed_rig_description_names_its_field(change: dict, field: str) -> None:
    d = {**load_rig(LAB_RIG).to_dict(), **change}
    with pytest.raises(InputError) as err:
        RigSpec.from_dict(d)
    assert err.value.field == field


def test_a_rig_description_lacking_a_field_is_refused() -> None:
    d = load_rig(LAB_RIG).to_dict()
    del d["theta_end"]
    with pytest.raises(InputError, match="lacks theta_end") as err:
        RigSpec.from_dict(d)
    assert err.value.field == "theta_end"


def _facts(rig: RigSpec) -> dict[str, object]:
    """A rig's description without its world notes."""
    return {k: v for k, v in rig.to_dict().items() if k != "world"}


def test_a_lab_data_set_records_the_whole_rig_and_reads_it_back() -> None:
    lab = load_rig(LAB_RIG)
    manifest = lab.manifest(seed=3)
    world = manifest["world"]
    assert (world["density"], world["stroke"], world["theta_end"]) == (900.0, 0.36, 0.75)
    assert (world["depth_min"], world["depth_max"]) == lab.depth_range
    assert world["rig"] == "ur10e"
    from bucketfill.core.rig import rig_of_dataset

    assert rig_of_dataset(manifest) == lab


def test_a_simulated_data_set_keeps_its_manifest_and_gives_the_worlds_rig_once() -> None:
    from bucketfill.core.rig import TOP_FACTS, WORLD_FACTS, rig_of_dataset
    from bucketfill.core.trials import make_manifest

    params = WorldParams()
    rig = params.rig_spec()
    manifest = rig.manifest(seed=0)
    # as simulated collections have always written it: the world is the parameters alone
    assert manifest == make_manifest(world=params.to_dict(), scoop_box=params.scoop_box_array,
                                     drag_step=params.drag_step,
                                     depth_map=DepthMapSpec().to_dict(),
                                     bucket=params.bucket.to_dict(), seed=0)
    back = rig_of_dataset(manifest)
    assert _facts(back) == _facts(rig)
    assert not (set(WORLD_FACTS) | set(TOP_FACTS)) & set(back.world)  # each fact once
    assert WorldParams.from_rig(back) == params


def test_a_data_set_that_does_not_record_the_rig_is_refused_by_name() -> None:
    from bucketfill.core.rig import rig_of_dataset

    manifest = load_rig(LAB_RIG).manifest(seed=0)
    del manifest["world"]["stroke"]
    with pytest.raises(InputError, match="does not record the rig's stroke") as err:
        rig_of_dataset(manifest)
    assert err.value.field == "stroke"
    with pytest.raises(InputError, match="no world description"):
        rig_of_dataset({"scoop_box": [[0, 1]] * 3})


def test_a_world_of_a_rig_whose_scoop_starts_turned_is_refused() -> None:
    rig = dataclasses.replace(WorldParams().rig_spec(), theta_start=0.2)
    with pytest.raises(InputError, match="starts at rotation 0"):
        WorldParams.from_rig(rig)
