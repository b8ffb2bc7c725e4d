import json

import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketGeometry, DepthMapSpec
from bucketfill.core.trials import (
    INDEX,
    TrialDataset,
    TrialRecord,
    TrialWriter,
    make_manifest,
    trial_seed,
)

SPEC = DepthMapSpec(rows=4, cols=5)


def _manifest(seed=0):
    return make_manifest(world={"note": "test"}, scoop_box=[[0, 1], [0, 1], [0, 1]],
                         drag_step=0.03, depth_map=SPEC.to_dict(),
                         bucket=BucketGeometry.lab().to_dict(), seed=seed)


def _record(i, k=3):
    rng = np.random.default_rng(i)
    return TrialRecord(trial_id=i, seed=100 + i, drag_depth=0.02, drag_lengths=np.full(k, 0.03),
                       maps=rng.normal(size=(k + 1, 4, 5)), u=np.array([0.01, 0.02, 0.03]),
                       fill_factor=0.1 * i, meta={"i": i})


def test_records_round_trip_through_the_directory(tmp_path):
    w = TrialWriter(tmp_path, _manifest())
    for i in range(3):
        w.append(_record(i))
    ds = TrialDataset(tmp_path)
    assert len(ds) == 3
    back = list(ds)
    for i, rec in enumerate(back):
        np.testing.assert_array_equal(rec.maps, _record(i).maps)
        assert rec.fill_factor == pytest.approx(0.1 * i)
        assert rec.meta == {"i": i}
        assert rec.seed == 100 + i


def test_scoop_data_takes_the_last_map_of_each_trial(tmp_path):
    w = TrialWriter(tmp_path, _manifest())
    for i in range(2):
        w.append(_record(i))
    maps, u, y = TrialDataset(tmp_path).to_scoop_data()
    assert maps.shape == (2, 4, 5) and u.shape == (2, 3)
    np.testing.assert_array_equal(maps[1], _record(1).maps[-1])
    np.testing.assert_allclose(y, [0.0, 0.1])


def test_truncated_last_index_line_is_ignored_and_rewritten(tmp_path):
    w = TrialWriter(tmp_path, _manifest())
    w.append(_record(0))
    w.append(_record(1))
    index = tmp_path / INDEX
    data = index.read_bytes()
    index.write_bytes(data[: len(data) - 20])  # a crash mid-line
    assert len(TrialDataset(tmp_path)) == 1
    w2 = TrialWriter(tmp_path, _manifest())
    assert w2.completed_ids() == {0}
    w2.append(_record(1))
    ds = TrialDataset(tmp_path)
    assert [r.trial_id for r in ds] == [0, 1]
    assert all(json.loads(line) for line in index.read_text().splitlines())


def test_duplicate_trial_is_refused(tmp_path):
    w = TrialWriter(tmp_path, _manifest())
    w.append(_record(0))
    with pytest.raises(InputError, match="already"):
        w.append(_record(0))
    assert len(TrialDataset(tmp_path)) == 1


def test_reopening_with_another_manifest_is_refused(tmp_path):
    TrialWriter(tmp_path, _manifest(seed=0))
    with pytest.raises(InputError, match="different manifest"):
        TrialWriter(tmp_path, _manifest(seed=1))


def test_wrong_map_shape_is_refused_and_stores_nothing(tmp_path):
    w = TrialWriter(tmp_path, _manifest())
    bad = TrialRecord(trial_id=0, seed=0, drag_depth=0.02, drag_lengths=np.zeros(0),
                      maps=np.zeros((1, 3, 3)), u=np.zeros(3), fill_factor=0.0)
    with pytest.raises(InputError, match="maps"):
        w.append(bad)
    assert len(TrialDataset(tmp_path)) == 0


def test_record_with_mismatched_map_count_is_refused():
    with pytest.raises(InputError, match="k\\+1"):
        TrialRecord(trial_id=0, seed=0, drag_depth=0.02, drag_lengths=np.full(2, 0.03),
                    maps=np.zeros((2, 4, 5)), u=np.zeros(3), fill_factor=0.0)


def test_corrupted_trial_file_is_reported(tmp_path):
    w = TrialWriter(tmp_path, _manifest())
    w.append(_record(0))
    f = tmp_path / "trials" / "000000.npz"
    f.write_bytes(f.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(InputError, match="checksum"):
        list(TrialDataset(tmp_path))


def test_directory_without_manifest_is_not_a_dataset(tmp_path):
    with pytest.raises(InputError, match="not a trial data set"):
        TrialDataset(tmp_path)


def test_trial_seeds_are_distinct_and_reproducible():
    seeds = {trial_seed(7, i) for i in range(1000)}
    assert len(seeds) == 1000
    assert trial_seed(7, 3) == trial_seed(7, 3) != trial_seed(8, 3)
