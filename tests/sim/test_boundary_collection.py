"""Collections with boundary scoop actions (ExplorationSettings.boundary_share): the CLI option,
the demo's setting, and the replay of such trials."""

import numpy as np
import pytest
from click.testing import CliRunner

from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.experiments.demo import DemoSettings
from bucketfill.sim.cli import sim
from bucketfill.sim.collector import (
    CollectSettings,
    check_replay,
    collect,
    world_before_scoop,
)
from bucketfill.sim.params import WorldParams


def _on_boundary(u, box):
    return bool(np.any((u == box[:, 0]) | (u == box[:, 1])))


def test_sim_collect_boundary_share_one_puts_every_scoop_on_the_box_boundary(tmp_path):
    res = CliRunner().invoke(sim, ["collect", "--trials", "4", "--seed", "3", "--out",
                                   str(tmp_path / "d"), "--boundary-share", "1",
                                   "--no-progress"])
    assert res.exit_code == 0, res.output
    ds = TrialDataset(tmp_path / "d")
    box = np.asarray(ds.manifest["scoop_box"], dtype=float).reshape(3, 2)
    assert len(ds) == 4
    assert all(_on_boundary(np.asarray(r.u, dtype=float), box) for r in ds)


def test_sim_collect_default_share_draws_uniform_scoops(tmp_path):
    res = CliRunner().invoke(sim, ["collect", "--trials", "3", "--seed", "3", "--out",
                                   str(tmp_path / "d"), "--no-progress"])
    assert res.exit_code == 0, res.output
    ds = TrialDataset(tmp_path / "d")
    box = np.asarray(ds.manifest["scoop_box"], dtype=float).reshape(3, 2)
    assert not any(_on_boundary(np.asarray(r.u, dtype=float), box) for r in ds)


@pytest.mark.parametrize("bad", ["-0.5", "1.5", "nan"])
def test_sim_collect_refuses_a_bad_share(tmp_path, bad):
    res = CliRunner().invoke(sim, ["collect", "--trials", "2", "--out", str(tmp_path / "d"),
                                   "--boundary-share", bad, "--no-progress"])
    assert res.exit_code != 0
    assert isinstance(res.exception, InputError) and "boundary_share" in str(res.exception)
    assert not (tmp_path / "d").exists()


def test_boundary_trials_replay_exactly_from_their_records(tmp_path):
    s = CollectSettings(max_steps=3, boundary_share=1.0)
    collect(tmp_path, 3, seed=4, settings=s, progress=False)
    params = WorldParams()
    for rec in TrialDataset(tmp_path):
        # the world seed does not depend on the share: the default settings rebuild it
        check_replay(rec, world_before_scoop(rec, params, CollectSettings(max_steps=3)))


@pytest.mark.parametrize("bad", [-0.01, 2.0])
def test_demo_settings_refuse_a_bad_share(bad):
    with pytest.raises(InputError, match="boundary_share"):
        DemoSettings(boundary_share=bad)
    assert DemoSettings(boundary_share=0.3).boundary_share == 0.3


@pytest.mark.parametrize("bad", [-0.01, 2.0])
def test_experiment_settings_refuse_a_bad_share(bad):
    from bucketfill.experiments.flywheel import FlywheelSettings
    from bucketfill.experiments.settings import DataSettings

    for make in (DataSettings, FlywheelSettings):
        with pytest.raises(InputError, match="boundary_share"):
            make(boundary_share=bad)


@pytest.mark.parametrize("command", ["closed-loop", "flywheel"])
def test_experiment_cli_refuses_a_bad_share(tmp_path, capsys, command):
    from bucketfill.cli import main

    out = tmp_path / "r"
    code = main(["experiment", command, "--out", str(out), "--boundary-share", "1.5"])
    assert code == 2
    assert "boundary_share" in capsys.readouterr().err
    assert not out.exists()


def test_experiment_data_collection_uses_the_share(tmp_path):
    from bucketfill.experiments.data import ensure_data
    from bucketfill.experiments.settings import DataSettings

    path = ensure_data(tmp_path, None, DataSettings(trials=4, boundary_share=1.0))
    ds = TrialDataset(path)
    box = np.asarray(ds.manifest["scoop_box"], dtype=float).reshape(3, 2)
    assert len(ds) == 4
    assert all(_on_boundary(np.asarray(r.u, dtype=float), box) for r in ds)


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_collection_records_its_design_and_is_not_resumed_with_another(tmp_path):
    out = tmp_path / "d"
    collect(out, 2, seed=3, settings=CollectSettings(boundary_share=0.3), progress=False)
    # the default focus share is recorded with it
    assert TrialDataset(out).manifest["exploration"] == {"boundary_share": 0.3,
                                                         "focus_share": 0.1}
    before = _files(out)
    for other in (CollectSettings(), CollectSettings(boundary_share=0.5),
                  CollectSettings(depth_bins=0, boundary_share=0.3),
                  CollectSettings(boundary_share=0.3, focus_share=0.0)):
        with pytest.raises(InputError) as err:
            collect(out, 4, seed=3, settings=other, progress=False)
        assert "exploration" in str(err.value)
    assert _files(out) == before  # nothing written by the refused resumes
    res = collect(out, 4, seed=3, settings=CollectSettings(boundary_share=0.3), progress=False)
    assert (res.written, res.skipped) == (2, 2)


def test_the_design_before_the_record_adds_nothing_to_the_manifest(tmp_path):
    # data sets collected before the design was recorded (no focus) resume as they did; the
    # default focus is recorded, so such a data set is never resumed with it
    collect(tmp_path / "d", 1, seed=3, settings=CollectSettings(focus_share=0), progress=False)
    assert "exploration" not in TrialDataset(tmp_path / "d").manifest
    assert CollectSettings(focus_share=0).design() == {}
    assert CollectSettings(depth_range=(0.01, 0.04), min_steps=1, focus_share=0).design() == {
        "depth_range": [0.01, 0.04], "min_steps": 1}
    with pytest.raises(InputError, match="exploration") as err:
        collect(tmp_path / "d", 2, seed=3, progress=False)
    # the refusal says which design the data set has and which was asked
    assert "--focus-share 0" in str(err.value) and "'focus_share': 0.1" in str(err.value)
    collect(tmp_path / "e", 1, seed=3, progress=False)
    assert TrialDataset(tmp_path / "e").manifest["exploration"] == {"focus_share": 0.1}


def test_every_boundary_share_option_defaults_to_the_exploration_default():
    from bucketfill.experiments.cli import closed_loop, flywheel
    from bucketfill.experiments.demo import demo

    for cmd in (sim.commands["collect"], closed_loop, flywheel, demo):
        opt = next(p for p in cmd.params if p.name == "boundary_share")
        assert opt.default == CollectSettings().boundary_share == 0.0, cmd.name


def test_every_focus_share_option_defaults_to_the_exploration_default():
    from bucketfill.client.cli import edge
    from bucketfill.experiments.cli import closed_loop, flywheel
    from bucketfill.experiments.demo import DemoSettings, demo
    from bucketfill.experiments.flywheel import FlywheelSettings
    from bucketfill.experiments.settings import DataSettings

    for cmd in (sim.commands["collect"], closed_loop, flywheel, demo, edge.commands["collect"]):
        opt = next(p for p in cmd.params if p.name == "focus_share")
        assert opt.default == CollectSettings().focus_share == 0.1, cmd.name
    for s in (DemoSettings(), FlywheelSettings(), DataSettings()):
        assert s.focus_share == 0.1
