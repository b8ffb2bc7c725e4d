"""Optimal bucket-filling control (METHOD.md §3): pure functions over fitted models.

- :func:`scoop_cost`: ``C_s(s, u) = c*² + exp(μ* + σ*²/2) + (a* − y_d)²``, the expected squared
  error of the fill factor to the target, differentiable in ``u`` (torch).
- :func:`optimise_scoop`: ``u_opt(s) = argmin_u C_s(s, u)`` over a box, for many soil states at
  once, by a batched projected Newton method on autograd gradients and Hessians, multi-started
  from representative training samples.
- :func:`decide_transition`: scoop now, or drag one more step, comparing ``C_s(s, u_opt(s))``
  with the importance-sampled expected cost ``C_d(ξ)`` of every drag length the stroke allows.

Units: soil state in encoder coordinates, actions in metres (``u = [u1, u2, u3]``), drag lengths
in metres, fill factor as a fraction.

Any object with ``latent(X) -> LatentMoments`` (torch, raw units, differentiable),
``log_density_from_latent(lat, y)`` (for the soil models), ``train_X`` and ``train_y`` serves as
a model here:
:class:`~bucketfill.models.VHGPR`, :class:`~bucketfill.models.HomoscedasticGP` and the
volume-swept heuristic of :mod:`bucketfill.models.heuristic` all do.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np
import torch

from bucketfill.core.decision import ScoopResult, Status
from bucketfill.core.errors import InputError, WorkCancelled
from bucketfill.core.limits import check_bounds, check_target, drag_options
from bucketfill.models import compiled
from bucketfill.models.jet import JetArrays
from bucketfill.models.starts import StartTable, anchor_states, nearest, start_table

StopCheck = Callable[[], bool]
"""``should_stop()``: asked once per iteration of the batched loops; True stops the work with
:class:`~bucketfill.core.errors.WorkCancelled` (e.g. the caller's deadline has passed)."""


def stop_at(deadline: float | None) -> StopCheck | None:
    """The ``should_stop`` of work due by ``deadline`` (``time.monotonic``, one clock for every
    process of the machine); None without a deadline (None or not finite)."""
    if deadline is None or not math.isfinite(deadline):
        return None
    return lambda: time.monotonic() >= deadline


def _check_stop(should_stop: StopCheck | None) -> None:
    if should_stop is not None and should_stop():
        raise WorkCancelled("the work was stopped before it finished (its deadline passed)")


class _Moments(Protocol):
    a: torch.Tensor
    c2: torch.Tensor
    mu: torch.Tensor
    s2: torch.Tensor

    @property
    def variance(self) -> torch.Tensor: ...


class FillModel(Protocol):
    """What the controller needs of a fill-factor model over ``x = [s, u]``."""

    train_X: np.ndarray
    train_y: np.ndarray

    def latent(self, X: torch.Tensor) -> Any: ...


class SoilModel(Protocol):
    """What the controller needs of one soil-state component model over ``ξ = [s′, v]``."""

    def latent(self, X: torch.Tensor) -> Any: ...

    def log_density_from_latent(self, lat: Any, y: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class ControlSettings:
    """Numerical settings of the controller (one place for every count and tolerance)."""

    starts: Literal["amortised", "training"] = "amortised"
    """Where :func:`optimise_scoop` starts a problem when its caller gives no starts:
    "amortised" (the default), from the best (by its cost at the problem's state) of the
    ``amortised_candidates`` nearest anchor states' solutions at the nearest grid target (a
    :class:`~bucketfill.models.starts.StartTable`, solved once per grid target by the
    "training" multi-start and polished; ``amortised_starts`` of them); "training", the
    method's multi-start from ``n_starts`` training samples. Measured on 235 recorded requests
    at the default sizes: the same decisions, no drag option's cost above the training starts'
    by more than 3 SE (2 below: better optima), a full-stroke decision 37.5 -> 28.3 ms (README).
    The first problem at a new grid target solves its table (~0.3 s at the default sizes; see
    :func:`prepare_starts`)."""
    amortised_starts: int = 1
    """Starts per problem from the table: of the ``amortised_candidates`` nearest anchors'
    solutions, the ones of lowest cost at the problem's own state."""
    amortised_candidates: int = 5
    """Nearest anchors whose solutions are screened (one batched cost evaluation) for a
    problem's amortised starts. Why screen: where the best of several local optima switches
    between neighbouring states, the nearest anchor's optimum can sit in the worse basin at the
    problem's state, and a start converges in its own basin."""
    amortised_target_step: float = 0.05
    """Spacing of the table's grid of targets (fill fraction)."""
    amortised_anchors: int = 500
    """Anchor states at most (the fill model's distinct training states; a seeded subset
    beyond this)."""
    amortised_polish: int = 5
    """Each anchor's problem is solved again from its own solution and those of this many
    nearest anchors, the best kept (0: no second pass)."""
    n_starts: int = 3
    """Multi-start count per soil state of the "training" starts: the nearest training samples
    in soil state, plus the sample among the ``neighbours`` nearest whose fill was closest to
    the target."""
    neighbours: int = 20
    max_iter: int = 30
    """Projected-Newton iterations at most."""
    gtol: float = 1e-7
    """Converged when the projected gradient (normalised action coordinates) is below this."""
    ftol: float = 1e-10
    """... or when no step size decreases the cost by more than this."""
    max_step: float = 0.5
    """Longest Newton step in normalised action coordinates (the box is [0, 1]³)."""
    line_search: tuple[float, ...] = (1.0, 0.35, 0.1)
    line_search_rule: Literal["best", "first"] = "best"
    """"best": every step size of ``line_search`` in one batched evaluation, the lowest value
    taken; "first": backtracking, the first that decreases the cost (one evaluation per
    problem where the full Newton step is accepted, as it is near a minimum)."""
    hessian: Literal["analytic", "fd", "autograd"] = "analytic"
    """Gradient and Hessian of the Newton step: in closed form from the fill model's
    ``latent_jet`` (one product with a cached matrix per action coordinate, no backward pass;
    models without ``latent_jet`` use "fd"), forward differences of autograd gradients (one
    batched evaluation of p + 1 gradients), or exact second-order autograd."""
    fd_step: float = 1e-5
    """Forward-difference step in normalised action coordinates."""
    samples: int = 64
    """k, importance samples per drag option."""
    sample_max_iter: int = 4
    """Newton iterations for the samples, warm-started from their option's optimum."""
    sample_gtol: float | None = 1e-5
    """``gtol`` of the look-ahead samples (None: ``gtol``). A sample's cost is one term of
    its option's expected cost, whose own error (the quadrature's estimate, or the importance
    standard error) is far above the scoop's tolerance: on the 16 recorded first requests of
    the service benchmark 1e-5 moved option costs by <= 0.12 of the quadrature's estimate and
    took ~12 % off the heaviest states' decisions; on 235 recorded requests the agreement with
    the method's reference path is unchanged (README). The scoop-now optimum, the one executed,
    keeps ``gtol``."""
    max_samples: int = 2048
    sample_chunk: int = 1024
    """Look-ahead samples optimised per batched call (bounds the memory of one decision)."""
    proposal_widening: float = 1.5
    """Standard-deviation factor of the moment-matched Gaussian proposal q."""
    seed: int = 0
    """Seed of the importance-sampling draws (common random numbers across drag options)."""
    warm_start: Literal["option", "predicted"] = "predicted"
    """Where each drag option's samples start: at the option's optimum ``u*`` ("option"), or
    at ``u*`` moved to first order with the sample's soil state ("predicted", see
    ``_predicted_starts``; fewer Newton iterations to the same optimum)."""
    curvature_reuse_rtol: float = 1e-4
    """The analytic Newton steps compute the noise variance's ``−2 JᵀAJ`` Hessian term once
    per problem (or take its option's, for a look-ahead sample) and reuse it while it is below
    this fraction of the Hessian's norm (a relative error of that order in the step's Hessian
    only: the values, gradients and stopping tests stay exact); 0 computes it at every step."""
    engine: Literal["compiled", "numpy"] = "compiled"
    """What runs the analytic Newton loop on the fill model's fused jet: "compiled", the same
    iteration as compiled code (:mod:`bucketfill.models.compiled`, numba; its optima equal the
    numpy loop's to round-off, a full-stroke decision about twice as fast, see the README), or
    "numpy", the loop of numpy operations (what "compiled" falls back to without numba)."""
    sampler: Literal["importance", "quadrature"] = "quadrature"
    """How ``C_d`` integrates over the soil state after a drag when the caller gives no sample
    count: a deterministic quadrature rule (``quadrature_rule``) on the
    moment-matched Gaussian, weighted by the soil models' density ratio (the default: the
    same decisions as the method's 64 importance samples on all but one near-tie of 230–231
    recorded requests, in about three quarters of the time, see the README), or ``samples``
    importance samples from the widened proposal (the method's estimator). A caller that
    asks for ``k`` samples (:func:`decide_transition`'s ``k``) gets importance sampling with
    ``k`` draws whatever this says."""
    quadrature_rule: Literal["degree7", "product"] = "degree7"
    """The quadrature's rule over the soil state: "degree7" (the default), for two soil
    components a fully symmetric 12-node rule exact for every polynomial of total degree <= 7
    under the standard bivariate normal (positive weights; see :func:`_degree7_rule`), the
    product rule for any other number of components; or "product", the Gauss–Hermite product
    rule of ``quadrature_nodes`` nodes per component (25 at the default 5). On 235 recorded
    requests both decided as the 9 × 9 product rule on all, the 12-node rule's option costs
    nearer to it (median 0.011 against 0.025 importance-sampling standard errors), with half
    the look-ahead samples (see the README)."""
    quadrature_nodes: int = 5
    """Nodes per soil component of the product rule: odd, >= 3 (the inner three carry the
    embedded rule of the error estimate)."""
    lookahead_precision: Literal["float32", "float64"] = "float32"
    """The precision of the soil models' triangular solves in the drag look-ahead (their
    predictive variances after each option; ``latent_lookahead`` where a model has it, else
    ``latent``): "float32" (the default: half the time of those solves, which are memory-bound
    on the n × n factors; on 235 recorded requests the same decisions as "float64" and option
    costs within 0.0085 of the importance sampler's standard errors, see the README) or
    "float64". The means, the fill model and every other part of the decision stay float64."""


@dataclass(frozen=True)
class DragOption:
    """The expected cost of dragging ``length`` more and then scooping optimally."""

    length: float
    cost: float
    stderr: float
    """Monte Carlo standard error of ``cost`` (self-normalised importance sampling); for the
    quadrature sampler, its error estimate (the difference to the rule's embedded
    lower-degree rule)."""
    n_samples: int
    ess: float
    """Effective sample size of the importance (or quadrature) weights."""


@dataclass(frozen=True)
class TransitionDecision:
    decision: Literal["scoop", "drag"]
    scoop: ScoopResult
    """The best scoop from the current soil state."""
    scoop_cost: float
    drag_step: float
    drag_options: list[DragOption] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# validation helpers


def _as_2d(name: str, value: Any, cols: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise InputError(f"{name} must be a 2-D array, got shape {arr.shape}", field=name)
    if cols is not None and arr.shape[1] != cols:
        raise InputError(f"{name} must have {cols} columns, got {arr.shape[1]}", field=name)
    if arr.shape[0] == 0:
        raise InputError(f"{name} is empty", field=name)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or infinite values", field=name)
    return arr


# ---------------------------------------------------------------------------------------------
# the scoop cost


def scoop_cost(
    model: FillModel, S: torch.Tensor, U: torch.Tensor, y_d: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``C_s``, predictive mean and variance for soil states ``S`` (b, n_s), actions ``U`` (b, 3).

    Returns torch tensors (b,), differentiable in ``U`` (and ``S``).
    """
    lat = model.latent(torch.cat([S, U], dim=-1))
    var = lat.variance
    cost = var + (lat.a - y_d) ** 2
    return cost, lat.a, var


def scoop_cost_jet(
    model: Any, S: torch.Tensor, U: torch.Tensor, y_d: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``C_s`` (b,) with its gradient (b, 3) and Hessian (b, 3, 3) in the action ``U``, in
    closed form from ``model.latent_jet`` (the fill model's inputs are ``[S, U]``); see
    :func:`cost_from_jet`."""
    n_x = S.shape[1]
    return cost_from_jet(model.latent_jet(torch.cat([S, U], dim=-1),
                                          cols=range(n_x, n_x + U.shape[1])), y_d)


def _cost_terms(jet: Any, y_d: float, exp: Callable[[Any], Any]) -> tuple[Any, Any, Any, Any]:
    """``C_s``, its gradient, its Hessian and ``e = exp(μ + σ²/2)`` from a jet of torch tensors
    or numpy arrays (``exp`` the matching exponential); see :func:`cost_from_jet`."""
    e = exp(jet.mu + 0.5 * jet.s2)
    t = jet.dmu + 0.5 * jet.ds2
    r = jet.a - y_d
    cost = jet.c2 + e + r**2
    grad = jet.dc2 + e[:, None] * t + 2.0 * r[:, None] * jet.da
    hess = (
        jet.hc2
        + e[:, None, None] * (t[:, :, None] * t[:, None, :] + jet.hmu + 0.5 * jet.hs2)
        + 2.0 * jet.da[:, :, None] * jet.da[:, None, :]
        + 2.0 * r[:, None, None] * jet.ha
    )
    return cost, grad, hess, e


def cost_from_jet(jet: Any, y_d: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``C_s``, its gradient and Hessian from a :class:`~bucketfill.models.jet.LatentJet`.

    With ``e = exp(μ + σ²/2)`` and ``t = ∇μ + ½∇σ²``: ``C = c² + e + (a − y_d)²``,
    ``∇C = ∇c² + e t + 2 (a − y_d) ∇a``, ``∇²C = ∇²c² + e (t tᵀ + ∇²μ + ½∇²σ²) + 2 ∇a ∇aᵀ
    + 2 (a − y_d) ∇²a`` (without the variances' curvature terms when the jet was computed
    without them).
    """
    cost, grad, hess, _ = _cost_terms(jet, y_d, torch.exp)
    return cost, grad, hess


def _cost_from_jet_np(jet: Any, y_d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
    """:func:`cost_from_jet` on numpy arrays (:class:`~bucketfill.models.jet.JetArrays`), and
    ``e = exp(μ + σ²/2)`` (r,), the factor of the noise variance's curvature term."""
    return _cost_terms(jet, y_d, np.exp)


# ---------------------------------------------------------------------------------------------
# a batched projected Newton method on the unit box


@dataclass(frozen=True)
class BoxResult:
    z: torch.Tensor
    """Minimisers, (b, p), in [0, 1]."""
    f: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    failed: torch.Tensor | None = None
    """(b,) bool: stopped because the gradient or Hessian was not finite (their ``z`` is the
    last finite point); None in results built before this field existed."""


Derivatives = Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
"""``derivs(z, idx, full=True) -> (f (r,), gradient (r, p), Hessian (r, p, p))`` of the problems
``idx``; ``full=False`` may leave out Hessian terms that cost more than the value (the line
search of :func:`_minimise_dense` asks for those only where a further step needs them)."""


def minimise_on_unit_box(
    fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    z0: torch.Tensor,
    settings: ControlSettings,
    should_stop: StopCheck | None = None,
    derivs: Derivatives | None = None,
) -> BoxResult:
    """Minimise ``b`` independent smooth functions of ``p`` variables over ``[0, 1]^p``.

    ``fn(z, idx)`` evaluates the functions of the problems ``idx`` (long (r,)) at ``z`` (r, p)
    and returns (r,). Each iteration takes, for every problem still running, a saddle-free
    Newton step (Hessian eigenvalues replaced by their absolute values, floored; the Hessian by
    forward differences of autograd gradients unless ``settings.hessian == "autograd"``) on the free
    variables (those not held at a bound by the gradient), then the best of a few step sizes
    in one batched evaluation. Problems stop independently. ``derivs`` (optional) gives the
    value, gradient and Hessian in closed form; ``fn`` is then not used: the line search
    backtracks with ``derivs`` itself (the first step size that decreases the cost) and an
    accepted point's derivatives serve the next iteration (:func:`_minimise_dense`).
    ``should_stop`` (optional) is asked before each of an iteration's two batched evaluations;
    when it answers True the call raises :class:`~bucketfill.core.errors.WorkCancelled`.
    """
    b, p = z0.shape
    z = z0.detach().clone().clamp(0.0, 1.0)
    all_idx = torch.arange(b)
    f = torch.full((b,), math.inf, dtype=z.dtype)  # set from each iteration's first evaluation
    iters = torch.zeros(b, dtype=torch.long)
    done = torch.zeros(b, dtype=torch.bool)
    failed = torch.zeros(b, dtype=torch.bool)
    alphas = torch.tensor(settings.line_search, dtype=z.dtype)
    n_alpha = alphas.numel()
    eye = torch.eye(p, dtype=z.dtype)
    if derivs is not None:
        return _minimise_dense(derivs, z, settings, should_stop)
    for _ in range(settings.max_iter):
        idx = all_idx[~done]
        if idx.numel() == 0:
            break
        _check_stop(should_stop)
        r = idx.numel()
        zd = z[idx]
        if settings.hessian == "autograd":
            zi = zd.clone().requires_grad_(True)
            fi = fn(zi, idx)
            (g,) = torch.autograd.grad(fi.sum(), zi, create_graph=True)
            f0 = fi.detach()
            rows = [torch.autograd.grad(g[:, k].sum(), zi, retain_graph=k < p - 1)[0]
                    for k in range(p)]
            H = torch.stack(rows, dim=1).detach()
            g = g.detach()
        else:
            # gradient at z and at z + h e_k (k < p) in one batched evaluation; the Hessian's
            # columns are the forward differences of the gradient
            h = settings.fd_step
            zs = torch.cat([zd[None], zd[None] + h * eye[:, None, :]], dim=0).reshape(-1, p)
            zs.requires_grad_(True)
            fs = fn(zs, idx.repeat(p + 1))
            (gs,) = torch.autograd.grad(fs.sum(), zs)
            f0 = fs.detach()[:r]
            gs = gs.reshape(p + 1, r, p)
            g = gs[0]
            H = ((gs[1:] - g[None]) / h).permute(1, 2, 0)
        f[idx] = torch.where(torch.isfinite(f0), f0, torch.full_like(f0, math.inf))
        H = 0.5 * (H + H.transpose(1, 2))
        held = ((zd <= 1e-12) & (g > 0)) | ((zd >= 1.0 - 1e-12) & (g < 0))
        free = (~held).to(z.dtype)
        g_free = g * free
        pg = g_free.abs().amax(dim=1)
        conv_now = pg < settings.gtol
        iters[idx] += 1
        done[idx[conv_now]] = True
        go = ~conv_now  # the others take a step
        if not bool(go.any()):
            continue
        idx, zd, H, g_free, free = idx[go], zd[go], H[go], g_free[go], free[go]
        # restrict the Hessian to the free variables: identity on held ones
        mask = free[:, :, None] * free[:, None, :]
        Hf = H * mask + eye * (1.0 - free)[:, :, None]
        # a problem whose derivatives overflowed (extreme but finite inputs) stops where it is,
        # reported as failed, instead of taking the whole batch down in eigh
        sane = torch.isfinite(Hf).flatten(1).all(dim=1) & torch.isfinite(g_free).all(dim=1)
        if not bool(sane.all()):
            done[idx[~sane]] = True
            failed[idx[~sane]] = True
            idx, zd, Hf, g_free, free = idx[sane], zd[sane], Hf[sane], g_free[sane], free[sane]
            if idx.numel() == 0:
                continue
        try:
            evals, evecs = torch.linalg.eigh(Hf)
        except torch.linalg.LinAlgError:  # eigh did not converge: take gradient steps this time
            evals = torch.ones(Hf.shape[:2], dtype=Hf.dtype)
            evecs = eye.expand_as(Hf).clone()
        scale = evals.abs().amax(dim=1, keepdim=True).clamp_min(1e-12)
        evals = evals.abs().clamp_min(1e-6 * scale)
        step = -(evecs @ ((evecs.transpose(1, 2) @ g_free[:, :, None]) / evals[:, :, None]))[..., 0]
        step = step * free
        norm = step.norm(dim=1, keepdim=True)
        step = step * torch.clamp(settings.max_step / norm.clamp_min(1e-300), max=1.0)
        cand = (zd[:, None, :] + alphas[None, :, None] * step[:, None, :]).clamp(0.0, 1.0)
        _check_stop(should_stop)  # again before the line search, the other batched evaluation
        if settings.line_search_rule == "first":
            best_f, new_z = _first_decrease(fn, idx, cand, f[idx] - settings.ftol, should_stop)
        else:
            with torch.no_grad():
                fc = fn(cand.reshape(-1, p), idx.repeat_interleave(n_alpha)).reshape(-1, n_alpha)
            fc = torch.where(torch.isfinite(fc), fc, torch.full_like(fc, math.inf))
            best_f, best_k = fc.min(dim=1)
            new_z = cand[torch.arange(idx.numel()), best_k]
        improved = best_f < f[idx] - settings.ftol
        z[idx] = torch.where(improved[:, None], new_z, zd)
        f[idx] = torch.where(improved, best_f, f[idx])
        done[idx] = ~improved
    return BoxResult(z=z, f=f, iterations=iters, converged=done & ~failed, failed=failed)


def _first_decrease(
    fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], idx: torch.Tensor,
    cand: torch.Tensor, below: torch.Tensor, should_stop: StopCheck | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Backtracking: for each problem, the first candidate step (in the order of
    ``settings.line_search``) whose value is below ``below``; the problems that one step size
    satisfies are not evaluated at the next. Returns (value, point); a problem that no step
    satisfies gets its last candidate's (not below ``below``, so it is not taken)."""
    r, n_alpha, _ = cand.shape
    best_f = torch.full((r,), math.inf, dtype=cand.dtype)
    new_z = cand[:, -1].clone()
    todo = torch.arange(r)
    for k in range(n_alpha):
        if k:
            _check_stop(should_stop)
        with torch.no_grad():
            fk = fn(cand[todo, k], idx[todo])
        fk = torch.where(torch.isfinite(fk), fk, torch.full_like(fk, math.inf))
        ok = fk < below[todo]
        if k == n_alpha - 1:
            ok = torch.ones_like(ok)
        take = todo[ok]
        best_f[take] = fk[ok]
        new_z[take] = cand[take, k]
        todo = todo[~ok]
        if todo.numel() == 0:
            break
    return best_f, new_z


def _newton_step(g: torch.Tensor, H: torch.Tensor, free: torch.Tensor,
                 settings: ControlSettings) -> torch.Tensor:
    """The saddle-free Newton step (r, p) on the free variables (``free`` 1.0 / 0.0), its length
    capped at ``settings.max_step``; ``H`` symmetric, ``g`` zero on the held variables."""
    p = g.shape[1]
    eye = torch.eye(p, dtype=g.dtype)
    Hf = H * (free[:, :, None] * free[:, None, :]) + eye * (1.0 - free)[:, :, None]
    try:
        evals, evecs = torch.linalg.eigh(Hf)
    except torch.linalg.LinAlgError:  # eigh did not converge: gradient steps this time
        evals = torch.ones(Hf.shape[:2], dtype=Hf.dtype)
        evecs = eye.expand_as(Hf).clone()
    scale = evals.abs().amax(dim=1, keepdim=True).clamp_min(1e-12)
    evals = evals.abs().clamp_min(1e-6 * scale)
    step = -(evecs @ ((evecs.transpose(1, 2) @ g[:, :, None]) / evals[:, :, None]))[..., 0]
    step = step * free
    norm = step.norm(dim=1, keepdim=True)
    return step * torch.clamp(settings.max_step / norm.clamp_min(1e-300), max=1.0)


def _minimise_dense(derivs: Derivatives, z: torch.Tensor, settings: ControlSettings,
                    should_stop: StopCheck | None) -> BoxResult:
    """:func:`minimise_on_unit_box` where ``derivs`` costs about one evaluation: the same
    saddle-free Newton steps and stopping tests, with a backtracking line search evaluated by
    ``derivs`` itself, so that an accepted point's derivatives serve the next iteration (one
    evaluation per iteration near a minimum). The running problems are gathered once per
    iteration and computed as one dense batch."""
    b, p = z.shape
    all_idx = torch.arange(b)
    f, g, H = derivs(z, all_idx)
    f = torch.where(torch.isfinite(f), f, torch.full_like(f, math.inf))
    exact = torch.ones(b, dtype=torch.bool)  # H complete (not only the line search's part)
    iters = torch.zeros(b, dtype=torch.long)
    done = torch.zeros(b, dtype=torch.bool)
    failed = torch.zeros(b, dtype=torch.bool)
    for _ in range(settings.max_iter):
        idx = all_idx[~done]
        if idx.numel() == 0:
            break
        _check_stop(should_stop)
        zi, fi, gi = z[idx], f[idx], g[idx]
        held = ((zi <= 1e-12) & (gi > 0)) | ((zi >= 1.0 - 1e-12) & (gi < 0))
        free = (~held).to(z.dtype)
        gf = gi * free
        iters[idx] += 1
        conv = gf.abs().amax(dim=1) < settings.gtol
        redo = idx[~conv & ~exact[idx]]  # a step is due: the Hessian in full where it is not
        if redo.numel():
            _, _, H[redo] = derivs(z[redo], redo)
            exact[redo] = True
        Hi = H[idx]
        Hi = 0.5 * (Hi + Hi.transpose(1, 2))
        sane = torch.isfinite(Hi).flatten(1).all(dim=1) & torch.isfinite(gf).all(dim=1)
        stop = conv | ~sane
        failed[idx] = ~conv & ~sane
        go = ~stop
        if not bool(go.any()):
            done[idx] = True
            continue
        # problems that stop take a zero step (finite stand-ins keep eigh well defined)
        eye = torch.eye(p, dtype=z.dtype)
        Hs = torch.where(go[:, None, None], Hi, eye)
        gs = torch.where(go[:, None], gf, torch.zeros_like(gf))
        step = _newton_step(gs, Hs, free, settings)
        pending = go.clone()
        nz, nf, ng, nH = zi.clone(), fi.clone(), gi.clone(), Hi.clone()
        for k, alpha in enumerate(settings.line_search):
            if k:
                _check_stop(should_stop)
            sub = torch.nonzero(pending)[:, 0]
            cand = (zi[sub] + alpha * step[sub]).clamp(0.0, 1.0)
            fc, gc, Hc = derivs(cand, idx[sub], full=False)
            fc = torch.where(torch.isfinite(fc), fc, torch.full_like(fc, math.inf))
            ok = fc < fi[sub] - settings.ftol
            acc = sub[ok]
            nz[acc], nf[acc], ng[acc], nH[acc] = cand[ok], fc[ok], gc[ok], Hc[ok]
            pending[acc] = False
            if not bool(pending.any()):
                break
        z[idx], f[idx], g[idx], H[idx] = nz, nf, ng, nH
        exact[idx] = exact[idx] & pending  # an accepted point's Hessian lacks the full terms
        done[idx] = stop | pending  # converged, failed, or no step size decreased the cost
    return BoxResult(z=z, f=f, iterations=iters, converged=done & ~failed, failed=failed)


FusedDerivatives = Callable[[np.ndarray, np.ndarray],
                            tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
"""``derivs(z, idx) -> (f (r,), gradient (r, p), Hessian (r, p, p), aux (r, q), state (r, w))``
of the problems ``idx`` on numpy arrays (:func:`_minimise_dense_np`), the Hessian without the
terms that ``curvature`` adds; ``aux`` and ``state`` are kept with each problem's point."""

Curvature = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``curvature(idx, state, aux, free, H) -> (r, p, p)``: the Hessian terms ``derivs`` leaves
out, at the kept points of the problems ``idx`` (their ``state`` and ``aux``; ``H`` their
Hessian without the terms), in the block of the variables ``free`` (r, p) bool marks (zero
elsewhere: the Newton step reads only that block)."""


@dataclass(frozen=True)
class _BoxArrays:
    """:class:`BoxResult` on numpy arrays, with each problem's ``aux`` at its point."""

    z: np.ndarray
    f: np.ndarray
    aux: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    failed: np.ndarray


def _newton_step_np(g: np.ndarray, H: np.ndarray, free: np.ndarray,
                    settings: ControlSettings) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_newton_step` on numpy arrays; with whether each free block is positive
    definite (the step then the quadratic model's minimiser, unless capped)."""
    p = g.shape[1]
    eye = np.eye(p)
    Hf = H * (free[:, :, None] * free[:, None, :]) + eye * (1.0 - free)[:, :, None]
    try:
        evals, evecs = np.linalg.eigh(Hf)
    except np.linalg.LinAlgError:  # eigh did not converge: gradient steps this time
        evals, evecs = np.ones(Hf.shape[:2]), np.broadcast_to(eye, Hf.shape).copy()
    scale = np.maximum(np.abs(evals).max(axis=1, keepdims=True), 1e-12)
    pd = evals.min(axis=1) > 0
    evals = np.maximum(np.abs(evals), 1e-6 * scale)
    coef = np.einsum("rji,rj->ri", evecs, g) / evals
    step = -np.einsum("rij,rj->ri", evecs, coef) * free
    norm = np.sqrt((step * step).sum(axis=1, keepdims=True))
    return step * np.minimum(settings.max_step / np.maximum(norm, 1e-300), 1.0), pd


_MODEL_GAIN_FTOL = 1.0
""":func:`_minimise_dense_np` stops a problem, without evaluating its step, where the quadratic
model (positive definite) gains less than this fraction of ``ControlSettings.ftol``. At 1 (was
0.1): on the 16 states of bench_service the evaluated rows and calls fall by ~11 % (mean
modelled evaluation time 15.4 -> 13.7 ms, the heaviest state 27.3 -> 23.6 ms), the drag
options' costs move by at most 3e-8 of their standard errors."""

_ALL_STEPS_ROWS = 36
""":func:`_minimise_dense_np` evaluates all step sizes of the line search at once while the
problems that take a step times the step sizes are at most this many rows."""


def _minimise_dense_np(derivs: FusedDerivatives, curvature: Curvature, z0: np.ndarray,
                       settings: ControlSettings, should_stop: StopCheck | None) -> _BoxArrays:
    """:func:`_minimise_dense` on numpy arrays, with the same saddle-free Newton steps,
    backtracking line search and stopping tests; its per-iteration work is a few dozen small
    numpy operations instead of hundreds of torch ones (what small batches are bound by).

    Every point is evaluated without the Hessian's costly terms; ``curvature`` adds them, from
    the state kept with the point, only where a step is due and only in the free variables'
    block (which is all the step reads), so a start that has already converged, and the
    variables held at a bound, cost no more than the value and gradient."""
    z = np.clip(np.array(z0, dtype=np.float64), 0.0, 1.0)
    b, p = z.shape
    all_idx = np.arange(b)
    f, g, H, aux, state = derivs(z, all_idx)
    f = np.where(np.isfinite(f), f, math.inf)
    exact = np.zeros(b, dtype=bool)  # H has the curvature terms at the current point
    iters = np.zeros(b, dtype=np.int64)
    done = np.zeros(b, dtype=bool)
    failed = np.zeros(b, dtype=bool)
    eye = np.eye(p)

    def accept(idx: np.ndarray, pending: np.ndarray, rows: np.ndarray, pick: np.ndarray,
               *point: np.ndarray) -> None:
        # the iteration's problems ``rows`` (of ``idx``) move to their candidates ``pick``
        at = idx[rows]
        for kept, new in zip((z, f, g, H, aux, state), point, strict=True):
            kept[at] = new[pick]
        exact[at] = False  # an accepted point's Hessian lacks the curvature terms
        pending[rows] = False

    for _ in range(settings.max_iter):
        idx = all_idx[~done]
        if idx.size == 0:
            break
        _check_stop(should_stop)
        zi, fi, gi = z[idx], f[idx], g[idx]
        held = ((zi <= 1e-12) & (gi > 0)) | ((zi >= 1.0 - 1e-12) & (gi < 0))
        free = (~held).astype(np.float64)
        gf = gi * free
        iters[idx] += 1
        conv = np.abs(gf).max(axis=1) < settings.gtol
        due = ~conv & ~exact[idx]  # a step is due: the curvature terms where they are missing
        if due.any():
            redo = idx[due]
            H[redo] = H[redo] + curvature(redo, state[redo], aux[redo], ~held[due], H[redo])
            exact[redo] = True
        Hi = H[idx]
        Hi = 0.5 * (Hi + Hi.swapaxes(1, 2))
        sane = np.isfinite(Hi).all(axis=(1, 2)) & np.isfinite(gf).all(axis=1)
        stop = conv | ~sane
        failed[idx] = ~conv & ~sane
        go = ~stop
        if not go.any():
            done[idx] = True
            continue
        # problems that stop take a zero step (finite stand-ins keep eigh well defined)
        Hs = np.where(go[:, None, None], Hi, eye)
        gs = np.where(go[:, None], gf, 0.0)
        step, pd = _newton_step_np(gs, Hs, free, settings)
        # where the Hessian is positive definite, the quadratic model's decrease along the
        # step bounds what any of the step sizes can gain to its third-order error (a shorter
        # step α gains (2α − α²) times the full step's): a problem whose model gains less than
        # ftol has converged by the ftol test (no step size would decrease the cost by more
        # than ftol), and is not evaluated again
        gain = -((gs * step).sum(axis=1) + 0.5 * np.einsum("ri,rij,rj->r", step, Hs, step))
        flat = go & pd & (gain < _MODEL_GAIN_FTOL * settings.ftol)
        pending = go & ~flat
        alphas = np.asarray(settings.line_search, dtype=np.float64)

        sub = np.nonzero(pending)[0]
        together = sub.size * alphas.size <= _ALL_STEPS_ROWS
        if together and sub.size:
            # few problems: every step size in one evaluation (its cost is the pass over the
            # n × n inverses, whatever the rows), then each problem's first that decreases,
            # as the backtracking below takes it
            n_a = alphas.size
            cand = np.clip(zi[sub][:, None, :] + alphas[None, :, None] * step[sub][:, None, :],
                           0.0, 1.0).reshape(-1, p)
            fc, gc, Hc, ac, sc = derivs(cand, np.repeat(idx[sub], n_a))
            fc = np.where(np.isfinite(fc), fc, math.inf).reshape(-1, n_a)
            ok = fc < fi[sub][:, None] - settings.ftol
            hit = ok.any(axis=1)
            pick = np.arange(sub.size)[hit] * n_a + ok[hit].argmax(axis=1)
            accept(idx, pending, sub[hit], pick, cand, fc.reshape(-1), gc, Hc, ac, sc)
        for k, alpha in enumerate(() if together else alphas):
            if not pending.any():
                break
            if k:
                _check_stop(should_stop)
            sub = np.nonzero(pending)[0]
            cand = np.clip(zi[sub] + alpha * step[sub], 0.0, 1.0)
            fc, gc, Hc, ac, sc = derivs(cand, idx[sub])
            fc = np.where(np.isfinite(fc), fc, math.inf)
            ok = fc < fi[sub] - settings.ftol
            accept(idx, pending, sub[ok], ok, cand, fc, gc, Hc, ac, sc)
        # converged, failed, or no step size decreased (or could decrease) the cost
        done[idx] = stop | pending | flat
    return _BoxArrays(z=z, f=f, aux=aux, iterations=iters, converged=done & ~failed,
                      failed=failed)


# ---------------------------------------------------------------------------------------------
# the scoop optimiser


def _starts(
    model: FillModel, S: np.ndarray, y_d: float, bounds: np.ndarray, settings: ControlSettings
) -> np.ndarray:
    """Initial actions (b, m, 3) from representative training samples (see ControlSettings)."""
    X = np.asarray(model.train_X, dtype=np.float64)
    y = np.asarray(model.train_y, dtype=np.float64)
    n_s = S.shape[1]
    S_tr, U_tr = X[:, :n_s], X[:, n_s:]
    scale = S_tr.std(axis=0)
    scale[scale <= 0] = 1.0
    d2 = (((S[:, None, :] - S_tr[None, :, :]) / scale) ** 2).sum(-1)  # (b, n)
    near = nearest(d2, settings.neighbours)
    m_near = max(settings.n_starts - 1, 1)
    chosen = [near[:, :m_near]]
    if settings.n_starts > 1:
        err = (y[near] - y_d) ** 2
        chosen.append(np.take_along_axis(near, err.argmin(axis=1)[:, None], axis=1))
    idx = np.concatenate(chosen, axis=1)
    starts = U_tr[idx]
    return np.clip(starts, bounds[:, 0], bounds[:, 1])


def _check_start_settings(settings: ControlSettings) -> None:
    """``InputError`` naming a bad start setting."""
    if settings.starts not in ("amortised", "training"):
        raise InputError(f"unknown starts {settings.starts!r} (amortised or training)",
                         field="starts")
    for name in ("amortised_starts", "amortised_candidates", "n_starts", "amortised_anchors"):
        v = getattr(settings, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InputError(f"{name} must be an integer >= 1, got {v!r}", field=name)
    v = settings.amortised_polish
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise InputError(f"amortised_polish must be an integer >= 0, got {v!r}",
                         field="amortised_polish")
    step = settings.amortised_target_step
    if isinstance(step, bool) or not isinstance(step, int | float) or \
            not (math.isfinite(step) and 0 < step <= 1):
        raise InputError(f"amortised_target_step must be in (0, 1], got {step!r}",
                         field="amortised_target_step")


_TABLE_DISTANCES = 1 << 22
"""A start table's solve takes at most this many anchor × training-point distances at once
(the training starts' search; 32 MB), so a large data set (a sparse model's) solves its anchors
in chunks."""


def _start_table(model: FillModel, n_x: int, bounds: np.ndarray, settings: ControlSettings,
                 should_stop: StopCheck | None) -> tuple[StartTable, Callable[..., np.ndarray]]:
    """The amortised starts' table of ``model`` for states of ``n_x`` columns in ``bounds``,
    and the solver that fills it (``InputError`` for a model that cannot hold one)."""
    training = replace(settings, starts="training")
    # anchors per call: the training starts' distances are (anchors, n_train), kept <= 4M
    chunk = max(1, _TABLE_DISTANCES // max(1, len(np.asarray(model.train_y))))

    def solve(A: np.ndarray, target: float, U0: np.ndarray | None) -> np.ndarray:
        res = [r for i in range(0, A.shape[0], chunk)
               for r in optimise_scoop(model, A[i:i + chunk], target, bounds, settings=training,
                                       starts=None if U0 is None else U0[i:i + chunk],
                                       should_stop=should_stop)]
        return np.stack([r.action for r in res])

    # the key: what the table's solves depend on (the screening of its candidates not)
    key = (bounds.tobytes(), n_x, replace(training, amortised_starts=1, amortised_candidates=1))
    table = start_table(
        model, key,
        lambda: StartTable(anchor_states(model.train_X, n_x, settings.amortised_anchors),
                           settings.amortised_target_step, settings.amortised_polish))
    return table, solve


def prepare_starts(model: FillModel, n_x: int, targets: Sequence[float], bounds: Any,
                   settings: ControlSettings | None = None) -> list[float]:
    """Solve the amortised starts' table of ``model`` now for the grid targets nearest
    ``targets`` (as the first problem at each would; a service does it at load, so that no
    request waits for it). Returns the grid targets solved; nothing for ``starts="training"``
    or a model that cannot hold a table."""
    settings = settings or ControlSettings()
    _check_start_settings(settings)
    bounds = check_bounds(bounds)
    goals = [check_target(t) for t in targets]
    if settings.starts != "amortised" or not goals:
        return []
    try:
        table, solve = _start_table(model, int(n_x), bounds, settings, None)
    except InputError:
        return []
    index = sorted({table.grid_index(t) for t in goals})
    for i in index:
        table.actions(i, solve)
    return [i * table.target_step for i in index]


def _default_starts(model: FillModel, S: np.ndarray, y_d: float, bounds: np.ndarray,
                    settings: ControlSettings, should_stop: StopCheck | None) -> np.ndarray:
    """Starts (b, m, 3) of problems whose caller gives none (``settings.starts``)."""
    _check_start_settings(settings)
    if settings.starts == "training":
        return _starts(model, S, y_d, bounds, settings)
    try:
        table, solve = _start_table(model, S.shape[1], bounds, settings, should_stop)
    except InputError:  # a model that cannot hold a table starts from the training samples
        return _starts(model, S, y_d, bounds, settings)
    m = max(settings.amortised_candidates, settings.amortised_starts)
    U0 = np.clip(table.starts(S, y_d, m, solve), bounds[:, 0], bounds[:, 1])
    keep = min(settings.amortised_starts, U0.shape[1])
    if keep == U0.shape[1]:
        return U0
    b = S.shape[0]
    with torch.no_grad():
        cost = scoop_cost(model, torch.as_tensor(np.repeat(S, U0.shape[1], axis=0)),
                          torch.as_tensor(U0.reshape(-1, 3)), y_d)[0].numpy()
    cost = np.where(np.isfinite(cost), cost, np.inf).reshape(b, -1)
    best = np.argsort(cost, axis=1, kind="stable")[:, :keep]
    return np.take_along_axis(U0, best[:, :, None], axis=1)


def _jet_derivatives(
    model: Any, S_rep: torch.Tensor, y_d: float, lo: torch.Tensor, width: torch.Tensor, n: int,
) -> Derivatives:
    """``derivs`` for :func:`minimise_on_unit_box` over the actions of the ``n`` fixed states
    ``S_rep``, in normalised box coordinates, from the fill model's bound jet."""
    n_x = S_rep.shape[1]
    bound = model.bind_jet(torch.cat([S_rep, torch.zeros((n, 3), dtype=S_rep.dtype)], -1),
                           cols=range(n_x, n_x + 3))
    w2 = width[:, None] * width[None, :]

    def derivs(z: torch.Tensor, idx: torch.Tensor, full: bool = True
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cost, grad, hess = cost_from_jet(bound.at(idx, lo + z * width, curvature=full), y_d)
        return cost, grad * width, hess * w2

    return derivs


def _fused(model: Any, settings: ControlSettings) -> bool:
    """Whether the analytic path runs on ``model``'s fused jet (``bind_fused_jet``)."""
    return settings.hessian == "analytic" and callable(getattr(model, "bind_fused_jet", None))


def _fused_scoop(
    model: Any, S: np.ndarray, y_d: float, bounds: np.ndarray, settings: ControlSettings,
    U0: np.ndarray, should_stop: StopCheck | None, kept_qs2: np.ndarray | None = None,
) -> tuple[_BoxArrays, np.ndarray]:
    """Minimise the scoop cost over the actions of the states ``S`` (b, n_x) from the starts
    ``U0`` (b, m, 3) by :func:`_minimise_dense_np` on the fill model's fused jet
    (``bind_fused_jet``). Returns the loop's result (``aux``: the predictive mean and variance
    at each point) and each state's best cost (b,).

    The noise variance's curvature term ``½ e ∇²σ²``'s ``−2 JᵀAJ`` part (a product with g's
    n × n inverse per free variable) is, for a problem where it is below
    ``settings.curvature_reuse_rtol`` of the Hessian's norm, computed once and reused at the
    problem's later steps (the Hessian of a Newton step only; values and gradients stay exact,
    so do the stopping tests and the optimum). ``kept_qs2`` (b · m, 3, 3) (optional, raw
    units): that term's ``qs2`` for each problem from a nearby point (the option's optimum for
    a look-ahead sample), taken where it passes the same test, so no problem computes it."""
    b, m = U0.shape[:2]
    n_x = S.shape[1]
    lo = bounds[:, 0]
    width = bounds[:, 1] - bounds[:, 0]
    span = np.where(width > 0, width, 1.0)
    bound = model.bind_fused_jet(np.hstack([np.repeat(S, m, axis=0), np.zeros((b * m, 3))]),
                                 range(n_x, n_x + 3))
    w2 = width[:, None] * width[None, :]

    def derivs(z: np.ndarray, idx: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        jet, state = bound.evaluate(idx, lo + z * width)
        cost, grad, hess, e = _cost_from_jet_np(jet, y_d)
        return cost, grad * width, hess * w2, np.stack([jet.a, jet.c2 + e, e], axis=1), state

    rtol = settings.curvature_reuse_rtol
    kept = (np.zeros((b * m, 3, 3)) if kept_qs2 is None
            else np.array(kept_qs2, dtype=np.float64, order="C"))
    reuse = np.zeros(b * m, dtype=bool) if kept_qs2 is None else np.ones(b * m, dtype=bool)

    def curvature(idx: np.ndarray, state: np.ndarray, aux: np.ndarray, free: np.ndarray,
                  H: np.ndarray) -> np.ndarray:
        e = aux[:, 2, None, None]
        qc2 = bound.curvature(state, free, terms=(True, False))[0]
        base = np.sqrt(((H + qc2 * w2) ** 2).sum(axis=(1, 2)))
        ru = reuse[idx]
        if ru.any():  # a kept term is used only while it stays small against this Hessian
            small = np.sqrt(((0.5 * e[ru] * kept[idx[ru]] * w2) ** 2).sum(axis=(1, 2)))
            ru[ru] = small <= rtol * base[ru]
        qs2 = np.zeros_like(qc2)
        if (~ru).any():
            fresh = bound.curvature(state[~ru], free[~ru], terms=(False, True))[1]
            qs2[~ru] = fresh
            kept[idx[~ru]] = fresh
            small = np.sqrt(((0.5 * e[~ru] * fresh * w2) ** 2).sum(axis=(1, 2)))
            reuse[idx[~ru]] = small <= rtol * base[~ru]
        if ru.any():
            mask = free[ru]
            qs2[ru] = kept[idx[ru]] * (mask[:, :, None] & mask[:, None, :])
        return (qc2 + 0.5 * e * qs2) * w2

    z0 = (U0.reshape(-1, 3) - lo) / span
    if settings.engine == "compiled" and compiled.AVAILABLE:
        z, fz, aux, iters, conv, failed = compiled.minimise(
            bound, lo, width, y_d, z0, settings, _MODEL_GAIN_FTOL, _ALL_STEPS_ROWS, kept, reuse,
            lambda: _check_stop(should_stop))
        res = _BoxArrays(z=z, f=fz, aux=aux, iterations=iters, converged=conv, failed=failed)
    else:
        res = _minimise_dense_np(derivs, curvature, z0, settings, should_stop)
    _check_stop(should_stop)
    f = res.f.reshape(b, m)
    return res, f.min(axis=1)


def optimise_scoop(
    model: FillModel,
    S: Any,
    y_d: float,
    bounds: Any,
    settings: ControlSettings | None = None,
    starts: np.ndarray | None = None,
    should_stop: StopCheck | None = None,
) -> list[ScoopResult]:
    """``u_opt`` for each soil state in ``S`` (b, n_s) within ``bounds`` (3, 2), batched.

    ``starts`` (b, m, 3) overrides the starts drawn from the training data (warm starts).
    ``should_stop``: see :func:`minimise_on_unit_box`.
    """
    settings = settings or ControlSettings()
    y_d = check_target(y_d)
    bounds = check_bounds(bounds)
    n_s = getattr(model, "n_soil", None) or np.asarray(model.train_X).shape[1] - 3
    S = _as_2d("soil_state", S, n_s)
    b = S.shape[0]
    if starts is None:
        U0 = _default_starts(model, S, y_d, bounds, settings, should_stop)
    else:
        U0 = np.clip(
            np.asarray(starts, dtype=np.float64).reshape(b, -1, 3), bounds[:, 0], bounds[:, 1]
        )
    m = U0.shape[1]
    lo = torch.as_tensor(bounds[:, 0])
    width = torch.as_tensor(bounds[:, 1] - bounds[:, 0])
    span = torch.where(width > 0, width, torch.ones_like(width))
    S_rep = torch.as_tensor(np.repeat(S, m, axis=0))

    def fn(z: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        U = lo + z * width
        return scoop_cost(model, S_rep[idx], U, y_d)[0]

    arr: _BoxArrays | None = None
    if _fused(model, settings):
        arr = _fused_scoop(model, S, y_d, bounds, settings, U0, should_stop)[0]
        res = BoxResult(z=torch.from_numpy(arr.z), f=torch.from_numpy(arr.f),
                        iterations=torch.from_numpy(arr.iterations),
                        converged=torch.from_numpy(arr.converged),
                        failed=torch.from_numpy(arr.failed))
    else:
        derivs: Derivatives | None = None
        if settings.hessian == "analytic" and callable(getattr(model, "bind_jet", None)):
            derivs = _jet_derivatives(model, S_rep, y_d, lo, width, b * m)
        z0 = (torch.as_tensor(U0.reshape(-1, 3)) - lo) / span
        res = minimise_on_unit_box(fn, z0, settings, should_stop=should_stop, derivs=derivs)
        _check_stop(should_stop)
    f = res.f.reshape(b, m)
    f = torch.where(torch.isfinite(f), f, torch.full_like(f, math.inf))
    best = f.argmin(dim=1)
    flat = torch.arange(b) * m + best
    U_best = lo + res.z[flat] * width
    if arr is not None:  # the fused loop kept each point's cost, mean and variance
        pick = flat.numpy()
        cost, mean, var = (torch.from_numpy(v) for v in (
            np.where(np.isfinite(arr.f[pick]), arr.f[pick], math.inf), arr.aux[pick, 0],
            arr.aux[pick, 1]))
    else:
        with torch.no_grad():
            cost, mean, var = scoop_cost(model, torch.as_tensor(S), U_best, y_d)
    out: list[ScoopResult] = []
    for i in range(b):
        c = float(cost[i])
        status = _status(c, res.failed is not None and bool(res.failed[flat[i]]),
                         bool(res.converged[flat[i]]))
        out.append(
            ScoopResult(
                action=U_best[i].numpy().copy(),
                mean=float(mean[i]),
                var=float(var[i]),
                cost=c,
                status=status,
                iterations=int(res.iterations[flat[i]]),
            )
        )
    return out


# ---------------------------------------------------------------------------------------------
# the transition decision


def soil_predictive(
    soil_models: Sequence[SoilModel], Xi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predictive mean and variance (r, n_s) of the soil state after drag inputs Xi (r, n_s+1)."""
    means, vars_ = [], []
    for mdl in soil_models:
        lat = mdl.latent(Xi)
        means.append(lat.a)
        vars_.append(lat.variance)
    return torch.stack(means, dim=-1), torch.stack(vars_, dim=-1)


@functools.lru_cache(maxsize=8)
def _quadrature_rule(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss–Hermite nodes ``t`` (n,) for a standard normal, their log weights, and the log
    weights of the rule embedded in the inner three nodes (exact to degree 2 on the same
    standard normal; ``-inf`` on the other nodes)."""
    x, w = np.polynomial.hermite.hermgauss(n)
    t = math.sqrt(2.0) * x
    w = w / math.sqrt(math.pi)
    order = np.argsort(np.abs(t), kind="stable")
    centre, a = int(order[0]), float(abs(t[order[1]]))
    w3 = np.zeros(n)
    w3[order[1:3]] = 1.0 / (2.0 * a * a)
    w3[centre] = 1.0 - 1.0 / (a * a)
    with np.errstate(divide="ignore"):
        return (torch.as_tensor(t), torch.as_tensor(np.log(w)), torch.as_tensor(np.log(w3)))


@functools.lru_cache(maxsize=8)
def _product_grid(n: int, n_s: int) -> torch.Tensor:
    """The indices (n^{n_s}, n_s) of the product rule's nodes (cached: read only)."""
    return torch.cartesian_prod(*([torch.arange(n)] * n_s)).reshape(-1, n_s)


@functools.lru_cache(maxsize=1)
def _degree7_rule() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A 12-node rule for the standard bivariate normal exact for every polynomial of total
    degree <= 7: nodes ``eps`` (12, 2) and log weights, and the log weights of the rule
    embedded in 8 of its nodes, exact to degree 3 (``-inf`` on the other four).

    Fully symmetric, with positive weights: four nodes (±r, 0), (0, ±r) with r² = 6 and weight
    1/36 each, and two orbits (±s, ±s) whose s² and weights are the two-node Gauss rule of
    the moments left (of s²: 8/9, 2/3, 1, 3 for the powers 0–3); the even moments up to
    degree 6 (1, x², x⁴, x²y², x⁶, x⁴y²) fix them, the odd ones vanish by the symmetry. The
    embedded rule takes the four axis nodes and the inner orbit (s² ≈ 0.573) with the
    weights that make it exact for 1 and x² (and so to degree 3). Read only (cached)."""
    m = np.array([8.0 / 9.0, 2.0 / 3.0, 1.0, 3.0])
    # the monic quadratic orthogonal to 1 and a under those moments: its roots are the s²
    c1, c0 = np.linalg.solve(np.array([[m[1], m[0]], [m[2], m[1]]]), -m[2:])
    a = np.sort(np.roots([1.0, c1, c0]).real)  # (inner, outer)
    w = np.linalg.solve(np.vstack([np.ones(2), a]), m[:2])  # each orbit's total weight
    r = math.sqrt(6.0)
    nodes = [(r, 0.0), (-r, 0.0), (0.0, r), (0.0, -r)]
    weights = [1.0 / 36.0] * 4
    for s2, wk in zip(a, w, strict=True):
        s = math.sqrt(s2)
        nodes += [(s, s), (s, -s), (-s, s), (-s, -s)]
        weights += [wk / 4.0] * 4
    v = (1.0 - a[0]) / (12.0 - 4.0 * a[0])  # embedded: 4 v + 4 u = 1, 12 v + 4 u a0 = 1
    w3 = [v] * 4 + [(1.0 - 4.0 * v) / 4.0] * 4 + [0.0] * 4
    with np.errstate(divide="ignore"):
        return (torch.tensor(nodes, dtype=torch.float64),
                torch.log(torch.tensor(weights, dtype=torch.float64)),
                torch.log(torch.tensor(w3, dtype=torch.float64)))


def _standard_rule(settings: ControlSettings, n_s: int
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The quadrature's nodes (m, n_s) for the standard normal of ``n_s`` dimensions, their log
    weights and the embedded rule's (m,): ``settings.quadrature_rule``'s. Read only (cached:
    every decision asks it twice, for its size and for its nodes)."""
    return _rule_of(settings.quadrature_rule, settings.quadrature_nodes, n_s)


@functools.lru_cache(maxsize=16)
def _rule_of(rule: str, nodes: int, n_s: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    if rule == "degree7" and n_s == 2:
        return _degree7_rule()
    t, lw, lw3 = _quadrature_rule(nodes)
    grid = _product_grid(nodes, n_s)  # (m, n_s)
    return t[grid], lw[grid].sum(-1), lw3[grid].sum(-1)


def quadrature_size(settings: ControlSettings, n_s: int) -> int:
    """The look-ahead samples per drag option of the quadrature sampler (``n_samples`` of each
    option) for ``n_s`` soil components: the size of :func:`_standard_rule`."""
    return int(_standard_rule(settings, n_s)[0].shape[0])


def _quadrature_nodes(
    soil_models: Sequence[SoilModel], lats: Sequence[Any], mean: torch.Tensor,
    var: torch.Tensor, settings: ControlSettings,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The rule's nodes (n_v, m, n_s) on each option's moment-matched Gaussian, with the log
    weights of the rule and of its embedded rule (n_v, m), each times the density ratio
    ``P(s*|ξ) / N(s*; mean, var)`` (the soil models' predictive is not exactly Gaussian)."""
    n_v, n_s = mean.shape
    eps, lw, lw3 = _standard_rule(settings, n_s)
    m = eps.shape[0]
    sd = var.sqrt()
    nodes = mean[:, None, :] + sd[:, None, :] * eps[None, :, :]
    log_n = _gaussian_log_density(eps, sd)
    log_p = _soil_log_density(soil_models, lats, nodes.reshape(-1, n_s), m).reshape(n_v, m)
    ratio = log_p - log_n
    return nodes, lw[None] + ratio, lw3[None] + ratio


def _gaussian_log_density(eps: torch.Tensor, sd: torch.Tensor) -> torch.Tensor:
    """log N(mean + sd·eps; mean, sd²) summed over the soil components: (n_v, m) for standard
    offsets ``eps`` (m, n_s) shared by every option and per-option ``sd`` (n_v, n_s)."""
    return (-0.5 * eps**2 - torch.log(sd[:, None, :]) - 0.5 * math.log(2 * math.pi)).sum(-1)


def _soil_log_density(soil_models: Sequence[SoilModel], lats: Sequence[Any],
                      points: torch.Tensor, per_option: int) -> torch.Tensor:
    """log P(s*|ξ) (n_v · per_option,) of the soil states ``points`` (n_v · per_option, n_s) by
    the soil models' quadrature, from each option's latent moments ``lats`` repeated over its
    ``per_option`` points (the points of one option share its inputs)."""
    return torch.stack(
        [
            mdl.log_density_from_latent(
                type(lat)(*(x.repeat_interleave(per_option) for x in lat)), points[:, j]
            )
            for j, (mdl, lat) in enumerate(zip(soil_models, lats, strict=True))
        ]
    ).sum(0)


def _option_jet(fill_model: Any, x_opt: np.ndarray, heads: Sequence[ScoopResult], n_s: int
                ) -> tuple[Any, np.ndarray, np.ndarray]:
    """The fill model's jet (numpy :class:`~bucketfill.models.jet.JetArrays`, curvature
    included) at each option's mean state and optimum, in the soil and action columns; with
    the options' inputs X (n_v, d) and optima U (n_v, 3)."""
    d = x_opt.shape[1]
    U = np.stack([h.action for h in heads])
    X = np.hstack([x_opt, U])
    cols = list(range(n_s)) + list(range(d, d + 3))
    if callable(getattr(fill_model, "bind_fused_jet", None)):
        jet = fill_model.bind_fused_jet(X, cols).at(None, X[:, cols], curvature=True)
    else:
        tj = fill_model.latent_jet(torch.as_tensor(X), cols)
        jet = JetArrays(*(None if v is None else v.numpy() for v in tj))
    return jet, X, U


def _predicted_starts(
    fill_model: Any, x_opt: np.ndarray, heads: Sequence[ScoopResult], samples: np.ndarray,
    k: int, y_d: float, bounds: np.ndarray, n_s: int, jet: Any = None,
) -> np.ndarray:
    """Warm starts (n_v · k, 3) for the samples: each option's optimum ``u*`` moved to first
    order with the soil state (implicit function theorem on ``∇_u C = 0``): ``Δu = −H_uu⁻¹
    H_us Δs`` on the variables not held at a bound, from the cost's Hessian at the option's
    mean state (one jet of n_v rows, :func:`_option_jet`; ``jet`` one already computed),
    clipped to the box. An option whose free block is not positive definite keeps ``u*``."""
    if jet is None:
        jet = _option_jet(fill_model, x_opt, heads, n_s)[0]
    n_v = x_opt.shape[0]
    U = np.stack([h.action for h in heads])
    _, grad, hess, _ = _cost_from_jet_np(jet, y_d)
    g_u, H_uu, H_us = grad[:, n_s:], hess[:, n_s:, n_s:], hess[:, n_s:, :n_s]
    lo, hi = bounds[:, 0], bounds[:, 1]
    span = np.maximum(hi - lo, 1e-12)
    at_lo = (U - lo) <= 1e-9 * span
    at_hi = (hi - U) <= 1e-9 * span
    held = (at_lo & (g_u > 0)) | (at_hi & (g_u < 0)) | (hi - lo <= 0)
    free = (~held).astype(np.float64)
    eye = np.eye(3)
    H_f = H_uu * free[:, :, None] * free[:, None, :] + eye * (1.0 - free)[:, :, None]
    H_f = 0.5 * (H_f + H_f.swapaxes(1, 2))
    pd = np.linalg.eigvalsh(H_f).min(axis=1) > 0
    dS = samples[:, :n_s].reshape(n_v, k, n_s) - x_opt[:, None, :n_s]
    rhs = -(H_us @ dS.swapaxes(1, 2)) * free[:, :, None]  # (n_v, 3, k)
    H_f = np.where(pd[:, None, None], H_f, eye)
    du = np.linalg.solve(H_f, rhs).swapaxes(1, 2) * free[:, None, :]  # (n_v, k, 3)
    du = np.where(pd[:, None, None], du, 0.0)
    out = (U[:, None, :] + du).reshape(-1, 3)
    return np.maximum(np.minimum(out, hi), lo)


def _status(cost: float, failed: bool, converged: bool) -> Status:
    """A scoop's status from its cost and its problem's flags."""
    if not math.isfinite(cost) or failed:
        return "failed"
    return "converged" if converged else "max_iter"


def _check_decision_inputs(proprio: Any, k: int | None, n_s: int, settings: ControlSettings
                           ) -> tuple[np.ndarray, int, bool]:
    """The arm's state (1, 0 or 2), the samples per option and whether the look-ahead is the
    quadrature, from the arguments of :func:`decide_transition` (``InputError`` naming a bad
    one)."""
    p_now = np.empty((1, 0))
    if proprio is not None:
        p_now = _as_2d("proprio", proprio, 2)
        if p_now.shape[0] != 1 or np.any(p_now < 0):
            raise InputError("proprio must be one [depth, dragged] pair of lengths >= 0 (m)",
                             field="proprio")
    if settings.sampler not in ("importance", "quadrature"):
        raise InputError(f"unknown sampler {settings.sampler!r}", field="sampler")
    # a sample count asked for is importance sampling with that many draws
    quadrature = settings.sampler == "quadrature" and k is None
    k = settings.samples if k is None else int(k)
    if not 1 <= k <= settings.max_samples:
        raise InputError(
            f"samples must be in [1, {settings.max_samples}], got {k}", field="samples"
        )
    if settings.lookahead_precision not in ("float32", "float64"):
        raise InputError(f"lookahead_precision must be 'float32' or 'float64', got "
                         f"{settings.lookahead_precision!r}", field="lookahead_precision")
    if quadrature:
        if settings.quadrature_rule not in ("degree7", "product"):
            raise InputError(f"quadrature_rule must be 'degree7' or 'product', got "
                             f"{settings.quadrature_rule!r}", field="quadrature_rule")
        if settings.quadrature_nodes not in (5, 7, 9):
            raise InputError(f"quadrature_nodes must be 5, 7 or 9, got "
                             f"{settings.quadrature_nodes}", field="quadrature_nodes")
        k = quadrature_size(settings, n_s)
    return p_now, k, quadrature


def _lookahead_latent(model: SoilModel, settings: ControlSettings) -> Callable[..., Any]:
    """What gives a soil model's latent moments in the look-ahead: ``latent_lookahead`` (float32
    solves) for ``lookahead_precision="float32"`` where the model has it, else ``latent``."""
    low = getattr(model, "latent_lookahead", None)
    if settings.lookahead_precision == "float32" and callable(low):
        return low  # type: ignore[no-any-return]
    return model.latent


def _lookahead(
    soil_models: Sequence[SoilModel], s_now: np.ndarray, lengths: np.ndarray, k: int,
    settings: ControlSettings, quadrature: bool,
) -> tuple[np.ndarray, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The soil states after each drag option: samples (n_v · k, n_s), each option's predicted
    mean (n_v, n_s), the samples' log weights (n_v, k) and, for the quadrature, the log weights
    of its embedded rule (else empty). Importance draws are common across the options."""
    n_s, n_v = s_now.shape[1], lengths.size
    if not n_v:
        return (np.empty((0, n_s)), torch.empty((0, n_s), dtype=torch.float64),
                torch.empty(0, dtype=torch.float64), torch.empty(0, dtype=torch.float64))
    Xi = torch.as_tensor(np.column_stack([np.repeat(s_now, n_v, axis=0), lengths]))
    with torch.no_grad():
        lats = [_lookahead_latent(mdl, settings)(Xi)
                for mdl in soil_models]  # one evaluation per option
        mean = torch.stack([lat.a for lat in lats], dim=-1)  # (n_v, n_s)
        var = torch.stack([lat.variance for lat in lats], -1)
        if quadrature:
            nodes, log_w, log_w3 = _quadrature_nodes(soil_models, lats, mean, var, settings)
            return nodes.reshape(-1, n_s).numpy(), mean, log_w, log_w3
        sd_q = settings.proposal_widening * var.sqrt()
        gen = torch.Generator().manual_seed(settings.seed)
        eps = torch.randn((k, n_s), generator=gen, dtype=torch.float64)
        draws = mean[:, None, :] + sd_q[:, None, :] * eps[None, :, :]  # (n_v, k, n_s)
        log_q = _gaussian_log_density(eps, sd_q)
        flat = draws.reshape(-1, n_s)
        log_p = _soil_log_density(soil_models, lats, flat, k).reshape(n_v, k)
    return flat.numpy(), mean, log_p - log_q, torch.empty(0, dtype=torch.float64)


def _sample_costs(
    fill_model: FillModel, x_opt: np.ndarray, heads: Sequence[ScoopResult],
    samples: np.ndarray, k: int, y_d: float, bounds: np.ndarray, n_s: int,
    settings: ControlSettings, should_stop: StopCheck | None,
) -> torch.Tensor:
    """The optimal scoop cost (n_v, k) of every look-ahead sample, each warm-started from its
    option's optimum ``heads`` (moved with its soil state for ``warm_start="predicted"``).

    With the fused jet (``hessian="analytic"`` and a model with ``bind_fused_jet``) the samples
    are optimised by :func:`_minimise_dense_np` directly (their costs only, no
    :class:`ScoopResult` per sample)."""
    n_v = x_opt.shape[0]
    fused = _fused(fill_model, settings)
    predicted = settings.warm_start == "predicted" and callable(getattr(fill_model, "latent_jet",
                                                                        None))
    jet = _option_jet(fill_model, x_opt, heads, n_s)[0] if fused or predicted else None
    warm = np.repeat(np.stack([h.action for h in heads]), k, axis=0)
    if predicted:
        warm = _predicted_starts(fill_model, x_opt, heads, samples, k, y_d, bounds, n_s, jet)
    sample_settings = replace(settings, max_iter=settings.sample_max_iter,
                              gtol=settings.gtol if settings.sample_gtol is None
                              else settings.sample_gtol)
    # in chunks: the problems are independent, and a chunk bounds the memory of one
    # batched evaluation (the largest request the limits allow has 64 × 256 samples)
    chunk = settings.sample_chunk
    if fused:
        # each option's noise-variance curvature term at its optimum, for its samples' steps
        act = slice(n_s, n_s + 3)
        assert jet is not None and jet.qs2 is not None
        kept = np.repeat(jet.qs2[:, act, act], k, axis=0)
        costs = np.concatenate([
            _fused_scoop(fill_model, samples[i:i + chunk], y_d, bounds, sample_settings,
                         warm[i:i + chunk, None, :], should_stop, kept[i:i + chunk])[1]
            for i in range(0, samples.shape[0], chunk)])
        return torch.from_numpy(costs).reshape(n_v, k)
    results = [r for i in range(0, samples.shape[0], chunk)
               for r in optimise_scoop(fill_model, samples[i:i + chunk], y_d, bounds,
                                       settings=sample_settings, starts=warm[i:i + chunk, None],
                                       should_stop=should_stop)]
    return torch.tensor([r.cost for r in results], dtype=torch.float64).reshape(n_v, k)


def _option_estimates(lengths: np.ndarray, costs: torch.Tensor, log_w: torch.Tensor,
                      log_w3: torch.Tensor, k: int, quadrature: bool) -> list[DragOption]:
    """``C_d`` of each option from its samples' costs and log weights: the self-normalised
    estimate with its standard error (importance sampling), or the rule's value with the
    difference to its embedded rule as the error (quadrature); the effective sample size."""
    n_v = lengths.size
    if not n_v:
        return []
    c_all = costs.numpy().reshape(n_v, k)

    def weights(lw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # each option's self-normalised weights over its finite samples (rows without any:
        # zero weights), with the costs there (0 elsewhere) and whether the row has any
        finite = np.isfinite(lw) & np.isfinite(c_all)
        lw = np.where(finite, lw, -np.inf)
        top = lw.max(axis=1, keepdims=True)
        w = np.exp(lw - np.where(np.isfinite(top), top, 0.0))
        total = w.sum(axis=1, keepdims=True)
        some = total[:, 0] > 0
        w = w / np.where(some[:, None], total, 1.0)
        return w, np.where(finite, c_all, 0.0), some

    w, c, some = weights(log_w.numpy().reshape(n_v, k))
    est = np.where(some, (w * c).sum(axis=1), np.inf)
    ess = np.where(some, 1.0 / np.maximum((w * w).sum(axis=1), 1e-300), 0.0)
    if quadrature:
        w3, c3, some3 = weights(log_w3.numpy().reshape(n_v, k))
        low = np.where(some3, (w3 * c3).sum(axis=1), np.inf)
        ok = np.isfinite(est) & np.isfinite(low)
        err = np.where(ok, np.abs(est - np.where(ok, low, 0.0)), np.inf)
    else:
        dev = c - np.where(some, est, 0.0)[:, None]
        err = np.where(some, np.sqrt((w * w * dev * dev).sum(axis=1)), np.inf)
    return [DragOption(float(lengths[i]), float(est[i]), float(err[i]), k, float(ess[i]))
            for i in range(n_v)]


def decide_transition(
    fill_model: FillModel,
    soil_models: Sequence[SoilModel],
    s: Any,
    y_d: float,
    remaining_stroke: float,
    drag_step: float,
    bounds: Any,
    k: int | None = None,
    settings: ControlSettings | None = None,
    proprio: Any = None,
    should_stop: StopCheck | None = None,
) -> TransitionDecision:
    """Scoop now, or drag one step ``d`` (METHOD [3.28–3.30]).

    ``proprio``: for a fill model over ``x = [s, depth, dragged, u]`` (the arm's penetration
    depth and the length dragged so far, metres; ``fill_inputs="proprio"``), the current
    ``[depth, dragged]``; ``None`` for the seed's ``x = [s, u]``. The look-ahead advances it
    exactly: after dragging v the fill model sees ``[s*, depth, dragged + v]`` with ``s*`` drawn
    from the soil models (which take ``ξ = [s′, v]`` either way).

    For every allowed drag length v, ``k`` soil states (``k`` given, or ``settings.sampler``
    "importance"; default ``settings.samples``) are drawn from a proposal ``q`` (a
    Gaussian moment-matched to the soil models' predictive distribution, its standard deviation
    widened by ``settings.proposal_widening``), weighted by ``P(s*|ξ)/q(s*)`` with ``P`` from the
    soil models' Gauss–Hermite densities, and scored by their optimal scoop cost. The current
    state and each option's predicted mean state are optimised multi-started; then all samples
    of all v are optimised in one batched call, each warm-started from its option's optimum.
    The draws are common across v. With ``settings.sampler == "quadrature"`` (the default)
    and no ``k`` the draws are the nodes of a Gauss–Hermite product rule instead (see
    :class:`ControlSettings`), optimised the same way, and ``stderr`` is the rule's error
    estimate. ``should_stop`` is asked before each stage and every optimiser iteration (see
    :func:`minimise_on_unit_box`).
    """
    settings = settings or ControlSettings()
    y_d = check_target(y_d)
    bounds = check_bounds(bounds)
    n_s = len(soil_models)
    if n_s == 0:
        raise InputError("at least one soil model is needed", field="soil_models")
    s_now = _as_2d("soil_state", s, n_s)
    if s_now.shape[0] != 1:
        raise InputError("decide_transition takes one soil state", field="soil_state")
    p_now, k, quadrature = _check_decision_inputs(proprio, k, n_s, settings)
    lengths = drag_options(remaining_stroke, drag_step)
    n_v = lengths.size
    _check_stop(should_stop)
    samples, mean, log_w, log_w3 = _lookahead(soil_models, s_now, lengths, k, settings,
                                              quadrature)
    # the arm's own state after each option: same depth, dragged + v (exact)
    p_opt = np.repeat(p_now, n_v, axis=0)
    if p_now.shape[1]:
        p_opt[:, 1] += lengths
    x_now = np.hstack([s_now, p_now])
    x_opt = np.hstack([mean.numpy(), p_opt])
    samples = np.hstack([samples, np.repeat(p_opt, k, axis=0)]) if n_v else samples
    # u_opt of the current state and of each option's predicted mean state, multi-started;
    # then every sample warm-started from its option's optimum (one start each)
    heads = optimise_scoop(fill_model, np.vstack([x_now, x_opt]) if n_v else x_now,
                           y_d, bounds, settings=settings, should_stop=should_stop)
    now = heads[0]
    options: list[DragOption] = []
    if n_v:
        _check_stop(should_stop)
        costs = _sample_costs(fill_model, x_opt, heads[1:], samples, k, y_d, bounds, n_s,
                              settings, should_stop)
        options = _option_estimates(lengths, costs, log_w, log_w3, k, quadrature)
    best_drag = min((o.cost for o in options), default=math.inf)
    decision: Literal["scoop", "drag"] = "drag" if best_drag < now.cost else "scoop"
    return TransitionDecision(
        decision=decision,
        scoop=now,
        scoop_cost=now.cost,
        drag_step=float(drag_step),
        drag_options=options,
    )
