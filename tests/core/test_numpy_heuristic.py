"""The volume-swept heuristic in numpy: its sweep, its soil model of a drag and its decision.

The hand-made rig: a rectangular bucket interior whose edges lie on the cell boundaries of the
grid, x in [-0.03, 0.05], z in [-0.04, 0.04] (cutting edge at x = 0.05, z = -0.04), 0.15 m wide
(struck capacity 9.6e-4 m³), that only translates (theta_end = 0), so the grid computes swept
volumes exactly. Soil in the bucket at depth t above its floor fills t / 0.08; soil swept ahead
of the edge by a forward stroke u2 through a bed 0.02 above the edge fills 0.02 u2 / 0.0064 =
3.125 u2.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketGeometry, DepthMapSpec
from bucketfill.core.heuristic import (
    HeuristicSettings,
    SweptVolumeHeuristic,
    drag_options,
)

BOX_BUCKET = BucketGeometry(
    profile=np.array([[0.05, -0.04], [-0.03, -0.04], [-0.03, 0.04], [0.05, 0.04]]),
    width=0.15,
    heel_index=1,
)
SPEC = DepthMapSpec(x_min=-0.03, x_max=0.21, y_min=-0.09, y_max=0.09, rows=24, cols=36)
FLOOR = -0.04
INTERIOR = slice(0, 8)  # rows with centres in [-0.03, 0.05): inside the bucket
FORWARD = np.array([[0.0, 0.0], [0.0, 0.08], [0.0, 0.0]])  # u2 in {0, 0.01, ..., 0.08}


def _translating(**kw: object) -> SweptVolumeHeuristic:
    return SweptVolumeHeuristic(
        BOX_BUCKET, SPEC, theta_end=0.0, z_range=(-0.1, 0.1), settings=HeuristicSettings(**kw)
    )


def _empty_bucket_in_flat_bed(bed: float = -0.02) -> np.ndarray:
    """A flat bed at ``bed`` (m) everywhere, the empty bucket's floor inside it."""
    h = _translating()
    m = np.full(SPEC.shape, bed)
    m[np.ix_(np.arange(24)[INTERIOR], h.in_width)] = FLOOR
    return m


def _soil(h: SweptVolumeHeuristic, m: np.ndarray) -> float:
    """Soil volume (m³) above the cutting-edge height outside the bucket plus in the bucket."""
    cell = SPEC.cell_x * SPEC.cell_y
    outside = ~h._walls
    return float(((m - FLOOR) * outside).sum() * cell + h.bucket_content(m).sum() * SPEC.cell_y)


# -- the sweep ----------------------------------------------------------------------------------


def test_swept_volume_of_a_translating_bucket_through_a_flat_bed_is_exact() -> None:
    h = _translating()
    flat = np.zeros(SPEC.shape)  # the bed surface at the bucket centre's height
    # pure forward motion by 0.03 m: swept x in [-0.03, 0.08], soil below z = 0 down to -0.04
    assert h.swept_volume(flat, [0.0, 0.03, 0.0]) == pytest.approx(0.11 * 0.04 * 0.15, rel=1e-12)


def test_swept_volume_without_motion_is_the_soil_inside_the_bucket() -> None:
    h = _translating()
    bed = np.full(SPEC.shape, 0.02)
    assert h.swept_volume(bed, [0.0, 0.0, 0.0]) == pytest.approx(0.08 * 0.06 * 0.15, rel=1e-12)
    assert h.predict(bed, [0, 0, 0]) == pytest.approx(0.06 / 0.08)


def test_partial_levels_count_the_soil_of_a_surface_between_levels() -> None:
    bed = np.full(SPEC.shape, 0.013)  # 30 % up the level cell [0.01, 0.02]
    assert _translating().predict(bed, [0, 0, 0]) == pytest.approx(0.053 / 0.08, rel=1e-12)
    # whole levels only: the levels with centres below 0.013 m reach 0.01 m
    coarse = _translating(partial_levels=False)
    assert coarse.predict(bed, [0, 0, 0]) == pytest.approx(0.05 / 0.08, rel=1e-12)


def test_a_bed_below_the_bucket_gives_nothing() -> None:
    assert _translating().swept_volume(np.full(SPEC.shape, -0.06), [0.0, 0.05, 0.0]) == 0.0


def test_the_lab_bucket_sweeps_more_when_it_digs_deeper() -> None:
    h = SweptVolumeHeuristic(BucketGeometry.lab(), DepthMapSpec(), theta_end=0.75)
    flat = np.zeros(DepthMapSpec().shape)
    shallow = h.predict(flat, [0.0, 0.0, 0.0])
    deep = h.predict(flat, [0.04, 0.08, 0.04])
    assert 0 < shallow < deep


def test_optimiser_picks_the_scoop_closest_to_the_target() -> None:
    h = _translating()
    flat = np.zeros(SPEC.shape)
    res = h.optimise_scoop(flat, 0.9, FORWARD)[0]
    # fill of a forward stroke u2 through a bed at z = 0: (0.08 + u2) * 0.04 / 0.0064; 0.9
    # needs u2 = 0.064, between the candidates 0.06 (0.875) and 0.07 (0.9375)
    assert res.action.tolist() == pytest.approx([0.0, 0.06, 0.0])
    assert res.mean == pytest.approx(0.875, rel=1e-12)
    assert res.cost == pytest.approx(0.025**2, rel=1e-9) and res.var == 0.0


# -- the soil model of a drag -------------------------------------------------------------------


def test_dragging_through_a_flat_bed_puts_the_swept_soil_in_the_bucket() -> None:
    h = _translating()
    m = _empty_bucket_in_flat_bed(-0.02)
    after = h.predict_drag(m, 0.04)
    # 0.04 m through soil 0.02 m above the edge: 8e-4 m² per column, level over the 0.08 m floor
    np.testing.assert_allclose(h.bucket_content(after) - h.bucket_content(m), 8e-4, rtol=1e-12)
    np.testing.assert_allclose(after[np.ix_(np.arange(8), h.in_width)], FLOOR + 0.01, atol=1e-14)
    # the bed ahead and beside the bucket stays flat
    rest = np.ones(SPEC.shape, dtype=bool)
    rest[np.ix_(np.arange(8), h.in_width)] = False
    np.testing.assert_allclose(after[rest], -0.02, atol=1e-15)
    # the fill increase is v (h - z_e) times the width over the capacity: 0.125
    assert h.predict(m, [0, 0, 0]) == pytest.approx(0.0, abs=1e-12)
    assert h.predict(after, [0, 0, 0]) == pytest.approx(0.04 * 0.02 * 0.15 / 9.6e-4, rel=1e-12)
    assert h.predict(after, [0, 0.03, 0]) == pytest.approx(0.125 + 3.125 * 0.03, rel=1e-12)


def test_a_drag_in_steps_is_the_sequence_of_one_step_drags() -> None:
    h = _translating()
    m = _empty_bucket_in_flat_bed(-0.02)
    seq = h.drag_sequence(m, 0.01, 3)
    assert seq.shape == (3, *SPEC.shape)
    np.testing.assert_allclose(seq[2], h.predict_drag(m, 0.03, step=0.01), atol=1e-15)
    fills = [h.predict(s, [0, 0, 0]) for s in seq]
    assert fills == pytest.approx([0.03125, 0.0625, 0.09375], rel=1e-12)


def test_a_drag_conserves_the_soil_while_it_resettles_a_pile() -> None:
    h = _translating()
    m = _empty_bucket_in_flat_bed(FLOOR + 0.01)
    cols = np.nonzero(h.in_width)[0]
    m[9:12, cols[10:20]] += np.array([0.04, 0.03, 0.02])[:, None]  # a steep heap ahead
    before = _soil(h, m)
    after = h.predict_drag(m, 0.02)
    # the heap slumped to repose (within the stopping tolerance) ...
    tan = np.tan(np.radians(33.0))
    front = after[8:]
    assert np.abs(np.diff(front, axis=0)).max() <= tan * SPEC.cell_x + 2e-4
    assert np.abs(np.diff(front, axis=1)).max() <= tan * SPEC.cell_y + 2e-4
    assert np.abs(np.diff(m[8:], axis=0)).max() > tan * SPEC.cell_x + 0.01
    # ... and no soil was made or lost, rounding aside (the rules only move soil between
    # cells): the far end feeds 0.02 m of the bed 0.01 m above the edge into each column the
    # bucket cuts (beside the bucket the bed only moves back, as much leaving as entering)
    inflow = 0.02 * 0.01 * SPEC.cell_y * int(h.in_width.sum())
    assert _soil(h, after) == pytest.approx(before + inflow, rel=1e-9)
    assert h.bucket_content(after).sum() > 0


def test_a_full_bucket_leaves_the_swept_soil_in_front() -> None:
    h = _translating()
    m = np.full(SPEC.shape, -0.02)
    m[np.ix_(np.arange(8), h.in_width)] = 0.04  # full to the struck line
    after = h.predict_drag(m, 0.02)
    np.testing.assert_allclose(h.bucket_content(after), h.bucket_content(m), rtol=1e-12)
    assert h.predict(after, [0, 0, 0]) == pytest.approx(1.0, rel=1e-12)
    # the 0.02 m x 0.02 m per column piled ahead of the edge and slumped forward at repose
    centre = after[8:, 18] - (-0.02)
    assert 0.015 < centre[0] <= 0.02 and centre[4] == pytest.approx(0.0, abs=1e-12)
    slope = -np.diff(centre[:3]) / SPEC.cell_x
    np.testing.assert_allclose(slope, np.tan(np.radians(33.0)), atol=0.02)
    # the far end fed as much as was piled: 0.02 m x 0.02 m per column the bucket cuts
    inflow = 0.02 * 0.02 * SPEC.cell_y * int(h.in_width.sum())
    assert _soil(h, after) == pytest.approx(_soil(h, m) + inflow, rel=1e-9)


def test_drag_options_are_the_multiples_of_the_step_within_the_stroke() -> None:
    np.testing.assert_allclose(drag_options(0.095, 0.03), [0.03, 0.06, 0.09])
    assert drag_options(0.02, 0.03).size == 0
    with pytest.raises(InputError):
        drag_options(-1.0, 0.03)


# -- the decision ---------------------------------------------------------------------------------


def test_transition_scoops_when_scooping_now_hits_the_target() -> None:
    h = _translating()
    m = _empty_bucket_in_flat_bed(-0.02)
    # now: 3.125 u2 hits 0.03125 at u2 = 0.01; after 0.02 m of drag the bucket holds 0.0625
    d = h.decide(m, 0.03125, 0.04, 0.02, FORWARD)
    assert d.decision == "scoop" and d.rule == "transition"
    assert d.scoop.action.tolist() == pytest.approx([0.0, 0.01, 0.0])
    assert d.scoop_cost == pytest.approx(0.0, abs=1e-20)
    assert [o.length for o in d.drag_options] == pytest.approx([0.02, 0.04])
    assert [o.cost for o in d.drag_options] == pytest.approx([0.03125**2, 0.09375**2], rel=1e-9)


def test_transition_drags_when_only_a_drag_reaches_the_target() -> None:
    h = _translating()
    m = _empty_bucket_in_flat_bed(-0.02)
    # now at most 3.125 * 0.08 = 0.25; after v the fill is 3.125 (v + u2): 0.3125 at v = 0.02
    d = h.decide(m, 0.3125, 0.03, 0.01, FORWARD)
    assert d.decision == "drag"
    assert d.scoop.mean == pytest.approx(0.25) and d.scoop_cost == pytest.approx(0.0625**2)
    costs = [o.cost for o in d.drag_options]
    assert costs[0] == pytest.approx(0.03125**2, rel=1e-9)
    assert costs[1] == pytest.approx(0.0, abs=1e-20) and costs[2] == pytest.approx(0.0, abs=1e-20)
    assert [o.predicted_fill for o in d.drag_options] == pytest.approx([0.28125, 0.3125, 0.3125])


def test_transition_drags_for_a_closer_scoop_where_greedy_scoops_within_tolerance() -> None:
    m = _empty_bucket_in_flat_bed(-0.02)
    # now 0.25 (0.02 short, within the greedy tolerance 0.03); after a drag 0.28125 (0.01125)
    d = _translating().decide(m, 0.27, 0.03, 0.01, FORWARD)
    assert d.decision == "drag"
    assert [o.cost for o in d.drag_options] == pytest.approx([0.01125**2] * 3, rel=1e-9)
    g = _translating(decision="greedy").decide(m, 0.27, 0.03, 0.01, FORWARD)
    assert g.decision == "scoop" and g.rule == "greedy" and g.drag_options == []
    assert g.scoop.mean == pytest.approx(0.25)


def test_greedy_drags_while_the_target_is_out_of_reach_and_scoops_once_it_is_not() -> None:
    h = _translating(decision="greedy", partial_levels=False)
    bounds = np.array([[0.0, 0.0], [0.0, 0.02], [0.0, 0.0]])
    low = np.full(SPEC.shape, -0.035)
    assert h.decide(low, 0.65, 0.3, 0.03, bounds).decision == "drag"
    assert h.decide(low, 0.65, 0.01, 0.03, bounds).decision == "scoop"  # no stroke left
    assert h.decide(np.full(SPEC.shape, 0.012), 0.65, 0.3, 0.03, bounds).decision == "scoop"


def test_transition_scoops_when_the_stroke_is_spent() -> None:
    m = _empty_bucket_in_flat_bed(-0.02)
    d = _translating().decide(m, 0.9, 0.005, 0.01, FORWARD)
    assert d.decision == "scoop" and d.drag_options == []


def test_the_decision_log_has_the_gp_controllers_keys() -> None:
    m = _empty_bucket_in_flat_bed(-0.02)
    log = _translating().decide(m, 0.3125, 0.02, 0.01, FORWARD).to_log()
    assert log["decision"] == "drag" and log["predicted_fill"] == pytest.approx(0.25)
    assert log["action"] == pytest.approx([0.0, 0.08, 0.0])
    assert log["scoop_cost"] == pytest.approx(0.0625**2)
    assert [o["length"] for o in log["drag_options"]] == pytest.approx([0.01, 0.02])
    assert log["drag_options"][1]["cost"] == pytest.approx(0.0, abs=1e-20)


# -- refusals and the light import --------------------------------------------------------------


def test_wrong_map_shape_is_refused() -> None:
    with pytest.raises(InputError) as err:
        _translating().predict(np.zeros((3, 3)), [0, 0, 0])
    assert err.value.field == "depth_map"


def test_unknown_decision_rule_and_refine_without_torch_are_refused() -> None:
    with pytest.raises(InputError) as err:
        HeuristicSettings(decision="sometimes")  # type: ignore[arg-type]
    assert err.value.field == "decision"
    with pytest.raises(InputError) as err:
        _translating(refine=True)
    assert err.value.field == "refine"


def test_a_concave_bucket_is_refused() -> None:
    concave = BucketGeometry(
        profile=np.array([[0.05, -0.04], [0.0, 0.0], [-0.03, -0.04], [-0.03, 0.04], [0.05, 0.04]]),
        width=0.1,
        heel_index=2,
    )
    with pytest.raises(InputError):
        SweptVolumeHeuristic(concave, SPEC, theta_end=0.5)


def test_the_heuristic_and_the_edge_loop_load_without_torch() -> None:
    code = ("import sys, bucketfill.core.heuristic, bucketfill.client.loop; "
            "print(sorted(m for m in ('torch', 'gpytorch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
