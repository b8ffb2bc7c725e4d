"""The volume-swept heuristic's torch part: the smooth sweep and the refined scoop.

The numpy heuristic (sweep, drag soil model, decision) is tested in tests/core/test_heuristic.py.
"""

import numpy as np
import pytest
import torch

from bucketfill.core import heuristic as core_heuristic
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


def test_the_torch_heuristic_is_the_numpy_one_with_the_smooth_sweep() -> None:
    h = _translating()
    assert isinstance(h, core_heuristic.SweptVolumeHeuristic)
    assert HeuristicSettings is core_heuristic.HeuristicSettings
    bed = np.full(SPEC.shape, 0.013)
    core = core_heuristic.SweptVolumeHeuristic(BOX_BUCKET, SPEC, theta_end=0.0,
                                               z_range=(-0.1, 0.1))
    assert h.predict(bed, [0, 0.03, 0]) == core.predict(bed, [0, 0.03, 0])


def test_smooth_sweep_agrees_with_the_exact_sweep_away_from_edges() -> None:
    h = _translating()
    bed = np.full(SPEC.shape, 0.015)
    W = torch.as_tensor(h.soil_weights(bed))
    soft = float(h.soft_fill(W, torch.tensor([[0.0, 0.03, 0.0]], dtype=torch.float64))[0])
    assert soft == pytest.approx(h.predict(bed, [0.0, 0.03, 0.0]), rel=0.05)


def test_refining_moves_the_best_candidate_towards_the_target() -> None:
    flat = np.zeros(SPEC.shape)
    bounds = np.array([[0.0, 0.0], [0.0, 0.08], [0.0, 0.0]])
    grid = _translating().optimise_scoop(flat, 0.9, bounds)[0]
    fine = _translating(refine=True).optimise_scoop(flat, 0.9, bounds)[0]
    # the grid's best forward stroke is u2 = 0.06 (fill 0.875); 0.9 needs u2 = 0.064
    assert grid.action[1] == pytest.approx(0.06)
    assert fine.action[1] == pytest.approx(0.064, abs=0.004)
    assert fine.cost < grid.cost and abs(fine.mean - 0.9) < 0.02
    assert fine.var == pytest.approx(0.0, abs=1e-12)
