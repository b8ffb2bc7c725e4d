"""ExplorationSettings.boundary_share: a controlled share of scoop actions on the box's faces,
edges and corners, share 0 drawing exactly the trials drawn before the option existed."""

import math

import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.core.exploration import ExplorationSettings, plan_exploration
from bucketfill.sim.params import WorldParams

RIG = WorldParams().rig_spec(ExplorationSettings().spec)
BOX = RIG.scoop_box_array

# trials 0..2 of a collection seeded 0 as plan_exploration drew them before boundary_share
# existed (action (m), depth (m), drag steps, world seed)
BEFORE = [
    ([0.019756686654133878, 0.05884070315971034, 0.026852399689958777],
     0.027727221890878718, 7, 2379757266),
    ([0.007148774723485865, 0.055982730592709445, 0.018705537468494328],
     0.04127468664894989, 9, 3415731925),
    ([0.02111987517962965, 0.0008755063424480668, 0.04050577256565659],
     0.02222463717103636, 2, 1736433653),
]


def _snapped(u):
    """(3,) bool: which coordinates of ``u`` sit exactly on a bound of the box."""
    return (u == BOX[:, 0]) | (u == BOX[:, 1])


def _plans(n, seed, share):
    s = ExplorationSettings(boundary_share=share, focus_share=0.0)
    return [plan_exploration(i, seed, RIG, s) for i in range(n)]


@pytest.mark.parametrize("settings", [ExplorationSettings(focus_share=0),
                                      ExplorationSettings(boundary_share=0.0, focus_share=0.0),
                                      ExplorationSettings(boundary_share=0, focus_share=0)])
def test_share_zero_draws_exactly_the_trials_drawn_before(settings):
    assert settings.boundary_share == 0.0
    for i, (u, depth, steps, world_seed) in enumerate(BEFORE):
        p = plan_exploration(i, 0, RIG, settings)
        assert p.action.tolist() == u
        assert (p.depth, p.steps, p.world_seed) == (depth, steps, world_seed)


def test_seeded_collection_puts_the_share_on_faces_edges_and_corners():
    n, share = 3000, 0.3
    base, bnd = _plans(n, 5, 0.0), _plans(n, 5, share)
    k = np.array([_snapped(p.action).sum() for p in bnd])
    assert not any(_snapped(p.action).any() for p in base)  # uniform draws never hit a bound
    sd = math.sqrt(share * (1 - share) / n)
    assert abs(np.mean(k > 0) - share) < 4 * sd
    # of the boundary actions 3/7 inside a face, 3/7 on an edge, 1/7 at a corner
    on = k[k > 0]
    for snapped, expect in ((1, 3 / 7), (2, 3 / 7), (3, 1 / 7)):
        got = np.mean(on == snapped)
        assert abs(got - expect) < 4 * math.sqrt(expect * (1 - expect) / on.size), snapped
    # snapped coordinates go to either bound alike; every action stays in the box
    acts = np.array([p.action for p in bnd])
    upper = acts == BOX[:, 1]
    lower = acts == BOX[:, 0]
    for j in range(3):
        m = upper[:, j].sum() + lower[:, j].sum()
        assert abs(upper[:, j].sum() / m - 0.5) < 4 * math.sqrt(0.25 / m)
    assert np.all(acts >= BOX[:, 0]) and np.all(acts <= BOX[:, 1])
    # paired with the uniform collection: same depths, steps, worlds; unsnapped coordinates equal
    for a, b in zip(base, bnd, strict=True):
        assert (a.seed, a.world_seed, a.depth, a.steps) == (b.seed, b.world_seed, b.depth,
                                                            b.steps)
        free = ~_snapped(b.action)
        np.testing.assert_array_equal(a.action[free], b.action[free])


def test_share_one_puts_every_action_on_the_boundary_and_is_seeded():
    plans = _plans(200, 2, 1.0)
    assert all(_snapped(p.action).any() for p in plans)
    again = _plans(200, 2, 1.0)
    assert [p.action.tolist() for p in plans] == [p.action.tolist() for p in again]
    corners = {tuple(p.action) for p in plans if _snapped(p.action).all()}
    assert len(corners) == 8  # 200 trials reach all eight corners (each ~1/56 of them)


@pytest.mark.parametrize("bad", [-0.1, 1.01, math.nan, math.inf, "0.3", True, None])
def test_bad_boundary_share_is_refused(bad):
    with pytest.raises(InputError, match="boundary_share") as exc:
        ExplorationSettings(boundary_share=bad)
    assert exc.value.field == "boundary_share"
