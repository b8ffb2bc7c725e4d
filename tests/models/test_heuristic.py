"""The volume-swept heuristic of Singh & Simmons on hand-made beds."""

import numpy as np
import pytest
import torch

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketGeometry, DepthMapSpec
from bucketfill.models.heuristic import HeuristicSettings, SweptVolumeHeuristic

# A rectangular bucket interior whose edges lie on the cell boundaries of the grid below, so the
# grid computes the swept volume exactly: x in [-0.03, 0.05], z in [-0.04, 0.04], 0.15 m wide.
BOX_BUCKET = BucketGeometry(
    profile=np.array([[0.05, -0.04], [-0.03, -0.04], [-0.03, 0.04], [0.05, 0.04]]),
    width=0.15,
    heel_index=1,
)
SPEC = DepthMapSpec(x_min=-0.03, x_max=0.21, y_min=-0.09, y_max=0.09, rows=24, cols=36)


def _translating(**kw):
    return SweptVolumeHeuristic(
        BOX_BUCKET, SPEC, theta_end=0.0, z_range=(-0.1, 0.1), settings=HeuristicSettings(**kw)
    )


def test_swept_volume_of_a_translating_bucket_through_a_flat_bed_is_exact():
    h = _translating()
    flat = np.zeros(SPEC.shape)  # the bed surface at the bucket centre's height
    # pure forward motion by 0.03 m: swept x in [-0.03, 0.08], soil below z = 0 down to -0.04
    vol = h.swept_volume(flat, [0.0, 0.03, 0.0])
    assert vol == pytest.approx(0.11 * 0.04 * 0.15, rel=1e-12)


def test_swept_volume_without_motion_is_the_soil_inside_the_bucket():
    h = _translating()
    bed = np.full(SPEC.shape, 0.02)
    assert h.swept_volume(bed, [0.0, 0.0, 0.0]) == pytest.approx(0.08 * 0.06 * 0.15, rel=1e-12)
    assert h.predict(bed, [0, 0, 0]) == pytest.approx(0.06 / 0.08)


def test_a_bed_below_the_bucket_gives_nothing():
    h = _translating()
    assert h.swept_volume(np.full(SPEC.shape, -0.06), [0.0, 0.05, 0.0]) == 0.0


def test_smooth_sweep_agrees_with_the_exact_sweep_away_from_edges():
    h = _translating()
    bed = np.full(SPEC.shape, 0.015)
    W = torch.as_tensor(h.soil_weights(bed))
    soft = float(h.soft_fill(W, torch.tensor([[0.0, 0.03, 0.0]], dtype=torch.float64))[0])
    assert soft == pytest.approx(h.predict(bed, [0.0, 0.03, 0.0]), rel=0.05)


def test_the_lab_bucket_sweeps_more_when_it_digs_deeper():
    h = SweptVolumeHeuristic(BucketGeometry.lab(), DepthMapSpec(), theta_end=0.75)
    flat = np.zeros(DepthMapSpec().shape)
    shallow = h.predict(flat, [0.0, 0.0, 0.0])
    deep = h.predict(flat, [0.04, 0.08, 0.04])
    assert 0 < shallow < deep


def test_optimiser_picks_the_scoop_closest_to_the_target():
    h = _translating()
    flat = np.zeros(SPEC.shape)
    bounds = np.array([[0.0, 0.0], [0.0, 0.08], [0.0, 0.0]])
    res = h.optimise_scoop(flat, 0.9, bounds)[0]
    # fill of a forward stroke u2: (0.08 + u2) * 0.04 / (0.08 * 0.08) -> 0.9 is not reachable
    # below u2 = 0 (fill 0.5 at rest); 0.9 needs u2 = 0.064
    assert res.action[1] == pytest.approx(0.064, abs=0.08 / 8 / 2 + 1e-9)
    assert abs(res.mean - 0.9) <= 0.04
    assert res.cost == pytest.approx((res.mean - 0.9) ** 2)


def test_decide_drags_while_the_target_is_out_of_reach_and_scoops_once_it_is_not():
    h = _translating()
    bounds = np.array([[0.0, 0.0], [0.0, 0.02], [0.0, 0.0]])
    low = np.full(SPEC.shape, -0.035)
    assert h.decide(low, 0.65, 0.3, 0.03, bounds)[0] == "drag"
    assert h.decide(low, 0.65, 0.01, 0.03, bounds)[0] == "scoop"  # no stroke left
    assert h.decide(np.full(SPEC.shape, 0.012), 0.65, 0.3, 0.03, bounds)[0] == "scoop"


def test_wrong_map_shape_is_refused():
    h = _translating()
    with pytest.raises(InputError) as err:
        h.predict(np.zeros((3, 3)), [0, 0, 0])
    assert err.value.field == "depth_map"


def test_a_concave_bucket_is_refused():
    concave = BucketGeometry(
        profile=np.array([[0.05, -0.04], [0.0, 0.0], [-0.03, -0.04], [-0.03, 0.04], [0.05, 0.04]]),
        width=0.1,
        heel_index=2,
    )
    with pytest.raises(InputError):
        SweptVolumeHeuristic(concave, SPEC, theta_end=0.5)
