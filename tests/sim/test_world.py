import numpy as np
import pytest

from bucketfill.core.errors import InputError, WorldError
from bucketfill.sim.params import WorldParams
from bucketfill.sim.world import World


def _trial(seed, depth=0.04, steps=10, u=(0.03, 0.06, 0.04), settle=True):
    w = World(seed=seed)
    w.penetrate(depth)
    for _ in range(steps):
        w.drag(w.params.drag_step)
    w.scoop(np.array(u), settle=settle)
    return w


def _state(w):
    return (w.heights(), w.v_in, w.bucket_pose(), w.phase)


def _assert_same_state(a, b):
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:] == b[1:]


def test_volume_is_conserved_over_a_full_trial():
    w = World(seed=5)
    v0 = w.total_volume()
    w.penetrate(0.05)
    for _ in range(10):
        w.drag(w.params.drag_step)
        assert abs(w.total_volume() - v0) / v0 < 1e-9
    w.scoop(np.array([0.03, 0.06, 0.05]))
    assert w.fill_factor() > 0.5
    assert abs(w.total_volume() - v0) / v0 < 0.005
    assert abs(w.total_volume() - v0) / v0 < 1e-9


def test_no_slope_is_steeper_than_repose_after_settling():
    w = _trial(seed=2, settle=False)
    assert w.max_excess_slope() > 0.2  # the lifted bucket leaves over-steep walls
    passes = w.settle()
    assert passes < w.params.relax_passes_settle  # it converged
    # the convergence test runs between the x and y half-passes, hence the 1.5
    tol = 1.5 * w.params.relax_tol / w.params.cell
    assert w.max_excess_slope() <= tol


def test_steepest_slope_after_settling_stays_below_the_largest_repose_threshold():
    w = _trial(seed=4)
    p = w.params
    slope_x = np.abs(np.diff(w.heights(), axis=0)) / p.cell
    slope_y = np.abs(np.diff(w.heights(), axis=1)) / p.cell
    steepest = np.tan(np.radians(p.repose_deg + p.repose_spread_deg))
    assert max(slope_x.max(), slope_y.max()) <= steepest + p.relax_tol / p.cell


def test_same_seed_gives_an_identical_trial():
    a, b = _trial(seed=11), _trial(seed=11)
    np.testing.assert_array_equal(a.heights(), b.heights())
    assert a.fill_factor() == b.fill_factor()


def test_different_seeds_give_different_avalanches():
    changes = []
    for seed in (11, 12):
        h0 = World(seed=seed).heights()
        w = _trial(seed=seed)
        changes.append(w.heights() - h0)
    diff = np.abs(changes[0] - changes[1])
    assert (diff > 0.001).sum() > 200  # hundreds of cells settled differently
    assert diff.max() > 0.003


@pytest.mark.parametrize(
    ("depth", "steps", "u"),
    [(0.06, 12, (0.03, 0.06, 0.06)), (0.005, 1, (0.0, 0.0, 0.0)), (0.03, 6, (0.0, 0.06, 0.0))],
)
def test_fill_factor_lies_between_zero_and_the_heaped_maximum(depth, steps, u):
    w = _trial(seed=3, depth=depth, steps=steps, u=u)
    assert 0.0 <= w.fill_factor() <= w.params.heaped_fill_max


def test_long_deep_trial_fills_more_than_short_shallow_trial():
    long_deep = _trial(seed=1, depth=0.04, steps=10, u=(0.03, 0.06, 0.04))
    short_shallow = _trial(seed=1, depth=0.01, steps=2, u=(0.0, 0.0, 0.0))
    assert long_deep.fill_factor() > 0.9
    assert short_shallow.fill_factor() < 0.4


def test_surcharge_piles_in_front_of_the_bucket_during_a_drag():
    w = World(seed=0)
    w.penetrate(0.04)
    w.drag(0.24)
    i = w._front_index()
    ahead = w.heights()[i:i + 10, w.j0:w.j1].mean()
    assert ahead > w.params.soil_depth + 0.02


def test_penetrating_too_deep_is_refused_and_changes_nothing():
    w = World(seed=0)
    before = _state(w)
    with pytest.raises(WorldError):
        w.penetrate(0.2)
    _assert_same_state(before, _state(w))


def test_dragging_past_the_workspace_is_refused_and_changes_nothing():
    w = World(seed=0)
    w.penetrate(0.02)
    w.drag(0.3)
    before = _state(w)
    with pytest.raises(WorldError):
        w.drag(0.1)
    _assert_same_state(before, _state(w))
    assert w.remaining_stroke() == pytest.approx(0.06, abs=1e-9)


def test_scoop_outside_the_box_is_refused_and_changes_nothing():
    w = World(seed=0)
    w.penetrate(0.02)
    before = _state(w)
    with pytest.raises(WorldError):
        w.scoop(np.array([0.0, 0.5, 0.0]))
    _assert_same_state(before, _state(w))


def test_scoop_into_the_bin_floor_is_refused_and_changes_nothing():
    params = WorldParams(soil_depth=0.09, depth_min=0.005, depth_max=0.07)
    w = World(seed=0, params=params)
    w.penetrate(0.07)
    before = _state(w)
    with pytest.raises(WorldError, match="floor"):
        w.scoop(np.array([0.03, 0.05, 0.0]))
    _assert_same_state(before, _state(w))


def test_commands_out_of_order_are_refused():
    w = World(seed=0)
    with pytest.raises(WorldError):
        w.drag(0.03)
    with pytest.raises(WorldError):
        w.scoop(np.zeros(3))
    w.penetrate(0.02)
    with pytest.raises(WorldError):
        w.penetrate(0.02)
    w.scoop(np.zeros(3))
    with pytest.raises(WorldError):
        w.drag(0.03)


@pytest.mark.parametrize("bad", [float("nan"), "deep", None])
def test_malformed_depth_is_an_input_error(bad):
    with pytest.raises(InputError):
        World(seed=0).penetrate(bad)


def test_malformed_scoop_action_is_an_input_error():
    w = World(seed=0)
    w.penetrate(0.02)
    with pytest.raises(InputError):
        w.scoop(np.array([0.01, 0.02]))


def test_negative_seed_is_an_input_error():
    with pytest.raises(InputError):
        World(seed=-1)


def test_tared_wrist_force_weighs_the_scooped_soil():
    w = World(seed=8)
    w.tare()
    np.testing.assert_allclose(w.wrist_force()[:3], 0.0, atol=0.2)
    w.penetrate(0.04)
    for _ in range(6):
        w.drag(w.params.drag_step)
    w.scoop(np.array([0.02, 0.06, 0.03]))
    g = w.params.force.gravity
    readings = np.array([w.wrist_force() for _ in range(50)])
    mass = -readings[:, 2].mean() / g
    assert mass == pytest.approx(w.soil_mass(), abs=0.005)
    assert w.soil_mass() > 0.3


def test_copy_evolves_identically_and_independently():
    w = World(seed=6)
    w.penetrate(0.03)
    c = w.copy()
    w.drag(0.06)
    c.drag(0.06)
    np.testing.assert_array_equal(w.heights(), c.heights())
    c.drag(0.03)
    assert not np.array_equal(w.heights(), c.heights())


def test_camera_capture_does_not_change_the_soil_outcome():
    a, b = World(seed=9), World(seed=9)
    for w, look in ((a, True), (b, False)):
        w.penetrate(0.03)
        for _ in range(4):
            w.drag(0.03)
            if look:
                w.camera.capture()
        w.scoop(np.array([0.01, 0.04, 0.02]))
    assert a.fill_factor() == b.fill_factor()


def test_camera_sees_missing_pixels_and_noise_grows_with_range():
    w = World(seed=0)
    depth = w.camera.capture_depth()
    assert np.isnan(depth).mean() > 0.01
    clean = w.camera.render(w._scene_points())
    err = depth - clean
    near = np.isfinite(err) & (clean < np.nanpercentile(clean, 20))
    far = np.isfinite(err) & (clean > np.nanpercentile(clean, 80))
    assert np.std(err[far]) > np.std(err[near])
