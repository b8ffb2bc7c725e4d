"""The compiled Newton loop (models.compiled) against the numpy loop it compiles: the same
iterations, flags and optima to round-off on the heads' and the samples' problems, both line
searches, held variables, cancellation, and the settings that choose it."""

from dataclasses import replace

import numpy as np
import pytest
from toy_fill import BOUNDS, toy_fill_model, toy_soil_models

from bucketfill.core.errors import WorkCancelled
from bucketfill.models import VHGPR, HomoscedasticGP, compiled, control
from bucketfill.models.control import ControlSettings, decide_transition, optimise_scoop

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")

NUMPY = ControlSettings(engine="numpy")
COMPILED = ControlSettings(engine="compiled")


@pytest.fixture(scope="module", params=[VHGPR, HomoscedasticGP], ids=["vhgpr", "homo"])
def model(request):
    return toy_fill_model(request.param)


@pytest.fixture(scope="module")
def soil_models():
    return toy_soil_models()


def _loops(model, S, y_d, settings, U0):
    """The numpy and the compiled loop on the same problems from the same starts."""
    out = []
    for engine in ("numpy", "compiled"):
        res, best = control._fused_scoop(model, S, y_d, BOUNDS, replace(settings, engine=engine),
                                         U0, None)
        out.append((res, best))
    return out


def _assert_same(a, b):
    np.testing.assert_array_equal(b.iterations, a.iterations)
    np.testing.assert_array_equal(b.converged, a.converged)
    np.testing.assert_array_equal(b.failed, a.failed)
    np.testing.assert_allclose(b.f, a.f, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(b.z, a.z, atol=1e-9)
    np.testing.assert_allclose(b.aux, a.aux, rtol=1e-9, atol=1e-13)


@pytest.mark.parametrize("rtol", [0.0, 1e-4, 1.0])
@pytest.mark.parametrize("y_d", [0.2, 0.65, 1.3])
def test_compiled_loop_takes_the_numpy_loops_steps(model, y_d, rtol):
    """Multi-started problems (as the heads are) at targets inside and beyond the reachable
    fills, with the noise curvature always fresh, reused as by default, and reused always."""
    rng = np.random.default_rng(6)
    S = rng.uniform(0.1, 1.4, size=(9, 2))
    settings = ControlSettings(curvature_reuse_rtol=rtol)
    U0 = control._starts(model, S, y_d, BOUNDS, settings)
    (a, best_a), (b, best_b) = _loops(model, S, y_d, settings, U0)
    _assert_same(a, b)
    np.testing.assert_allclose(best_b, best_a, rtol=1e-10)
    assert a.iterations.max() >= 2  # real iterations, not only starts that have converged


def test_compiled_loop_holds_variables_at_the_box_as_the_numpy_loop(model):
    """Targets no action reaches: optima on the box's faces (held variables, the free block)."""
    rng = np.random.default_rng(7)
    S = rng.uniform(0.1, 1.4, size=(6, 2))
    faces = []
    for y_d in (0.0, 0.5, 3.0):
        U0 = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(6, 2, 3))
        (a, _), (b, _) = _loops(model, S, y_d, ControlSettings(), U0)
        _assert_same(a, b)
        faces.append((a.z <= 1e-12) | (a.z >= 1 - 1e-12))
    on_face = np.concatenate(faces)
    # optima with every, some and none of their variables held
    assert on_face.all(axis=1).any() and (~on_face).all(axis=1).any()
    assert (on_face.any(axis=1) & ~on_face.all(axis=1)).any()


@pytest.mark.parametrize("rows", [0, 10_000])
def test_both_line_searches_match(model, monkeypatch, rows):
    """Every step size in one evaluation (many rows allowed) and backtracking (none)."""
    monkeypatch.setattr(control, "_ALL_STEPS_ROWS", rows)
    rng = np.random.default_rng(8)
    S = rng.uniform(0.1, 1.4, size=(12, 2))
    U0 = control._starts(model, S, 0.65, BOUNDS, ControlSettings())
    (a, _), (b, _) = _loops(model, S, 0.65, ControlSettings(), U0)
    _assert_same(a, b)


@pytest.mark.parametrize("sampler", ["quadrature", "importance"])
def test_decisions_and_costs_equal_the_numpy_loops(model, soil_models, sampler):
    """The whole decision: heads, the samples with their option's kept noise curvature."""
    for s0, y_d in ((0.3, 0.65), (0.8, 0.95), (1.2, 0.4)):
        s = np.array([s0, 0.5])
        args = (model, soil_models, s, y_d, 0.2, 0.025, BOUNDS)
        a = decide_transition(*args, settings=replace(NUMPY, sampler=sampler))
        b = decide_transition(*args, settings=replace(COMPILED, sampler=sampler))
        assert b.decision == a.decision
        assert b.scoop_cost == pytest.approx(a.scoop_cost, rel=1e-10)
        np.testing.assert_allclose(b.scoop.action, a.scoop.action, atol=1e-11)
        for x, y in zip(a.drag_options, b.drag_options, strict=True):
            assert y.cost == pytest.approx(x.cost, rel=1e-9)
            # the quadrature's error is the difference of two rules over these costs: its
            # round-off is the costs' (rel 1e-9 of the cost), whatever its own size
            assert y.stderr == pytest.approx(x.stderr, rel=1e-6, abs=1e-9 * abs(x.cost))


def test_the_engine_setting_chooses_the_loop(model, monkeypatch):
    S = np.array([[0.4, 0.7]])
    # the amortised start tables of both settings solved first (a table is solved on the first
    # problem at its target, by the same loop: counted otherwise when this test runs alone)
    for settings in (NUMPY, COMPILED):
        optimise_scoop(model, S, 0.65, BOUNDS, settings=settings)
    calls = []
    real = compiled.minimise

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(compiled, "minimise", counting)
    a = optimise_scoop(model, S, 0.65, BOUNDS, settings=NUMPY)
    assert calls == []
    b = optimise_scoop(model, S, 0.65, BOUNDS, settings=COMPILED)
    assert calls == [1]
    assert b[0].cost == pytest.approx(a[0].cost, rel=1e-10)
    # without numba the compiled engine is the numpy loop
    monkeypatch.setattr(compiled, "AVAILABLE", False)
    c = optimise_scoop(model, S, 0.65, BOUNDS, settings=COMPILED)
    assert calls == [1] and c[0].cost == a[0].cost


def test_a_passed_deadline_stops_the_compiled_loop(model):
    """``should_stop`` is asked before each iteration: a deadline that passes mid-loop raises
    WorkCancelled out of the compiled loop as out of the numpy one."""
    rng = np.random.default_rng(9)
    S = rng.uniform(0.1, 1.4, size=(4, 2))
    asked = []

    def stop_on_second():
        asked.append(1)
        return len(asked) >= 2

    with pytest.raises(WorkCancelled):
        optimise_scoop(model, S, 0.65, BOUNDS, settings=replace(COMPILED, starts="training"),
                       should_stop=stop_on_second)
    assert len(asked) == 2


def test_jacobi_eigendecomposition_reconstructs_symmetric_matrices():
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=(3, 3)) for _ in range(50)]
    cases += [np.diag([2.0, 2.0, -1.0]), np.zeros((3, 3)), np.eye(3) * 1e-30,
              np.array([[1.0, 1e-17, 0.0], [1e-17, 1.0, 0.0], [0.0, 0.0, 3.0]])]
    for M in cases:
        M = 0.5 * (M + M.T)
        evals, evecs = np.empty(3), np.empty((3, 3))
        compiled._jacobi(M, evals, evecs)
        np.testing.assert_allclose(np.sort(evals), np.linalg.eigvalsh(M), atol=1e-14 * (
            1 + np.abs(M).max()))
        np.testing.assert_allclose(evecs.T @ evecs, np.eye(3), atol=1e-13)
        np.testing.assert_allclose(evecs @ np.diag(evals) @ evecs.T, M,
                                   atol=1e-13 * (1 + np.abs(M).max()))


def test_warm_compiles_and_runs_the_loop():
    assert compiled.warm() is True


_NO_NEW_SPECIALISATIONS = """
import numpy as np
from bucketfill.models import VHGPR, compiled
from bucketfill.models.control import ControlSettings, decide_transition, optimise_scoop

def signatures():
    return {name: list(fn.signatures) for name, fn in vars(compiled).items()
            if hasattr(fn, "signatures") and hasattr(fn, "py_func")}

rng = np.random.default_rng(5)
bounds = np.array([[0.0, 0.04], [0.0, 0.12], [0.0, 0.08]])
S = rng.uniform(0, 1.5, size=(60, 2))
U = rng.uniform(bounds[:, 0], bounds[:, 1], size=(60, 3))
fill = VHGPR(seed=0).fit(np.hstack([S, U]), S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0]
                         + 0.05 * rng.normal(size=60))
X = np.column_stack([S, rng.uniform(0, 0.3, 60)])
soil = [VHGPR(seed=0).fit(X, X[:, c] + 0.8 * X[:, 2] + 0.03 * rng.normal(size=60))
        for c in (0, 1)]
assert compiled.warm()
before = signatures()
for sampler in ("quadrature", "importance"):
    decide_transition(fill, soil, np.array([0.8, 0.5]), 0.65, 0.2, 0.025, bounds,
                      settings=ControlSettings(sampler=sampler))
# starts of every layout: Fortran-ordered, strided, float32
starts = np.asfortranarray(rng.uniform(bounds[:, 0], bounds[:, 1], size=(2, 3, 3)))
optimise_scoop(fill, np.array([[0.4, 0.7], [1.0, 0.2]]), 0.65, bounds, starts=starts)
optimise_scoop(fill, np.array([[0.4, 0.7]]), 0.65, bounds,
               starts=starts[:1, ::2].astype(np.float32))
after = signatures()
print({k: (len(before[k]), len(after[k])) for k in before})
assert after == before, {k: [str(s) for s in after[k] if s not in before[k]]
                         for k in after if after[k] != before[k]}
"""


def test_warm_compiles_every_specialisation_the_decisions_use():
    """After :func:`compiled.warm` no decision compiles anything: a new specialisation (numba
    compiles one per argument type and layout, at the first call) takes seconds holding the
    interpreter lock, which would stall a service's event loop at its first decision. In a
    fresh process: this one's earlier tests may have compiled them already."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _NO_NEW_SPECIALISATIONS], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
