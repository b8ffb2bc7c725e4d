"""Control (METHOD §3) on fitted models: optimiser, gradients, importance sampling, decision."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from bucketfill.core.errors import InputError
from bucketfill.models import VHGPR
from bucketfill.models.control import (
    ControlSettings,
    decide_transition,
    drag_options,
    optimise_scoop,
    scoop_cost,
    soil_predictive,
)

BOUNDS = np.array([[0.0, 0.04], [0.0, 0.12], [0.0, 0.08]])
DRAG_STEP = 0.025


def _fill_truth(S, U):
    """A fill world: more soil in front (s0) and a longer forward stroke (u2) fill more."""
    mean = S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0]
    sd = 0.02 + 0.04 * S[:, 0]
    return mean, sd


@pytest.fixture(scope="module")
def models():
    rng = np.random.default_rng(3)
    n = 160
    S = np.column_stack([rng.uniform(0, 1.6, n), rng.normal(0, 0.3, n)])
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    mean, sd = _fill_truth(S, U)
    fill = VHGPR(seed=0).fit(np.hstack([S, U]), mean + sd * rng.normal(size=n))
    m = 220
    S0 = np.column_stack([rng.uniform(0, 1.2, m), rng.normal(0, 0.3, m)])
    v = DRAG_STEP * rng.integers(1, 9, m)
    Xi = np.column_stack([S0, v])
    s0_after = S0[:, 0] + 5.0 * v + (0.02 + 0.1 * v) * rng.normal(size=m)
    s1_after = S0[:, 1] + 0.03 * rng.normal(size=m)
    soil = [VHGPR(seed=1).fit(Xi, s0_after), VHGPR(seed=2).fit(Xi, s1_after)]
    return fill, soil


def _grid_min(fill, s, y_d, bounds, n=17):
    axes = [np.linspace(lo, hi, n) for lo, hi in bounds]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        c, _, _ = scoop_cost(
            fill, torch.as_tensor(np.repeat(s[None], len(G), 0)), torch.as_tensor(G), y_d
        )
    return float(c.min()), G[int(c.argmin())]


@pytest.mark.parametrize("s0", [0.4, 0.9, 1.3])
@pytest.mark.parametrize("y_d", [0.4, 0.65, 0.95])
def test_optimiser_is_no_worse_than_a_dense_grid_search(models, s0, y_d):
    fill, _ = models
    s = np.array([s0, 0.1])
    res = optimise_scoop(fill, s[None], y_d, BOUNDS)[0]
    grid_cost, _ = _grid_min(fill, s, y_d, BOUNDS)
    assert res.cost <= grid_cost + 1e-4
    assert np.all(res.action >= BOUNDS[:, 0]) and np.all(res.action <= BOUNDS[:, 1])
    assert res.status in ("converged", "max_iter")


def test_optimiser_respects_tighter_bounds(models):
    fill, _ = models
    tight = BOUNDS.copy()
    tight[1] = [0.02, 0.05]
    res = optimise_scoop(fill, np.array([[1.2, 0.0]]), 0.95, tight)[0]
    assert tight[1, 0] - 1e-12 <= res.action[1] <= tight[1, 1] + 1e-12
    grid_cost, _ = _grid_min(fill, np.array([1.2, 0.0]), 0.95, tight)
    assert res.cost <= grid_cost + 1e-4


def test_batched_optimisation_equals_one_state_at_a_time(models):
    fill, _ = models
    S = np.array([[0.5, 0.0], [1.0, 0.2], [1.4, -0.2]])
    batch = optimise_scoop(fill, S, 0.65, BOUNDS)
    single = [optimise_scoop(fill, s[None], 0.65, BOUNDS)[0] for s in S]
    for b, s in zip(batch, single, strict=True):
        assert b.cost == pytest.approx(s.cost, rel=1e-6, abs=1e-9)


def test_result_reports_the_predicted_moments_of_its_action(models):
    fill, _ = models
    res = optimise_scoop(fill, np.array([[1.0, 0.0]]), 0.65, BOUNDS)[0]
    with torch.no_grad():
        lat = fill.latent(torch.as_tensor(np.concatenate([[1.0, 0.0], res.action])[None]))
    var = float(lat.c2[0] + torch.exp(lat.mu[0] + lat.s2[0] / 2))
    assert res.mean == pytest.approx(float(lat.a[0]))
    assert res.var == pytest.approx(var)
    assert res.cost == pytest.approx(var + (float(lat.a[0]) - 0.65) ** 2)


def test_scoop_cost_gradient_matches_finite_differences(models):
    fill, _ = models
    S = torch.tensor([[0.8, 0.1]], dtype=torch.float64)
    U = torch.tensor([[0.02, 0.06, 0.04]], dtype=torch.float64, requires_grad=True)
    cost, _, _ = scoop_cost(fill, S, U, 0.65)
    (grad,) = torch.autograd.grad(cost.sum(), U)
    h = 1e-6
    fd = []
    for j in range(3):
        e = torch.zeros_like(U)
        e[0, j] = h
        with torch.no_grad():
            cp = scoop_cost(fill, S, U + e, 0.65)[0]
            cm = scoop_cost(fill, S, U - e, 0.65)[0]
        fd.append(float((cp - cm) / (2 * h)))
    np.testing.assert_allclose(grad[0].numpy(), fd, rtol=1e-4, atol=1e-6)


def _plain_monte_carlo(fill, soil, s, v, y_d, n, seed):
    """C_d by ancestral sampling: g ~ N(mu, s2), then s* ~ N(a, c2 + exp(g)), per component."""
    rng = np.random.default_rng(seed)
    Xi = torch.as_tensor(np.tile(np.concatenate([s, [v]]), (n, 1)))
    comps = []
    with torch.no_grad():
        for mdl in soil:
            lat = mdl.latent(Xi[:1])
            g = float(lat.mu[0]) + math.sqrt(float(lat.s2[0])) * rng.normal(size=n)
            sd = np.sqrt(float(lat.c2[0]) + np.exp(g))
            comps.append(float(lat.a[0]) + sd * rng.normal(size=n))
    samples = np.column_stack(comps)
    costs = np.array([r.cost for r in optimise_scoop(fill, samples, y_d, BOUNDS)])
    return costs.mean(), costs.std(ddof=1) / math.sqrt(n)


@pytest.mark.slow
def test_importance_sampled_drag_cost_agrees_with_plain_monte_carlo(models):
    fill, soil = models
    s = np.array([0.3, 0.0])
    dec = decide_transition(
        fill,
        soil,
        s,
        0.65,
        2 * DRAG_STEP,
        DRAG_STEP,
        BOUNDS,
        k=256,
        settings=ControlSettings(max_samples=4096),
    )
    assert len(dec.drag_options) == 2
    for opt in dec.drag_options:
        mc, mc_se = _plain_monte_carlo(fill, soil, s, opt.length, 0.65, 1200, seed=11)
        assert opt.stderr > 0
        assert abs(opt.cost - mc) <= 4 * math.hypot(opt.stderr, mc_se), (opt, mc, mc_se)


@pytest.fixture(scope="module")
def ideal_state_fill():
    """A fill model of the same world from 400 scoops, for the decision at the ideal state.

    That decision rests on a small difference: at s0 = 1 the world's fill noise sd is 0.060,
    one drag step later (s0 ~ 1.125) 0.065, so scooping now is cheaper by 17 % in variance.
    The module's 160-point fill model, fitted to convergence, puts more noise variation
    along u1 and s0 than the world has and decides to drag (option 0.00353 < scoop 0.00426);
    its old under-converged fit scooped only because it stopped early (a 6000-iteration fit
    drags too). Measured on fresh draws of the world, converged fits: 400 points scooped on
    6 of 6 (the model's drag-over-scoop margin 9-26 %, the world's 17 %).
    """
    rng = np.random.default_rng(13)
    n = 400
    S = np.column_stack([rng.uniform(0, 1.6, n), rng.normal(0, 0.3, n)])
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    mean, sd = _fill_truth(S, U)
    return VHGPR(seed=0).fit(np.hstack([S, U]), mean + sd * rng.normal(size=n))


def _true_costs(s, action, y_d, lengths, nodes=40):
    """The toy world's expected costs at soil state s: scooping now with ``action``, and each
    drag of ``lengths`` followed by the world's best scoop (its noise variance plus the squared
    distance from y_d to the fills the action box can reach, over s0' ~ the soil truth of the
    ``models`` fixture, s0 + 5 v + (0.02 + 0.1 v) N(0, 1))."""
    mean, sd = _fill_truth(s[None], np.asarray(action)[None])
    now = float(sd[0] ** 2 + (mean[0] - y_d) ** 2)
    z, w = np.polynomial.hermite_e.hermegauss(nodes)
    w = w / w.sum()
    drags = []
    for v in lengths:
        s0 = s[0] + 5.0 * v + (0.02 + 0.1 * v) * z
        # the least and largest mean fills the action box reaches (s0' > 0)
        lo = s0 * (0.5 + 2.5 * BOUNDS[1, 0]) + 1.5 * BOUNDS[0, 0]
        hi = s0 * (0.5 + 2.5 * BOUNDS[1, 1]) + 1.5 * BOUNDS[0, 1]
        gap = np.maximum(lo - y_d, 0.0) + np.maximum(y_d - hi, 0.0)
        drags.append(float(w @ ((0.02 + 0.04 * s0) ** 2 + gap**2)))
    return now, np.array(drags)


def test_decision_scoops_when_the_soil_state_is_already_ideal(ideal_state_fill, models):
    _, soil = models
    s = np.array([1.0, 0.0])
    dec = decide_transition(ideal_state_fill, soil, s, 0.65, 0.2, DRAG_STEP, BOUNDS)
    lengths = [o.length for o in dec.drag_options]
    true_now, true_drag = _true_costs(s, dec.scoop.action, 0.65, lengths)
    # in the world, the scoop the controller offers beats every drag (0.0036 against >= 0.0042):
    # scooping is the right decision, and a controller that always drags fails the next line
    assert true_now < true_drag.min()
    assert dec.decision == "scoop"
    assert dec.scoop_cost <= min(o.cost for o in dec.drag_options)
    assert abs(dec.scoop.mean - 0.65) < 0.05
    # the model's costs are the world's to within the fill model's error (measured: the scoop
    # 0.0032-0.0042 and the first drag 0.0034-0.0052 on six draws of 400 points; the world
    # 0.0036 and 0.0042); each option's Monte Carlo error is a few 1e-5
    assert dec.scoop_cost == pytest.approx(true_now, rel=0.3)
    assert dec.drag_options[0].cost == pytest.approx(true_drag[0], rel=0.3)


def test_decision_drags_when_the_bucket_would_be_nearly_empty(models):
    fill, soil = models
    dec = decide_transition(fill, soil, np.array([0.05, 0.0]), 0.65, 0.2, DRAG_STEP, BOUNDS)
    assert dec.decision == "drag"
    assert dec.scoop.mean < 0.3
    assert min(o.cost for o in dec.drag_options) < dec.scoop_cost
    assert [o.length for o in dec.drag_options] == pytest.approx(DRAG_STEP * np.arange(1, 9))


def test_no_stroke_left_means_scoop(models):
    fill, soil = models
    dec = decide_transition(fill, soil, np.array([0.05, 0.0]), 0.65, 0.01, DRAG_STEP, BOUNDS)
    assert dec.decision == "scoop" and dec.drag_options == []


def test_drag_options_follow_the_discrete_set():
    np.testing.assert_allclose(drag_options(0.1, 0.025), [0.025, 0.05, 0.075, 0.1])
    np.testing.assert_allclose(drag_options(0.099, 0.025), [0.025, 0.05, 0.075])
    assert drag_options(0.0, 0.025).size == 0


def test_soil_predictive_variance_adds_latent_and_noise_parts(models):
    _, soil = models
    Xi = torch.tensor([[0.4, 0.0, 0.05]], dtype=torch.float64)
    mean, var = soil_predictive(soil, Xi)
    m0, v0 = soil[0].predict(Xi.numpy())
    assert float(mean[0, 0]) == pytest.approx(float(m0[0]))
    assert float(var[0, 0]) == pytest.approx(float(v0[0]), rel=1e-8)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"y_d": 0.0}, "target_fill"),
        ({"y_d": 1.6}, "target_fill"),
        ({"y_d": float("nan")}, "target_fill"),
        ({"k": 0}, "samples"),
        ({"k": 10**6}, "samples"),
        ({"remaining_stroke": -1.0}, "remaining_stroke"),
        ({"s": np.array([np.inf, 0.0])}, "soil_state"),
        ({"s": np.array([0.1, 0.0, 0.0])}, "soil_state"),
        ({"bounds": np.array([[0.1, 0.0], [0, 1], [0, 1]])}, "bounds"),
    ],
)
def test_bad_inputs_to_the_decision_are_refused(models, kwargs, field):
    fill, soil = models
    args = {
        "s": np.array([0.5, 0.0]),
        "y_d": 0.65,
        "remaining_stroke": 0.1,
        "bounds": BOUNDS,
        "k": 8,
    }
    args.update(kwargs)
    with pytest.raises(InputError) as err:
        decide_transition(
            fill,
            soil,
            args["s"],
            args["y_d"],
            args["remaining_stroke"],
            DRAG_STEP,
            args["bounds"],
            k=args["k"],
        )
    assert err.value.field == field


class _RecordingFill:
    """A fill model over x = [s0, s1, depth, dragged, u1, u2, u3] that records every input row
    the controller evaluates (fill = dragged + u2, deterministic)."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.train_X = np.column_stack([rng.normal(size=(30, 2)), rng.uniform(0, 0.05, 30),
                                        rng.uniform(0, 0.3, 30),
                                        rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], (30, 3))])
        self.train_y = self.train_X[:, 3] + self.train_X[:, 5]
        self.rows: list[np.ndarray] = []

    def latent(self, X: torch.Tensor):
        self.rows.append(X.detach().numpy().copy())
        a = X[:, 3] + X[:, 5]
        zero = torch.zeros_like(a)
        from bucketfill.models.gp import LatentMoments

        return LatentMoments(a=a, c2=zero, mu=zero - 30.0, s2=zero)


def test_the_look_ahead_advances_the_arm_state_exactly_by_each_drag_option(models):
    _, soil = models
    fill = _RecordingFill()
    depth, dragged = 0.03, 0.05

    def decide():
        return decide_transition(fill, soil, np.array([0.5, 0.0]), 0.65, 3 * DRAG_STEP,
                                 DRAG_STEP, BOUNDS, k=8, proprio=[depth, dragged])

    decide()  # the first solves the amortised starts' table at the training states
    fill.rows.clear()
    d = decide()
    rows = np.vstack(fill.rows)
    assert np.all(rows[:, 2] == depth)  # the depth never changes during a drag
    seen = set(np.round(rows[:, 3], 12))
    expected = {round(dragged + v, 12) for v in (0.0, DRAG_STEP, 2 * DRAG_STEP, 3 * DRAG_STEP)}
    assert seen == expected  # now, and after each option exactly
    assert len(d.drag_options) == 3
    # the cost of "drag v then scoop" sees the longer drag: fill = dragged + v + u2
    assert d.scoop.mean == pytest.approx(dragged + d.scoop.action[1])


def test_proprio_must_be_one_pair_of_non_negative_lengths(models):
    _, soil = models
    with pytest.raises(InputError, match="proprio"):
        decide_transition(_RecordingFill(), soil, np.array([0.5, 0.0]), 0.65, DRAG_STEP,
                          DRAG_STEP, BOUNDS, k=4, proprio=[0.03, -0.1])


# ---------------------------------------------------------------------------------------------
# the quadrature sampler (ControlSettings.sampler = "quadrature")

QUAD = ControlSettings(sampler="quadrature")
RULES = [ControlSettings(sampler="quadrature", quadrature_rule=rule)
         for rule in ("degree7", "product")]


@pytest.mark.parametrize("n", [5, 7, 9])
def test_quadrature_rule_and_its_embedded_rule_integrate_standard_normal_moments(n):
    from bucketfill.models.control import _quadrature_rule

    t, log_w, log_w3 = _quadrature_rule(n)
    w, w3 = torch.exp(log_w), torch.exp(log_w3)
    assert int((w3 > 0).sum()) == 3 and bool((w3 >= 0).all())
    for deg, moment in ((0, 1.0), (1, 0.0), (2, 1.0), (3, 0.0), (4, 3.0), (6, 15.0)):
        assert float((w * t**deg).sum()) == pytest.approx(moment, abs=1e-10)
    for deg, moment in ((0, 1.0), (1, 0.0), (2, 1.0)):
        assert float((w3 * t**deg).sum()) == pytest.approx(moment, abs=1e-12)


def test_degree7_rule_integrates_every_bivariate_normal_moment_to_degree_7():
    from bucketfill.models.control import _degree7_rule, _standard_rule, quadrature_size

    eps, log_w, log_w3 = _degree7_rule()
    w, w3 = torch.exp(log_w), torch.exp(log_w3)
    assert eps.shape == (12, 2) and bool((w > 0).all())
    assert int((w3 > 0).sum()) == 8 and bool((w3 >= 0).all())

    def moment(i: int, j: int) -> float:  # E x^i y^j under N(0, I): (i-1)!! (j-1)!!, or 0
        def one(k: int) -> float:
            return 0.0 if k % 2 else float(np.prod(np.arange(k - 1, 0, -2)))
        return one(i) * one(j)

    x, y = eps[:, 0], eps[:, 1]
    for i in range(8):
        for j in range(8 - i):
            assert float((w * x**i * y**j).sum()) == pytest.approx(moment(i, j), abs=1e-12)
            if i + j <= 3:
                assert float((w3 * x**i * y**j).sum()) == pytest.approx(moment(i, j),
                                                                         abs=1e-12)
    # degree 8 is beyond it (x^8: 105)
    assert abs(float((w * x**8).sum()) - 105.0) > 1.0
    # two components take it; any other count the product rule
    assert quadrature_size(QUAD, 2) == 12 and quadrature_size(QUAD, 3) == 125
    product = ControlSettings(sampler="quadrature", quadrature_rule="product")
    assert quadrature_size(product, 2) == 25
    e3, lw3_, _ = _standard_rule(QUAD, 3)
    assert e3.shape == (125, 3) and float(torch.exp(lw3_).sum()) == pytest.approx(1.0)


@pytest.mark.parametrize("settings", RULES, ids=["degree7", "product"])
def test_quadrature_drag_cost_agrees_with_importance_sampling_within_its_error(models,
                                                                              settings):
    fill, soil = models
    s = np.array([0.3, 0.0])
    args = (fill, soil, s, 0.65, 4 * DRAG_STEP, DRAG_STEP, BOUNDS)
    ref = decide_transition(*args, k=512, settings=ControlSettings(max_samples=4096))
    quad = decide_transition(*args, settings=settings)
    assert [o.length for o in quad.drag_options] == [o.length for o in ref.drag_options]
    assert quad.decision == ref.decision
    assert quad.scoop_cost == ref.scoop_cost  # the current state is solved the same way
    nodes = 12 if settings.quadrature_rule == "degree7" else 25
    for q, r in zip(quad.drag_options, ref.drag_options, strict=True):
        assert q.n_samples == nodes and r.n_samples == 512
        assert 0 <= q.stderr < r.stderr  # the rule's error estimate is far below the MC error
        assert abs(q.cost - r.cost) <= 3 * r.stderr, (q, r)


@pytest.mark.slow
def test_quadrature_drag_cost_agrees_with_plain_monte_carlo(models):
    fill, soil = models
    s = np.array([0.3, 0.0])
    dec = decide_transition(fill, soil, s, 0.65, 2 * DRAG_STEP, DRAG_STEP, BOUNDS,
                            settings=QUAD)
    for opt in dec.drag_options:
        mc, mc_se = _plain_monte_carlo(fill, soil, s, opt.length, 0.65, 1200, seed=11)
        assert abs(opt.cost - mc) <= 4 * math.hypot(opt.stderr, mc_se), (opt, mc, mc_se)


def test_quadrature_is_the_default_deterministic_and_ignores_the_seed(models):
    fill, soil = models
    args = (fill, soil, np.array([0.3, 0.0]), 0.65, 3 * DRAG_STEP, DRAG_STEP, BOUNDS)
    a = decide_transition(*args, settings=QUAD)
    b = decide_transition(*args, settings=ControlSettings(seed=5))
    assert [(o.cost, o.stderr, o.ess) for o in a.drag_options] == \
        [(o.cost, o.stderr, o.ess) for o in b.drag_options]
    assert [o.n_samples for o in b.drag_options] == [12, 12, 12]  # the degree-7 rule


def test_a_sample_count_asked_for_is_importance_sampling_whatever_the_sampler(models):
    fill, soil = models
    args = (fill, soil, np.array([0.3, 0.0]), 0.65, 3 * DRAG_STEP, DRAG_STEP, BOUNDS)
    asked = decide_transition(*args, k=7, settings=QUAD)
    importance = decide_transition(*args, k=7, settings=ControlSettings(sampler="importance"))
    assert [o.n_samples for o in asked.drag_options] == [7, 7, 7]
    assert [(o.cost, o.stderr, o.ess) for o in asked.drag_options] == \
        [(o.cost, o.stderr, o.ess) for o in importance.drag_options]
    # and the importance default count without k
    plain = decide_transition(*args, settings=ControlSettings(sampler="importance"))
    assert [o.n_samples for o in plain.drag_options] == [64, 64, 64]


@pytest.mark.parametrize("settings", RULES, ids=["degree7", "product"])
def test_finer_quadrature_moves_the_cost_less_than_its_error_estimate(models, settings):
    fill, soil = models
    args = (fill, soil, np.array([0.3, 0.0]), 0.65, 3 * DRAG_STEP, DRAG_STEP, BOUNDS)
    a = decide_transition(*args, settings=settings)
    b = decide_transition(*args, settings=ControlSettings(sampler="quadrature",
                                                          quadrature_rule="product",
                                                          quadrature_nodes=9))
    for o5, o9 in zip(a.drag_options, b.drag_options, strict=True):
        assert o9.n_samples == 81
        assert abs(o5.cost - o9.cost) <= o5.stderr + 1e-12, (o5, o9)


@pytest.mark.parametrize("sampler", ["quadrature", "importance"])
def test_float32_lookahead_decides_as_float64_to_a_small_fraction_of_the_error(models, sampler):
    """The look-ahead's soil variances by float32 solves (the default) against float64: the
    same decisions, the scoop now unchanged, drag costs within 1 % of the method's own error
    (the importance sampler's standard error at k = 64; on the recorded requests of
    bench_decision the largest change was 0.85 % of it)."""
    fill, soil = models
    calls = []
    for mdl in soil:  # the float32 path is the one taken
        real = mdl.latent_lookahead
        mdl.latent_lookahead = lambda X, real=real: calls.append(1) or real(X)
    try:
        for s0, y_d in ((0.3, 0.65), (0.05, 0.4), (1.0, 0.95)):
            args = (fill, soil, np.array([s0, 0.0]), y_d, 4 * DRAG_STEP, DRAG_STEP, BOUNDS)
            low = decide_transition(*args, settings=ControlSettings(sampler=sampler))
            double = ControlSettings(lookahead_precision="float64")
            full = decide_transition(*args, settings=replace(double, sampler=sampler))
            mc = decide_transition(*args, settings=replace(double, sampler="importance"))
            assert low.decision == full.decision and low.scoop_cost == full.scoop_cost
            for a, b, m in zip(low.drag_options, full.drag_options, mc.drag_options,
                               strict=True):
                assert abs(a.cost - b.cost) <= 0.01 * m.stderr, (a, b, m.stderr)
    finally:
        for mdl in soil:
            del mdl.latent_lookahead
    assert len(calls) == 3 * len(soil)


def test_quadrature_decides_as_the_method_on_the_clear_cases(models, ideal_state_fill):
    fill, soil = models
    # the ideal state's decision needs the fill model that resolves it (see ideal_state_fill)
    ideal = decide_transition(ideal_state_fill, soil, np.array([1.0, 0.0]), 0.65, 0.2,
                              DRAG_STEP, BOUNDS, settings=QUAD)
    empty = decide_transition(fill, soil, np.array([0.05, 0.0]), 0.65, 0.2, DRAG_STEP, BOUNDS,
                              settings=QUAD)
    assert ideal.decision == "scoop" and empty.decision == "drag"


def test_quadrature_look_ahead_advances_the_arm_state_too(models):
    _, soil = models
    fill = _RecordingFill()
    for _ in range(2):  # the first also solves the amortised starts' table
        fill.rows.clear()
        decide_transition(fill, soil, np.array([0.5, 0.0]), 0.65, 2 * DRAG_STEP, DRAG_STEP,
                          BOUNDS, proprio=[0.03, 0.05], settings=QUAD)
    rows = np.vstack(fill.rows)
    assert set(np.round(rows[:, 3], 12)) == {round(0.05 + v, 12)
                                             for v in (0.0, DRAG_STEP, 2 * DRAG_STEP)}


@pytest.mark.parametrize("settings", [ControlSettings(sampler="quadrature", quadrature_nodes=3),
                                      ControlSettings(sampler="quadrature", quadrature_nodes=6),
                                      ControlSettings(sampler="quadrature",
                                                      quadrature_rule="sparse"),  # type: ignore[arg-type]
                                      ControlSettings(lookahead_precision="half"),  # type: ignore[arg-type]
                                      ControlSettings(sampler="nope")])  # type: ignore[arg-type]
def test_bad_sampler_settings_are_refused(models, settings):
    fill, soil = models
    with pytest.raises(InputError):
        decide_transition(fill, soil, np.array([0.5, 0.0]), 0.65, DRAG_STEP, DRAG_STEP, BOUNDS,
                          settings=settings)


def test_a_problem_whose_derivatives_overflow_is_reported_failed_not_raised():
    from bucketfill.models.control import minimise_on_unit_box

    def fn(z, idx):  # problem 0 is a bowl; problem 1 overflows to inf derivatives
        bowl = ((z - 0.3) ** 2).sum(dim=1)
        wild = torch.where(idx == 1, 1e308 * torch.exp(50.0 * z[:, 0]), torch.zeros_like(bowl))
        return bowl + wild

    res = minimise_on_unit_box(fn, torch.full((2, 3), 0.8, dtype=torch.float64),
                               ControlSettings())
    assert res.failed is not None and res.failed.tolist() == [False, True]
    assert res.converged.tolist() == [True, False]
    assert res.z[0] == pytest.approx(torch.full((3,), 0.3, dtype=torch.float64), abs=1e-6)
    assert torch.all(res.z[1] == 0.8)  # stopped where it was
