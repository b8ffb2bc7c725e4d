"""ExplorationSettings.focus_share: a controlled share of trials drawn in a focus region (by
default scooping straight after a penetration in the deepest fifth of the depth range), the
others exactly the trials share 0 draws."""

import math

import numpy as np
import pytest
from click.testing import CliRunner

from bucketfill.core.errors import InputError
from bucketfill.core.exploration import DEFAULT_FOCUS_SHARE, ExplorationSettings, plan_exploration
from bucketfill.core.trials import TrialDataset
from bucketfill.sim.params import WorldParams

RIG = WorldParams().rig_spec(ExplorationSettings().spec)


def _plans(n, seed, **kw):
    s = ExplorationSettings(**kw)
    return [plan_exploration(i, seed, RIG, s) for i in range(n)]


def test_the_focus_takes_its_share_and_leaves_every_other_trial_as_it_was():
    n, share = 2000, 0.2
    base, foc = _plans(n, 4, focus_share=0.0), _plans(n, 4, focus_share=share)
    moved = [(b, f) for b, f in zip(base, foc, strict=True) if (b.depth, b.steps) != (
        f.depth, f.steps)]
    for b, f in zip(base, foc, strict=True):
        np.testing.assert_array_equal(b.action, f.action)  # the scoop and world are the trial's
        assert (b.seed, b.world_seed) == (f.seed, f.world_seed)
    # a focused trial lands in the deepest fifth of (0.005, 0.05) m and scoops without a drag
    for _, f in moved:
        assert 0.041 - 1e-12 <= f.depth <= 0.05 and f.steps == 0
    # the focus is drawn for `share` of the trials (a trial of the cell itself may keep its
    # place by chance: at most its 1/65 share of them look unmoved)
    sd = math.sqrt(share * (1 - share) / n)
    assert share * (1 - 1 / 65) - 4 * sd < len(moved) / n < share + 4 * sd
    deep0 = sum(1 for p in foc if p.depth >= 0.041 and p.steps == 0)
    assert deep0 > 10 * sum(1 for p in base if p.depth >= 0.041 and p.steps == 0)


def test_an_explicit_focus_region_and_its_drag_steps():
    plans = _plans(600, 2, focus_share=1.0, focus_depth_range=(0.01, 0.02), focus_max_steps=3)
    depths = np.array([p.depth for p in plans])
    steps = np.array([p.steps for p in plans])
    assert depths.min() >= 0.01 and depths.max() <= 0.02
    assert set(steps.tolist()) == {0, 1, 2, 3}
    assert ExplorationSettings(focus_share=0.5).focus_region() == pytest.approx((0.041, 0.05))
    assert ExplorationSettings(focus_share=0.5, depth_bins=0).focus_region() == pytest.approx(
        (0.041, 0.05))


def test_the_focus_is_part_of_the_design_record():
    # share 0 is the design before the record existed (no record); the default share is
    # recorded, so an old data set is never resumed with it
    assert ExplorationSettings(focus_share=0).design() == {}
    assert ExplorationSettings().design() == {"focus_share": DEFAULT_FOCUS_SHARE}
    assert ExplorationSettings(focus_share=0.2).design() == {"focus_share": 0.2}
    d = ExplorationSettings(focus_share=0.1, focus_depth_range=(0.02, 0.03)).design()
    assert d == {"focus_share": 0.1, "focus_depth_range": [0.02, 0.03]}


def test_the_command_line_default_is_the_settings_default():
    from bucketfill.sim.options import focus_share_option

    @focus_share_option
    def f(focus_share):
        return focus_share

    assert DEFAULT_FOCUS_SHARE == 0.1 == ExplorationSettings().focus_share
    assert f.__click_params__[0].default == DEFAULT_FOCUS_SHARE


def test_a_focus_with_more_first_steps_than_allowed_keeps_min_steps():
    plans = _plans(300, 1, focus_share=1.0, min_steps=2)  # focus_max_steps 0 < min_steps
    assert {p.steps for p in plans} == {2}


@pytest.mark.parametrize(("kw", "field"), [
    ({"focus_share": 1.5}, "focus_share"), ({"focus_share": -0.1}, "focus_share"),
    ({"focus_share": True}, "focus_share"), ({"focus_share": "0.1"}, "focus_share"),
    ({"focus_depth_range": (0.03, 0.02)}, "focus_depth_range"),
    ({"focus_depth_range": (0.001, 0.02)}, "focus_depth_range"),
    ({"focus_depth_range": "deep"}, "focus_depth_range"),
    ({"focus_max_steps": -1}, "focus_max_steps"),
    ({"focus_max_steps": 1.5}, "focus_max_steps")])
def test_bad_focus_settings_are_refused(kw, field):
    with pytest.raises(InputError, match=field):
        ExplorationSettings(**kw)


def test_a_focus_beyond_the_rigs_stroke_is_refused():
    s = ExplorationSettings(focus_share=0.1, focus_max_steps=99)
    with pytest.raises(InputError, match="focus_max_steps"):
        s.check(RIG)
    ExplorationSettings(focus_share=0.1, focus_max_steps=3).check(RIG)


def test_sim_collect_focus_share_one_collects_deep_first_scoops(tmp_path):
    from bucketfill.sim.cli import sim

    res = CliRunner().invoke(sim, ["collect", "--trials", "3", "--seed", "3", "--out",
                                   str(tmp_path / "d"), "--focus-share", "1", "--no-progress"])
    assert res.exit_code == 0, res.output
    ds = TrialDataset(tmp_path / "d")
    assert ds.manifest["exploration"] == {"focus_share": 1.0}
    for rec in ds:
        assert len(rec.drag_lengths) == 0
        assert 0.041 <= rec.drag_depth <= 0.05
    bad = CliRunner().invoke(sim, ["collect", "--trials", "1", "--out", str(tmp_path / "e"),
                                   "--focus-share", "2", "--no-progress"])
    assert isinstance(bad.exception, InputError) and "focus_share" in str(bad.exception)
    assert not (tmp_path / "e").exists()
