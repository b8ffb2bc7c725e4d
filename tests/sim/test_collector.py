import numpy as np
import pytest
from click.testing import CliRunner

from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.sim.cli import sim
from bucketfill.sim.collector import CollectSettings, collect, explained_variance_ratio

SETTINGS = CollectSettings(max_steps=3)


class _Interrupt(Exception):
    pass


def _stop_after(n):
    def hook(i):
        if i == n - 1:
            raise _Interrupt
    return hook


def test_interrupted_collection_resumes_without_duplicates_or_losses(tmp_path):
    full, cut = tmp_path / "full", tmp_path / "cut"
    collect(full, 5, seed=3, settings=SETTINGS, progress=False)
    with pytest.raises(_Interrupt):
        collect(cut, 5, seed=3, settings=SETTINGS, progress=False, on_trial=_stop_after(2))
    assert len(TrialDataset(cut)) == 2
    res = collect(cut, 5, seed=3, settings=SETTINGS, progress=False)
    assert (res.written, res.skipped) == (3, 2)
    a, b = list(TrialDataset(full)), list(TrialDataset(cut))
    assert [r.trial_id for r in b] == [0, 1, 2, 3, 4]
    for ra, rb in zip(a, b, strict=True):
        assert ra.seed == rb.seed and ra.fill_factor == rb.fill_factor
        np.testing.assert_array_equal(ra.maps, rb.maps)


def test_collected_trials_have_one_map_per_step_and_fills_in_range(tmp_path):
    collect(tmp_path, 4, seed=1, settings=SETTINGS, progress=False)
    ds = TrialDataset(tmp_path)
    for rec in ds:
        assert rec.maps.shape == (rec.n_steps + 1, *ds.map_shape)
        assert -0.05 < rec.fill_factor < 1.3
        assert rec.fill_factor == pytest.approx(rec.meta["true_fill_factor"], abs=0.02)
    assert ds.manifest["drag_step"] == pytest.approx(0.03)


def test_negative_trial_count_is_refused(tmp_path):
    with pytest.raises(InputError):
        collect(tmp_path, -1, seed=0, progress=False)


@pytest.mark.slow
def test_two_components_explain_ninety_percent_of_collected_maps(tmp_path):
    collect(tmp_path, 30, seed=5, progress=False)
    ratio = explained_variance_ratio(TrialDataset(tmp_path).all_maps())
    assert ratio[:2].sum() >= 0.9


def test_cli_collect_writes_and_reports(tmp_path):
    out = tmp_path / "ds"
    r = CliRunner().invoke(sim, ["collect", "--trials", "3", "--seed", "0", "--out", str(out),
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "3 trials written" in r.output and "PCA" in r.output
    assert len(TrialDataset(out)) == 3


@pytest.mark.slow
def test_hetero_study_shows_input_dependent_variance():
    r = CliRunner().invoke(sim, ["hetero", "--repeats", "30", "--no-progress"])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if "pairs differ" in x)
    assert int(line.split()[0]) >= 4


def test_stratified_collection_visits_every_depth_bin_and_step_count_once_per_block(tmp_path):
    from bucketfill.core.trials import TrialDataset
    from bucketfill.sim.collector import CollectSettings, collect

    settings = CollectSettings(depth_range=(0.01, 0.03), max_steps=2, depth_bins=2,
                               focus_share=0.0)  # every trial in its stratum
    collect(tmp_path / "d", 12, seed=4, settings=settings, progress=False)
    recs = sorted(TrialDataset(tmp_path / "d"), key=lambda r: r.trial_id)
    cells = [(int(r.drag_depth >= 0.02), r.n_steps) for r in recs]
    for block in (cells[:6], cells[6:]):
        assert sorted(block) == [(b, k) for b in (0, 1) for k in (0, 1, 2)]
    assert all(0.01 <= r.drag_depth <= 0.03 for r in recs)
    assert cells[:6] != cells[6:]  # each block in its own seeded order


def test_a_seeded_collection_gives_exactly_the_pinned_trials(tmp_path):
    # trial seed, depth (m), drag steps, scoop action (m), weighed and true fill, sum of the
    # depth maps (m) of trials 0..2 of a collection seeded 11: the values the collection gave
    # before it ran through the exploration trial of bucketfill.core.exploration (no focus)
    pinned = [
        (4136876978894435649, 0.025691262373680197, 0,
         [0.005800469277370393, 0.05977285504715606, 0.04752315610164813],
         0.3937524746470669, 0.4036515122737241, -6.572859503743752),
        (1272314845828062425, 0.006244719444248749, 0,
         [0.014532367760006095, 0.032982572209223904, 0.0014900833216787257],
         0.25897897068890424, 0.2591182148816884, -24.3879961704009),
        (1334171594198643077, 0.030142421621690625, 2,
         [0.00017730176746455384, 0.03972419983070184, 0.013251784662370857],
         0.5952461833145568, 0.5861735539002974, -2.6426480593545882),
    ]
    collect(tmp_path, 3, seed=11, settings=CollectSettings(max_steps=2, focus_share=0.0),
            progress=False)
    recs = list(TrialDataset(tmp_path))
    assert [r.trial_id for r in recs] == [0, 1, 2]
    for rec, (seed, depth, steps, u, fill, true_fill, map_sum) in zip(recs, pinned, strict=True):
        assert rec.seed == seed
        assert rec.drag_depth == depth and rec.n_steps == steps
        assert rec.u.tolist() == u
        assert rec.fill_factor == fill and rec.meta["true_fill_factor"] == true_fill
        assert float(rec.maps.sum()) == pytest.approx(map_sum, rel=1e-12)
        np.testing.assert_array_equal(rec.drag_lengths, np.full(steps, 0.03))
