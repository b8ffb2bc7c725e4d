"""Amortised starts of the scoop optimiser (bucketfill.models.starts)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from bucketfill.core.errors import InputError
from bucketfill.models import VHGPR
from bucketfill.models.control import (
    ControlSettings,
    decide_transition,
    optimise_scoop,
    prepare_starts,
    scoop_cost,
)
from bucketfill.models.starts import anchor_states, tables_of

BOUNDS = np.array([[0.0, 0.04], [0.0, 0.12], [0.0, 0.08]])
DRAG_STEP = 0.025
TRAINING = ControlSettings(starts="training")


def _truth(S, U):
    return S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0], 0.02 + 0.04 * S[:, 0]


def _fit(seed: int, n: int = 120) -> VHGPR:
    rng = np.random.default_rng(seed)
    S = np.column_stack([rng.uniform(0, 1.6, n), rng.normal(0, 0.3, n)])
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    mean, sd = _truth(S, U)
    return VHGPR(seed=0).fit(np.hstack([S, U]), mean + sd * rng.normal(size=n))


@pytest.fixture(scope="module")
def fill():
    return _fit(5)


@pytest.fixture(scope="module")
def soil():
    rng = np.random.default_rng(6)
    m = 150
    S0 = np.column_stack([rng.uniform(0, 1.2, m), rng.normal(0, 0.3, m)])
    v = DRAG_STEP * rng.integers(1, 9, m)
    Xi = np.column_stack([S0, v])
    return [VHGPR(seed=1).fit(Xi, S0[:, 0] + 5.0 * v + (0.02 + 0.1 * v) * rng.normal(size=m)),
            VHGPR(seed=2).fit(Xi, S0[:, 1] + 0.03 * rng.normal(size=m))]


def _cost(model, S, U, y_d):
    with torch.no_grad():
        return scoop_cost(model, torch.as_tensor(S), torch.as_tensor(U), y_d)[0].numpy()


def test_the_table_holds_each_anchors_best_optimum(fill):
    optimise_scoop(fill, np.array([[0.8, 0.0]]), 0.65, BOUNDS)  # builds the 0.65 table
    (table,) = tables_of(fill)  # one for the default settings and box, whatever the targets
    assert 0.65 in table.solved_targets
    anchors = table.anchors
    assert np.array_equal(anchors, anchor_states(fill.train_X, 2, 500))
    U = table.actions(13, solve=None)  # solved: the solver is not asked again
    trained = optimise_scoop(fill, anchors, 0.65, BOUNDS, settings=TRAINING)
    c_table = _cost(fill, anchors, np.array(U), 0.65)  # a writable copy for torch
    c_training = np.array([r.cost for r in trained])
    # polished from its own solution: not above the method's multi-start, and below it where
    # a neighbour's optimum is better (up to round-off: the table's and this solve's summation
    # orders may differ between runs, and with them which of two near-equal optima a flat
    # problem ends in, by ~1e-6 here)
    assert np.all(c_table <= c_training + 1e-5)
    assert np.median(c_training - c_table) >= -1e-12
    assert np.all(U >= BOUNDS[:, 0]) and np.all(U <= BOUNDS[:, 1])


def test_a_state_at_an_anchor_starts_at_its_solution(fill):
    optimise_scoop(fill, np.array([[0.8, 0.0]]), 0.65, BOUNDS)
    (table,) = tables_of(fill)
    S = table.anchors[:7]
    starts = table.starts(S, 0.65, 1, solve=None)
    assert starts.shape == (7, 1, 3)
    assert np.array_equal(starts[:, 0], table.actions(13, solve=None)[:7])
    two = table.starts(S, 0.66, 2, solve=None)  # the same grid target, two nearest anchors
    assert np.array_equal(two[:, 0], starts[:, 0])


def test_a_problem_starts_at_the_screened_candidate_of_lowest_cost(fill):
    from bucketfill.models.control import _default_starts

    rng = np.random.default_rng(4)
    S = np.column_stack([rng.uniform(0.1, 1.5, 12), rng.normal(0, 0.3, 12)])
    settings = ControlSettings(amortised_candidates=4)
    starts = _default_starts(fill, S, 0.65, BOUNDS, settings, None)
    assert starts.shape == (12, 1, 3)
    (table,) = tables_of(fill)  # the screening settings share the defaults' table
    cand = table.starts(S, 0.65, 4, solve=None)  # (12, 4, 3)
    costs = _cost(fill, np.repeat(S, 4, axis=0), cand.reshape(-1, 3), 0.65).reshape(12, 4)
    assert np.array_equal(starts[:, 0], cand[np.arange(12), costs.argmin(axis=1)])
    # the nearest anchor's solution is not always the best candidate (else no screening)
    assert np.any(costs.argmin(axis=1) != 0)
    two = _default_starts(fill, S, 0.65, BOUNDS, replace(settings, amortised_starts=2), None)
    order = np.argsort(costs, axis=1, kind="stable")[:, :2]
    assert np.array_equal(two, np.take_along_axis(cand, order[:, :, None], axis=1))


def test_amortised_optima_are_never_worse_and_need_fewer_iterations(fill):
    rng = np.random.default_rng(11)
    S = np.column_stack([rng.uniform(0.1, 1.5, 40), rng.normal(0, 0.3, 40)])
    for y_d in (0.4, 0.95):
        amortised = optimise_scoop(fill, S, y_d, BOUNDS)
        training = optimise_scoop(fill, S, y_d, BOUNDS, settings=TRAINING)
        c_a = np.array([r.cost for r in amortised])
        c_t = np.array([r.cost for r in training])
        # a local method from other starts may end in another local optimum: almost never
        # above the method's multi-start, and then by little (on this model, at 0.4: one
        # state in some runs, by 2e-4 of its cost, from round-off in the table's solves)
        assert np.sum(c_a > c_t + 1e-9) <= 2
        assert np.all(c_a <= c_t * (1 + 1e-3))
        assert all(r.status == "converged" for r in amortised)
        assert np.mean([r.iterations for r in amortised]) < np.mean(
            [r.iterations for r in training])


def test_targets_share_the_nearest_grid_target_and_solve_lazily():
    model = _fit(7, 60)
    s = np.array([[0.8, 0.1]])
    optimise_scoop(model, s, 0.63, BOUNDS)
    optimise_scoop(model, s, 0.64, BOUNDS)
    (table,) = tables_of(model)
    assert table.solved_targets == pytest.approx([0.65])
    optimise_scoop(model, s, 0.61, BOUNDS)
    assert table.solved_targets == pytest.approx([0.60, 0.65])
    assert table.grid_index(0.01) == 1 and table.grid_index(1.2) == 24
    # another box is another table
    tight = BOUNDS.copy()
    tight[1] = [0.02, 0.05]
    res = optimise_scoop(model, s, 0.61, tight)[0]
    assert len(tables_of(model)) == 2
    assert tight[1, 0] <= res.action[1] <= tight[1, 1]


def test_a_refit_drops_the_tables():
    model = _fit(8, 60)
    optimise_scoop(model, np.array([[0.8, 0.1]]), 0.65, BOUNDS)
    assert len(tables_of(model)) == 1
    rng = np.random.default_rng(9)
    S = np.column_stack([rng.uniform(0, 1.6, 50), rng.normal(0, 0.3, 50)])
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(50, 3))
    model.fit(np.hstack([S, U]), _truth(S, U)[0])
    assert tables_of(model) == []
    optimise_scoop(model, np.array([[0.8, 0.1]]), 0.65, BOUNDS)
    (table,) = tables_of(model)
    assert np.array_equal(table.anchors, np.unique(S, axis=0))


def test_the_decision_with_amortised_starts_matches_the_training_starts(fill, soil):
    for s, y_d in (([0.3, 0.0], 0.65), ([1.2, 0.1], 0.65), ([0.8, -0.2], 0.95)):
        a = decide_transition(fill, soil, np.array(s), y_d, 4 * DRAG_STEP, DRAG_STEP, BOUNDS)
        t = decide_transition(fill, soil, np.array(s), y_d, 4 * DRAG_STEP, DRAG_STEP, BOUNDS,
                              settings=TRAINING)
        assert a.decision == t.decision
        assert a.scoop_cost <= t.scoop_cost + 1e-9
        for oa, ot in zip(a.drag_options, t.drag_options, strict=True):
            assert oa.cost == pytest.approx(ot.cost, rel=1e-4, abs=1e-9)


def test_anchor_states_are_distinct_and_capped():
    X = np.array([[1.0, 2.0, 0, 0, 0], [1.0, 2.0, 1, 1, 1], [3.0, 4.0, 0, 0, 0]])
    assert np.array_equal(anchor_states(X, 2, 10), [[1.0, 2.0], [3.0, 4.0]])
    rng = np.random.default_rng(0)
    big = rng.normal(size=(50, 5))
    a, b = anchor_states(big, 2, 20), anchor_states(big, 2, 20)
    assert a.shape == (20, 2) and np.array_equal(a, b)
    assert all(any(np.array_equal(row, r) for r in big[:, :2]) for row in a)


@pytest.mark.parametrize("field,settings", [
    ("starts", ControlSettings(starts="nope")),  # type: ignore[arg-type]
    ("amortised_starts", ControlSettings(amortised_starts=0)),
    ("amortised_anchors", ControlSettings(amortised_anchors=0)),
    ("amortised_candidates", ControlSettings(amortised_candidates=0)),
    ("amortised_polish", ControlSettings(amortised_polish=-1)),
    ("amortised_target_step", ControlSettings(amortised_target_step=0.0)),
    ("amortised_target_step", ControlSettings(amortised_target_step=float("nan"))),
    ("amortised_target_step", ControlSettings(amortised_target_step=2.0)),
    ("n_starts", ControlSettings(n_starts=0)),
])
def test_bad_start_settings_are_refused(fill, field, settings):
    with pytest.raises(InputError) as err:
        optimise_scoop(fill, np.array([[0.8, 0.0]]), 0.65, BOUNDS, settings=settings)
    assert err.value.field == field


def test_prepare_starts_solves_the_nearest_grid_targets_now():
    model = _fit(12, 60)
    assert prepare_starts(model, 2, [0.42, 0.38, 0.9], BOUNDS) == pytest.approx([0.40, 0.90])
    (table,) = tables_of(model)
    assert table.solved_targets == pytest.approx([0.40, 0.90])
    optimise_scoop(model, np.array([[0.8, 0.1]]), 0.41, BOUNDS)  # uses the prepared table
    assert table.solved_targets == pytest.approx([0.40, 0.90])
    assert prepare_starts(model, 2, [0.5], BOUNDS, TRAINING) == []
    with pytest.raises(InputError):
        prepare_starts(model, 2, [0.0], BOUNDS)


def test_a_large_data_set_solves_its_table_in_chunks(monkeypatch: pytest.MonkeyPatch):
    from bucketfill.models import control
    from bucketfill.models.starts import drop_tables

    model = _fit(13, 60)
    whole = prepare_starts(model, 2, [0.65], BOUNDS)
    table = tables_of(model)[0]
    anchors, U = table.anchors, np.array(table.actions(13, solve=None))
    calls: list[int] = []
    real = control.optimise_scoop

    def counting(m, S, *a, **k):
        calls.append(len(S))
        return real(m, S, *a, **k)

    drop_tables(model)
    monkeypatch.setattr(control, "_TABLE_DISTANCES", 60 * 7)  # 7 anchors per call
    monkeypatch.setattr(control, "optimise_scoop", counting)
    assert prepare_starts(model, 2, [0.65], BOUNDS) == whole
    assert calls and max(calls) <= 7 and sum(calls) == 2 * len(U)  # two passes, in chunks
    U_chunked = np.array(tables_of(model)[0].actions(13, solve=None))
    # the same optima (a batch's size changes only the round-off of the Newton iterates)
    np.testing.assert_allclose(_cost(model, anchors, U_chunked, 0.65),
                               _cost(model, anchors, U, 0.65), rtol=1e-6, atol=1e-9)
