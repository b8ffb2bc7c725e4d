"""The heteroscedastic GP (VHGPR, METHOD.md §2) and its homoscedastic baseline.

Both models take raw units: X (n, d) float64 array of inputs in whatever units the caller uses
(metres, radians, PCA scores, ...), y (n,) outputs (e.g. a fill factor as a fraction). Inputs are
standardised per dimension and outputs standardised inside the model; everything returned is in
raw units again.

Latent moments at a test input x* (METHOD.md [3.7–3.10]), returned by :meth:`latent` as
:class:`LatentMoments` in raw output units:

- ``a``, ``c2``: the mean and variance of f(x*), in y units and y units²;
- ``mu``, ``s2``: g(x*) ~ N(mu, s2) where exp(g) is the noise variance in y units²
  (the homoscedastic GP has mu = log noise variance, s2 = 0).

Predictive mean and variance of y* are a and c2 + exp(mu + s2/2) [3.13–3.14]; the predictive
density is a Gauss–Hermite quadrature over g* (``NumericalSettings.quadrature_nodes`` nodes).
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, TypeVar

import gpytorch
import numpy as np
import scipy.optimize
import torch
from gpytorch.constraints import Positive
from threadpoolctl import threadpool_limits

from bucketfill.core.errors import BundleError, InputError, ModelFitError

from .bundle import read_bundle, write_bundle
from .jet import BoundFusedJet, BoundSEJets, FusedJetPlan, JetKernel, LatentJet, SEJet
from .likelihood import (
    LOG_2PI,
    FixedPointState,
    SignalGP,
    VHGPRLikelihood,
    VHGPRMarginalLogLikelihood,
    _GaussianLogLik,
    dense_kernel,
    profile_gradients,
    rescaled_start,
    robust_cholesky,
    solve_lambda,
)
from .settings import NumericalSettings

__all__ = ["VHGPR", "HomoscedasticGP", "LatentJet", "LatentMoments", "data_sha256"]

T = TypeVar("T", bound="_GPModel")


class LatentMoments(NamedTuple):
    """Latent moments at m test inputs, torch float64 (m,), raw output units.

    a, c2: mean and variance of f (y units, y units²); mu, s2: mean and variance of g, where
    exp(g) is the noise variance in y units².
    """

    a: torch.Tensor
    c2: torch.Tensor
    mu: torch.Tensor
    s2: torch.Tensor

    @property
    def noise_variance(self) -> torch.Tensor:
        """E[exp(g)] = exp(mu + s2/2), the expected noise variance (y units²)."""
        return torch.exp(self.mu + 0.5 * self.s2)

    @property
    def variance(self) -> torch.Tensor:
        """The predictive variance V[y*] = c2 + exp(mu + s2/2) [3.14] (y units²)."""
        return self.c2 + self.noise_variance


def data_sha256(x: np.ndarray, y: np.ndarray) -> str:
    """sha256 of the float64 C-order bytes of X followed by those of y (the training-data hash)."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(x, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(y, dtype=np.float64).tobytes())
    return digest.hexdigest()


# --------------------------------------------------------------------------- input validation


def _as_array(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric: {exc}", field=name) from exc
    return arr


def _check_matrix(value: Any, name: str, d: int | None) -> np.ndarray:
    arr = _as_array(value, name)
    if arr.ndim != 2:
        raise InputError(f"{name} must be a 2-D array (n, d), got shape {arr.shape}", field=name)
    if d is not None and arr.shape[1] != d:
        raise InputError(
            f"{name} must have {d} columns (one per input), got {arr.shape[1]}", field=name
        )
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise InputError(f"{name} is empty (shape {arr.shape})", field=name)
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).any(axis=1).nonzero()[0][0])
        raise InputError(f"{name} has NaN or infinite values (first in row {bad})", field=name)
    return arr


def _check_vector(value: Any, name: str, n: int) -> np.ndarray:
    arr = _as_array(value, name)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise InputError(f"{name} must be a 1-D array (n,), got shape {arr.shape}", field=name)
    if arr.shape[0] != n:
        raise InputError(f"{name} has {arr.shape[0]} values but X has {n} rows", field=name)
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).nonzero()[0][0])
        raise InputError(f"{name} has NaN or infinite values (first at index {bad})", field=name)
    return arr


def _check_tensor(value: Any, name: str, d: int | None, ndim: int) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise InputError(f"{name} must be a torch.Tensor, got {type(value).__name__}", field=name)
    if value.ndim != ndim:
        raise InputError(f"{name} must be {ndim}-D, got shape {tuple(value.shape)}", field=name)
    if ndim == 2 and d is not None and value.shape[1] != d:
        raise InputError(f"{name} must have {d} columns, got {value.shape[1]}", field=name)
    if not value.is_floating_point():
        raise InputError(f"{name} must be a floating-point tensor", field=name)
    if not bool(torch.isfinite(value.detach()).all()):
        raise InputError(f"{name} has NaN or infinite values", field=name)
    return value.to(torch.float64)


# --------------------------------------------------------------------------- optimiser


class _Box(NamedTuple):
    param: torch.nn.Parameter
    low: torch.Tensor
    high: torch.Tensor


def _box(param: torch.nn.Parameter, low: float, high: float) -> _Box:
    return _Box(
        param,
        torch.full_like(param.detach(), float(low)),
        torch.full_like(param.detach(), float(high)),
    )


def _raw_box(param: torch.nn.Parameter, constraint: Positive, bounds: tuple[float, float]) -> _Box:
    """Bounds on a raw (softplus) gpytorch parameter from bounds on its constrained value."""
    lo, hi = (float(constraint.inverse_transform(torch.tensor(b, dtype=torch.float64)))
              for b in bounds)
    return _box(param, lo, hi)


def _minimise(
    boxes: Sequence[_Box], loss_fn: Callable[[], torch.Tensor], maxiter: int,
    settings: NumericalSettings, n_points: int = 1, first_step: float = 1.0,
    plateau_test: tuple[int, float] | None = None,
) -> dict[str, Any]:
    """Minimise ``loss_fn`` over the given parameters with scipy L-BFGS-B (torch gradients).

    Keeps the best finite point seen; a non-finite loss is reported to the line search as a large
    value so that it backtracks. Stops when scipy's own tests pass (``ftol``, ``gtol``) or when
    the loss has plateaued: over the last ``settings.plateau_iterations`` iterations it fell by
    less than ``settings.plateau_tol`` per training point (``n_points``; ``plateau_test`` =
    (iterations, tolerance per point) replaces the two settings). L-BFGS-B's first
    trial step has length ``first_step`` in the parameters' units (the optimiser runs on the
    parameters divided by it; later steps are scaled by the curvature L-BFGS-B measures, and
    ``gtol`` stays a tolerance on the gradient in the parameters' units). Returns a dict with
    the final loss, iterations, evaluations, scipy's message and ``status``: ``"converged"``
    (scipy's tests), ``"plateau"`` (the plateau test) or ``"max_iter"`` (stopped by the cap).
    Raises ``ModelFitError`` when no finite loss was ever reached.
    """
    params = [b.param for b in boxes]
    shapes = [p.shape for p in params]
    sizes = [p.numel() for p in params]
    x0 = torch.cat([p.detach().reshape(-1) for p in params]).numpy().copy()
    low = torch.cat([b.low.reshape(-1) for b in boxes]).numpy()
    high = torch.cat([b.high.reshape(-1) for b in boxes]).numpy()
    x0 = np.clip(x0, low, high)
    best: dict[str, Any] = {"loss": math.inf, "x": None, "error": None}
    unit = float(first_step)

    def assign(x: np.ndarray) -> None:
        offset = 0
        with torch.no_grad():
            for p, shape, size in zip(params, shapes, sizes, strict=True):
                p.copy_(torch.from_numpy(x[offset:offset + size].copy()).reshape(shape))
                offset += size

    def scaled(z: np.ndarray) -> tuple[float, np.ndarray]:
        value, g = fun(z * unit)
        return value, g * unit

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        assign(x)
        for p in params:
            p.grad = None
        try:
            loss = loss_fn()
        except ModelFitError as exc:
            best["error"] = str(exc)
            return 1e300, np.zeros_like(x)
        value = float(loss.detach())
        if not math.isfinite(value):
            best["error"] = "the bound evaluated to a non-finite value"
            return 1e300, np.zeros_like(x)
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        g = torch.cat([
            (gr if gr is not None else torch.zeros_like(p)).reshape(-1)
            for gr, p in zip(grads, params, strict=True)
        ]).numpy()
        if not np.isfinite(g).all():
            best["error"] = "the gradient of the bound is not finite"
            return 1e300, np.zeros_like(x)
        if value < best["loss"]:
            best["loss"], best["x"] = value, x.copy()
        return value, g

    window, per_point = plateau_test or (settings.plateau_iterations, settings.plateau_tol)
    tol = per_point * max(1, n_points)
    trace: list[float] = []
    plateau = {"hit": False}

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        trace.append(float(intermediate_result.fun))
        if len(trace) > window and trace[-window - 1] - trace[-1] < tol:
            plateau["hit"] = True
            raise StopIteration

    result = scipy.optimize.minimize(
        scaled, x0 / unit, jac=True, method="L-BFGS-B",
        bounds=list(zip(low / unit, high / unit, strict=True)),
        options={"maxiter": maxiter, "ftol": settings.ftol, "gtol": settings.gtol * unit,
                 "maxcor": 20},
        callback=callback,
    )
    if best["x"] is None:
        reason = best["error"] or "no finite value of the objective"
        raise ModelFitError(f"fit failed at the initial point: {reason}")
    assign(best["x"])
    if plateau["hit"]:
        status = "plateau"
    elif int(result.nit) >= maxiter:
        status = "max_iter"
    else:
        status = "converged" if result.success else "stopped"
    return {"loss": best["loss"], "iterations": int(result.nit), "evaluations": int(result.nfev),
            "message": str(result.message), "status": status, "last_error": best["error"]}


# --------------------------------------------------------------------------- base model


class _GPModel:
    """Shared raw-unit interface: validation, normalisation, prediction, bundles."""

    kind: ClassVar[str] = ""

    def __init__(
        self,
        seed: int = 0,
        settings: NumericalSettings | None = None,
        restarts: int = 0,
        input_names: Sequence[str] | None = None,
    ) -> None:
        if not isinstance(seed, int | np.integer) or isinstance(seed, bool):
            raise InputError(f"seed must be an integer, got {seed!r}", field="seed")
        if not isinstance(restarts, int | np.integer) or isinstance(restarts, bool) or restarts < 0:
            raise InputError(f"restarts must be a non-negative integer, got {restarts!r}",
                             field="restarts")
        if settings is not None and not isinstance(settings, NumericalSettings):
            raise InputError("settings must be a NumericalSettings", field="settings")
        self.seed = int(seed)
        self.restarts = int(restarts)
        self.settings = settings or NumericalSettings()
        self._names_given = None if input_names is None else [str(n) for n in input_names]
        if self._names_given is not None and len(set(self._names_given)) != len(self._names_given):
            raise InputError("input_names must be unique", field="input_names")
        self.input_names: list[str] = list(self._names_given or [])
        self.n_inputs: int = len(self.input_names)
        self.train_X: np.ndarray | None = None
        self.train_y: np.ndarray | None = None
        self.bound_: float = math.nan
        self.fit_info_: dict[str, Any] = {}
        self.manifest_: dict[str, Any] = {}
        self._fitted = False
        h, w = np.polynomial.hermite.hermgauss(self.settings.quadrature_nodes)
        self._gh_nodes = torch.from_numpy(h)
        self._gh_logw = torch.from_numpy(np.log(w) - 0.5 * math.log(math.pi))

    # ---- fitting

    def fit(self: T, X: Any, y: Any) -> T:
        """Fit to raw-unit data X (n, d), y (n,); n >= 2. Returns self.

        Raises ``InputError`` on bad data, ``ModelFitError`` when the fit fails numerically.
        """
        d = len(self._names_given) if self._names_given is not None else None
        x_arr = _check_matrix(X, "X", d)
        y_arr = _check_vector(y, "y", x_arr.shape[0])
        if x_arr.shape[0] < 2:
            raise InputError(f"at least 2 training points are needed, got {x_arr.shape[0]}",
                             field="X")
        n, d = x_arr.shape
        self.input_names = self._names_given or [f"x{i}" for i in range(d)]
        self.n_inputs = d
        self.train_X, self.train_y = x_arr.copy(), y_arr.copy()
        x_mean, x_std = x_arr.mean(axis=0), x_arr.std(axis=0)
        x_std = np.where(x_std > 0, x_std, 1.0)
        y_mean, y_std = float(y_arr.mean()), float(y_arr.std())
        y_std = y_std if y_std > 0 else 1.0
        self._set_normalisation(x_mean, x_std, y_mean, y_std)
        started = time.perf_counter()
        xn, yn = self._normalised_train()
        self._build_modules(d, n)
        threads = torch.get_num_threads()
        if n < self.settings.single_thread_below:
            torch.set_num_threads(1)
        try:
            # scipy's L-BFGS-B calls the OpenBLAS bundled with scipy/numpy on vectors of a few
            # hundred entries; that pool's threads spin after every call and, on a loaded
            # 2-core machine, made a fit several times slower (torch's threads are separate)
            with threadpool_limits(limits=1, user_api="blas"):
                info = self._fit_normalised(xn, yn)
        finally:
            torch.set_num_threads(threads)
        info["seconds"] = time.perf_counter() - started
        self._freeze()
        self._build_cache()
        if not math.isfinite(self.bound_):
            raise ModelFitError("the fitted bound is not finite")
        self._fitted = True
        self.fit_info_ = info
        info["report"] = self._convergence_report(info)
        return self

    def _set_normalisation(
        self, x_mean: np.ndarray, x_std: np.ndarray, y_mean: float, y_std: float
    ) -> None:
        self._x_mean = np.asarray(x_mean, dtype=np.float64)
        self._x_std = np.asarray(x_std, dtype=np.float64)
        self._y_mean, self._y_std = float(y_mean), float(y_std)
        self._x_mean_t = torch.from_numpy(self._x_mean.copy())
        self._x_std_t = torch.from_numpy(self._x_std.copy())
        self._log_y_var = 2.0 * math.log(self._y_std)

    def _normalised_train(self) -> tuple[torch.Tensor, torch.Tensor]:
        assert self.train_X is not None and self.train_y is not None
        xn = torch.from_numpy((self.train_X - self._x_mean) / self._x_std)
        yn = torch.from_numpy((self.train_y - self._y_mean) / self._y_std)
        return xn, yn

    def _modules(self) -> dict[str, torch.nn.Module]:
        raise NotImplementedError

    def _build_modules(self, d: int, n: int) -> None:
        raise NotImplementedError

    def _fit_normalised(self, xn: torch.Tensor, yn: torch.Tensor) -> dict[str, Any]:
        raise NotImplementedError

    def _build_cache(self) -> None:
        raise NotImplementedError

    def _latent_normalised(self, xn: torch.Tensor, float32: bool = False) -> LatentMoments:
        raise NotImplementedError

    def _solve_lower(self, name: str, rhs: torch.Tensor, float32: bool) -> torch.Tensor:
        """``L⁻¹ rhs`` for the lower Cholesky factor held in ``self.<name>``; ``float32``: by
        its float32 copy (made once per factor object, so a refit's new factor gets its own),
        the result back in float64."""
        chol = getattr(self, name)
        if not float32:
            return torch.linalg.solve_triangular(chol, rhs, upper=False)
        held = getattr(self, "_float32_factors", {})
        copy = held.get(name)
        if copy is None or copy[0] is not chol:
            copy = (chol, chol.detach().to(torch.float32))
            self._float32_factors = {**held, name: copy}
        return torch.linalg.solve_triangular(copy[1], rhs.detach().to(torch.float32),
                                             upper=False).to(torch.float64)

    def hyperparameters(self) -> dict[str, Any]:
        """Human-readable hyperparameters (normalised units), JSON-ready."""
        raise NotImplementedError

    def _bounded_values(self) -> list[tuple[str, float, tuple[float, float]]]:
        """(name, value, (low, high)) of every bounded hyperparameter, normalised units."""
        raise NotImplementedError

    def _stage_statuses(self, info: dict[str, Any]) -> dict[str, dict[str, Any]]:
        raise NotImplementedError

    _final_stages: ClassVar[tuple[str, ...]] = ()
    """The optimiser stages whose convergence makes the fit's: the last one (an earlier stage
    only warm-starts it; VHGPR's Λ-only stage often ends on its cap, which is harmless)."""

    def _convergence_report(self, info: dict[str, Any]) -> dict[str, Any]:
        """How the fit ended (see :attr:`fit_report`)."""
        at_bounds = []
        for name, value, (lo, hi) in self._bounded_values():
            span = hi - lo
            if value <= lo + 1e-3 * (abs(lo) if lo > 0 else span) or \
                    value >= hi - 1e-3 * (abs(hi) if lo > 0 else span):
                at_bounds.append({"name": name, "value": value,
                                  "bound": "low" if value <= lo + (hi - lo) / 2 else "high"})
        stages = self._stage_statuses(info)
        converged = all(stages[name]["status"] in ("converged", "plateau")
                        for name in self._final_stages)
        return {"converged": converged, "stages": stages, "at_bounds": at_bounds,
                "iterations": int(sum(st["iterations"] for st in stages.values()))}

    @property
    def fit_report(self) -> dict[str, Any]:
        """How the last fit ended, JSON-ready: ``converged`` (the final optimiser stage of the
        kept run stopped on a convergence test, not on its iteration cap), ``stages`` ({stage:
        {status, iterations}}), ``iterations`` (their sum), ``at_bounds`` (hyperparameters
        within 0.1 % of a bound: [{name, value, bound}]; a lengthscale at its upper bound is an
        input the model has switched off, benign), and for VHGPR ``lambda_residual_max`` /
        ``lambda_residual_rms`` (|λ_i − λ_i*| of the fixed point, METHOD §2; large along the
        directions K_g cannot see, where λ is not identified), ``lambda_mean_shift`` (‖K_g
        (λ − λ*)‖ / ‖K_g β‖: how far the fixed point would move the noise posterior mean μ),
        ``noise_collapsed`` (k_g's outputscale on its lower bound: the noise no longer varies)
        and ``noise_sd_ratio`` (90th over 10th percentile of the predicted noise sd at the
        training inputs; 1 means homoscedastic)."""
        return dict(self.fit_info_.get("report") or {})

    def fit_warnings(self) -> list[str]:
        """Plain-language warnings about the last fit (empty when it converged cleanly)."""
        rep = self.fit_report
        out = []
        if rep and not rep.get("converged", True):
            stages = ", ".join(f"{k} {v['status']} after {v['iterations']} iterations"
                               for k, v in rep.get("stages", {}).items())
            out.append(f"the fit did not converge ({stages}); raise the iteration caps in "
                       "NumericalSettings or check the data")
        if rep.get("noise_collapsed"):
            out.append("the noise GP collapsed (its outputscale is on its lower bound): the "
                       "model is effectively homoscedastic")
        if rep.get("lambda_unconverged_solves"):
            out.append(f"{rep['lambda_unconverged_solves']} solves of λ stopped before their "
                       "tolerance, so the hyperparameters were fitted to an inexact bound; "
                       "raise lambda_newton_maxiter in NumericalSettings")
        return out

    def _freeze(self) -> None:
        for module in self._modules().values():
            for p in module.parameters():
                p.requires_grad_(False)

    # ---- prediction

    def _require_fitted(self) -> None:
        if not self._fitted:
            raise InputError(f"this {type(self).__name__} is not fitted; call fit() first")

    def latent(self, X: torch.Tensor) -> LatentMoments:
        """Latent moments at raw-unit test inputs X (m, d) torch float64 (may require grad).

        Returns :class:`LatentMoments` (a, c2, mu, s2), each torch (m,), raw output units,
        differentiable in X.
        """
        return self._latent(X, float32=False)

    def latent_lookahead(self, X: torch.Tensor) -> LatentMoments:
        """:meth:`latent` with the variances' triangular solves in float32 (on float32 copies
        of the factors, cached per fit): the drag look-ahead's soil predictions, where the
        solves with the n × n factors are most of their time and half of it in float32. The
        means are :meth:`latent`'s exactly; ``c2`` and ``s2`` differ by float32 round-off of
        ``|L⁻¹k|²`` (of the order of 1e-7 of the prior variance, relatively more where the
        posterior variance is small). Not differentiable in the solves' precision; a model
        without float64 factors (the sparse one) gives :meth:`latent`."""
        return self._latent(X, float32=True)

    def _latent(self, X: torch.Tensor, float32: bool) -> LatentMoments:
        self._require_fitted()
        x = _check_tensor(X, "X", self.n_inputs, 2)
        xn = (x - self._x_mean_t) / self._x_std_t
        lat = self._latent_normalised(xn, float32)
        return LatentMoments(
            a=lat.a * self._y_std + self._y_mean,
            c2=lat.c2 * self._y_std**2,
            mu=lat.mu + self._log_y_var,
            s2=lat.s2,
        )

    def latent_jet(self, X: torch.Tensor, cols: Sequence[int],
                   curvature: bool = True) -> LatentJet:
        """Latent moments at raw X (m, d) with their gradients and Hessians in the input
        columns ``cols`` (p of them), in closed form (:mod:`bucketfill.models.jet`).

        The values equal :meth:`latent`'s to round-off; the derivatives are those of
        :meth:`latent` (the clamp of a round-off-negative variance included). Raw units; the
        derivatives are with respect to the raw inputs. Not differentiable itself.
        ``curvature=False`` leaves the variances' ``−2 Jᵀ A J`` Hessian terms out (``qc2`` and
        ``qs2`` None; see :class:`~bucketfill.models.jet.LatentJet`): the cost drops from
        p + 1 products with the cached n × n inverses per row to one.
        """
        bound = self.bind_jet(X, cols)
        return bound.at(None, X[:, bound.cols].to(torch.float64), curvature)  # checked there

    def bind_jet(self, X: torch.Tensor, cols: Sequence[int]) -> BoundLatentJet:
        """A :class:`BoundLatentJet` for inputs that keep X's (m, d) raw values outside
        ``cols`` (the values in ``cols`` are not used): the kernel factors of the fixed columns
        are computed here, once, and :meth:`BoundLatentJet.at` gives :meth:`latent_jet` at new
        values of ``cols``."""
        self._require_fitted()
        x = _check_tensor(X, "X", self.n_inputs, 2)
        idx = self._jet_cols(cols)
        ci = torch.as_tensor(idx)
        with torch.no_grad():
            kernels, mu0 = self._jet_kernels()
            xn = (x.detach() - self._x_mean_t) / self._x_std_t
            return BoundLatentJet(self, BoundSEJets(kernels, xn, ci), mu0)

    def _jet_cols(self, cols: Sequence[int]) -> list[int]:
        """The differentiated columns of a jet, checked: distinct input columns."""
        idx = [int(c) for c in cols]
        if not idx or len(set(idx)) != len(idx) or min(idx) < 0 or max(idx) >= self.n_inputs:
            raise InputError(f"cols must be distinct input columns in [0, {self.n_inputs}), "
                             f"got {list(cols)!r}", field="cols")
        return idx

    def _jet_kernels(self) -> tuple[list[JetKernel], float | torch.Tensor]:
        """f's kernel term, then g's (absent when g is a constant), and the constant added to
        g's mean; normalised units; the inverses cached per fitted model."""
        raise NotImplementedError

    def bind_fused_jet(self, X: np.ndarray, cols: Sequence[int]) -> BoundFusedJet:
        """:meth:`bind_jet` on numpy arrays by the fused evaluation
        (:class:`~bucketfill.models.jet.FusedJetPlan`; the same jet to round-off, a fraction of
        the operations per evaluation): raw X (m, d) whose values outside ``cols`` stay fixed;
        :meth:`BoundFusedJet.at` gives the jet at new values of ``cols``. The plan (numpy
        copies of the kernel terms and the moment basis of ``cols``) is built once per fitted
        model and set of columns."""
        self._require_fitted()
        x = np.asarray(X, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_inputs or not np.all(np.isfinite(x)):
            raise InputError(f"X must be a finite (m, {self.n_inputs}) array, got shape "
                             f"{x.shape}", field="X")
        idx = tuple(self._jet_cols(cols))
        with torch.no_grad():
            kernels, mu0 = self._jet_kernels()
        # the kernel tensors identify the fit: a refit or reload makes new ones
        key = tuple(t for k in kernels for t in (k.X, k.A, k.weights))
        cache: dict[tuple[int, ...], FusedJetPlan] = {}
        held = getattr(self, "_fused_plans", None)
        if held is not None and len(held[0]) == len(key) and \
                all(a is b for a, b in zip(held[0], key, strict=True)):
            cache = held[1]
        else:
            self._fused_plans = (key, cache)
        plan = cache.get(idx)
        if plan is None:
            plan = cache[idx] = FusedJetPlan(kernels, float(mu0), idx, self._x_mean,
                                             self._x_std, self._y_mean, self._y_std)
        return plan.bind(x)

    def log_density(self, X: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """log p(y* | x*, D) (m,) by Gauss–Hermite quadrature over g*; raw units, differentiable.

        p(y*) ≈ π^{-½} Σ_j w_j N(y* | a*, c*² + exp(μ* + √2 σ* t_j)), summed with log-sum-exp.
        """
        self._require_fitted()
        yt = _check_tensor(y, "y", None, 1)
        if yt.shape[0] != X.shape[0]:
            raise InputError(f"y has {yt.shape[0]} values but X has {X.shape[0]} rows", field="y")
        lat = self.latent(X)
        return self._gh_log_density(lat, yt)

    def log_density_from_latent(self, lat: LatentMoments, y: torch.Tensor) -> torch.Tensor:
        """log p(y* | x*, D) (m,) from latent moments already computed by :meth:`latent`.

        For many outputs at the same inputs (importance sampling), repeat the moments instead of
        evaluating the kernels again.
        """
        if y.shape != lat.a.shape:
            raise InputError(f"y has shape {tuple(y.shape)}, the moments {tuple(lat.a.shape)}",
                             field="y")
        return self._gh_log_density(lat, y)

    def _gh_log_density(self, lat: LatentMoments, y: torch.Tensor) -> torch.Tensor:
        floor = self.settings.min_variance
        s = torch.sqrt(lat.s2.clamp_min(floor)) if bool((lat.s2 > 0).any()) else lat.s2
        g = lat.mu[:, None] + math.sqrt(2.0) * s[:, None] * self._gh_nodes[None, :]
        var = (lat.c2[:, None] + torch.exp(g)).clamp_min(floor)
        resid2 = (y - lat.a)[:, None] ** 2
        log_n = -0.5 * (LOG_2PI + torch.log(var) + resid2 / var)
        return torch.logsumexp(log_n + self._gh_logw[None, :], dim=1)

    def predict(self, X: Any) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean and variance of y* at raw X (m, d): numpy (m,), (m,) [3.13–3.14]."""
        self._require_fitted()
        x = torch.from_numpy(_check_matrix(X, "X", self.n_inputs))
        with torch.no_grad():
            lat = self.latent(x)
            var = lat.variance
        return lat.a.numpy().copy(), var.numpy().copy()

    def log_predictive_density(self, X: Any, y: Any) -> np.ndarray:
        """Per-point log p(y* | x*, D) at raw X (m, d), y (m,): numpy (m,)."""
        self._require_fitted()
        x_arr = _check_matrix(X, "X", self.n_inputs)
        y_arr = _check_vector(y, "y", x_arr.shape[0])
        with torch.no_grad():
            out = self.log_density(torch.from_numpy(x_arr), torch.from_numpy(y_arr))
        return out.numpy().copy()

    # ---- bundles

    def save(self, path: str | Path, metrics: dict[str, Any] | None = None) -> Path:
        """Write the fitted model as a bundle directory (safetensors + manifest.json)."""
        self._require_fitted()
        assert self.train_X is not None and self.train_y is not None
        arrays: dict[str, np.ndarray] = {
            "train_X": self.train_X, "train_y": self.train_y,
            "x_mean": self._x_mean, "x_std": self._x_std,
            "y_norm": np.array([self._y_mean, self._y_std]),
        }
        for prefix, module in self._modules().items():
            for key, value in module.state_dict().items():
                arrays[f"param.{prefix}.{key}"] = value.detach().numpy().copy()
        manifest = {
            "input_names": self.input_names,
            "n_inputs": self.n_inputs,
            "n_train": int(self.train_X.shape[0]),
            "normalisation": {
                "x_mean": self._x_mean.tolist(), "x_std": self._x_std.tolist(),
                "y_mean": self._y_mean, "y_std": self._y_std,
            },
            "hyperparameters": self.hyperparameters(),
            "bound": self.bound_,
            "training_data_sha256": data_sha256(self.train_X, self.train_y),
            "metrics": dict(metrics or {}),
            "settings": self.settings.to_dict(),
            "seed": self.seed,
            "restarts": self.restarts,
            "fit_info": _jsonable(self.fit_info_),
            **self._manifest_extra(),
        }
        return write_bundle(path, self.kind, arrays, manifest)

    def _manifest_extra(self) -> dict[str, Any]:
        """Further manifest fields of a subclass (read back by :meth:`_from_manifest`)."""
        return {}

    @classmethod
    def _from_manifest(cls: type[T], manifest: dict[str, Any], settings: NumericalSettings) -> T:
        """The unfitted model a bundle's manifest describes (``load`` fills it in)."""
        return cls(seed=int(manifest["seed"]), settings=settings,
                   restarts=int(manifest["restarts"]),
                   input_names=list(manifest["input_names"]))

    @classmethod
    def load(cls: type[T], path: str | Path) -> T:
        """Load a bundle written by :meth:`save`; raises ``BundleError`` naming the problem."""
        arrays, manifest = read_bundle(path, cls.kind)
        try:
            settings = NumericalSettings.from_dict(manifest["settings"])
            model = cls._from_manifest(manifest, settings)
            norm = manifest["normalisation"]
            n_inputs, n_train = int(manifest["n_inputs"]), int(manifest["n_train"])
        except (KeyError, TypeError, ValueError, InputError) as exc:
            raise BundleError(f"bundle manifest is missing or has bad fields: {exc}") from exc
        for name in ("train_X", "train_y", "x_mean", "x_std", "y_norm"):
            if name not in arrays:
                raise BundleError(f"bundle has no array {name!r}")
        x, y = arrays["train_X"], arrays["train_y"]
        if x.shape != (n_train, n_inputs) or y.shape != (n_train,):
            raise BundleError(
                f"training arrays have shapes {x.shape}, {y.shape} but the manifest says "
                f"n_train={n_train}, n_inputs={n_inputs}"
            )
        if len(model.input_names) != n_inputs:
            raise BundleError("manifest input_names disagree with n_inputs")
        if data_sha256(x, y) != manifest.get("training_data_sha256"):
            raise BundleError("training data do not match the manifest's training_data_sha256")
        y_norm = arrays["y_norm"]
        if (arrays["x_mean"].tolist() != norm.get("x_mean")
                or arrays["x_std"].tolist() != norm.get("x_std")
                or y_norm.shape != (2,)
                or [float(y_norm[0]), float(y_norm[1])] != [norm.get("y_mean"),
                                                            norm.get("y_std")]):
            raise BundleError("normalisation arrays disagree with the manifest's normalisation")
        model.train_X, model.train_y = x.copy(), y.copy()
        model.n_inputs = n_inputs
        model._set_normalisation(arrays["x_mean"], arrays["x_std"], float(y_norm[0]),
                                 float(y_norm[1]))
        model._build_modules(n_inputs, n_train)
        for prefix, module in model._modules().items():
            state = {}
            for key, ref in module.state_dict().items():
                name = f"param.{prefix}.{key}"
                if name not in arrays:
                    raise BundleError(f"bundle has no array {name!r}")
                if arrays[name].shape != tuple(ref.shape):
                    raise BundleError(
                        f"array {name!r} has shape {arrays[name].shape}, expected "
                        f"{tuple(ref.shape)}"
                    )
                state[key] = torch.from_numpy(arrays[name].copy())
            module.load_state_dict(state)
        model._freeze()
        try:
            model._build_cache()
        except ModelFitError as exc:
            raise BundleError(f"bundle parameters do not give a valid model: {exc}") from exc
        model.fit_info_ = dict(manifest.get("fit_info") or {})
        model.manifest_ = manifest
        model._fitted = True
        return model


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _kernel_hypers(kernel: gpytorch.kernels.ScaleKernel) -> dict[str, Any]:
    return {
        "lengthscales": kernel.base_kernel.lengthscale.detach().reshape(-1).tolist(),
        "outputscale": float(kernel.outputscale.detach()),
    }


def _kernel_boxes(
    kernel: gpytorch.kernels.ScaleKernel,
    lengthscale_bounds: tuple[float, float],
    outputscale_bounds: tuple[float, float],
) -> list[_Box]:
    base = kernel.base_kernel
    return [
        _raw_box(base.raw_lengthscale, base.raw_lengthscale_constraint, lengthscale_bounds),
        _raw_box(kernel.raw_outputscale, kernel.raw_outputscale_constraint, outputscale_bounds),
    ]


def _kernel_bounded(prefix: str, hypers: dict[str, Any], ls_bounds: tuple[float, float],
                    os_bounds: tuple[float, float]) -> list[tuple[str, float, tuple[float, float]]]:
    out = [(f"{prefix}.lengthscale[{i}]", float(v), ls_bounds)
           for i, v in enumerate(hypers["lengthscales"])]
    out.append((f"{prefix}.outputscale", float(hypers["outputscale"]), os_bounds))
    return out


def _clamped(value: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    return value.clamp(bounds[0] * (1 + 1e-9), bounds[1] * (1 - 1e-9))


# --------------------------------------------------------------------------- homoscedastic GP


class HomoscedasticGP(_GPModel):
    """Exact GP regression with one noise variance, the baseline of VHGPR.

    f ~ GP(0, ScaleKernel(RBFKernel(ard))) on standardised data; Gaussian likelihood with noise
    variance σ²; hyperparameters by L-BFGS-B on the exact log marginal likelihood (bounded
    iterations, ``settings.homoscedastic_maxiter``). ``latent`` gives mu = log σ² (raw y units²)
    and s2 = 0.
    """

    kind: ClassVar[str] = "homoscedastic"

    def _build_modules(self, d: int, n: int) -> None:
        self.gp = SignalGP(d)
        self.likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=Positive()
        ).double()

    def _modules(self) -> dict[str, torch.nn.Module]:
        return {"gp": self.gp, "likelihood": self.likelihood}

    def _mll(self, xn: torch.Tensor, yn: torch.Tensor) -> torch.Tensor:
        k = dense_kernel(self.gp.covar_module, xn, xn)
        noise = self.likelihood.noise.reshape(())
        out: torch.Tensor = _GaussianLogLik.apply(k, noise, yn, self.settings)
        return out

    def _initialise(self, xn: torch.Tensor, lengthscale_scale: torch.Tensor | None = None) -> None:
        s = self.settings
        d = xn.shape[1]
        with torch.no_grad():
            ls = torch.ones(1, d, dtype=torch.float64)
            if lengthscale_scale is not None:
                ls = ls * lengthscale_scale
            self.gp.covar_module.base_kernel.lengthscale = _clamped(ls, s.lengthscale_bounds)
            self.gp.covar_module.outputscale = torch.tensor(1.0, dtype=torch.float64)
            self.likelihood.noise = _clamped(torch.tensor([0.1], dtype=torch.float64),
                                             s.noise_variance_bounds)

    def _boxes(self) -> list[_Box]:
        s = self.settings
        lik = self.likelihood.noise_covar
        return [
            *_kernel_boxes(self.gp.covar_module, s.lengthscale_bounds, s.outputscale_bounds),
            _raw_box(lik.raw_noise, lik.raw_noise_constraint, s.noise_variance_bounds),
        ]

    def _fit_normalised(self, xn: torch.Tensor, yn: torch.Tensor) -> dict[str, Any]:
        gen = torch.Generator().manual_seed(self.seed)
        best: tuple[float, dict[str, torch.Tensor]] | None = None
        runs = []
        for attempt in range(self.restarts + 1):
            scale = None
            if attempt > 0:
                scale = torch.exp(self.settings.restart_log_spread
                                  * torch.randn(1, xn.shape[1], generator=gen,
                                                dtype=torch.float64))
            self._initialise(xn, scale)
            try:
                res = _minimise(self._boxes(), lambda: -self._mll(xn, yn),
                                self.settings.homoscedastic_maxiter, self.settings,
                                n_points=xn.shape[0])
            except ModelFitError as exc:
                runs.append({"attempt": attempt, "error": str(exc)})
                continue
            runs.append({"attempt": attempt, **res})
            if best is None or -res["loss"] > best[0]:
                best = (-res["loss"], self._state())
        if best is None:
            raise ModelFitError(f"homoscedastic GP fit failed: {runs[-1].get('error')}")
        self._load_state(best[1])
        self.bound_ = best[0] - yn.shape[0] * math.log(self._y_std)
        return {"bound_normalised": best[0], "runs": runs}

    def _state(self) -> dict[str, torch.Tensor]:
        return {f"{p}.{k}": v.detach().clone()
                for p, m in self._modules().items() for k, v in m.state_dict().items()}

    def _load_state(self, state: dict[str, torch.Tensor]) -> None:
        for p, m in self._modules().items():
            m.load_state_dict({k: state[f"{p}.{k}"] for k in m.state_dict()})

    def _build_cache(self) -> None:
        xn, yn = self._normalised_train()
        n = yn.shape[0]
        with torch.no_grad():
            k = dense_kernel(self.gp.covar_module, xn, xn)
            noise = self.likelihood.noise.reshape(())
            chol, _ = robust_cholesky(k + noise * torch.eye(n, dtype=k.dtype), self.settings,
                                      "K_f + σ²I")
            self._xn = xn
            self._alpha = torch.cholesky_solve(yn[:, None], chol).squeeze(-1)
            self._chol = chol  # v = (L^{-1} k*ᵀ)ᵀ by one triangular solve
            self._signal_var = self.gp.covar_module.outputscale.detach().reshape(())
            self._log_noise = torch.log(noise)
            if math.isnan(self.bound_):
                self.bound_ = float(self._mll(xn, yn)) - n * math.log(self._y_std)

    def _jet_kernels(self) -> tuple[list[JetKernel], float | torch.Tensor]:
        if getattr(self, "_jet_chol", None) is not self._chol:
            self._jet_inv = torch.cholesky_inverse(self._chol)  # (K_f + σ²I)^{-1}, cached
            self._jet_chol = self._chol
        kern = self.gp.covar_module
        f = JetKernel(self._xn, kern.base_kernel.lengthscale.detach().reshape(-1),
                      self._signal_var, self._alpha, self._jet_inv)
        return [f], self._log_noise

    def _latent_normalised(self, xn: torch.Tensor, float32: bool = False) -> LatentMoments:
        k_star = dense_kernel(self.gp.covar_module, xn, self._xn)  # (m, N)
        a = k_star @ self._alpha
        v = self._solve_lower("_chol", k_star.T, float32).T
        c2 = (self._signal_var - v.pow(2).sum(dim=1)).clamp_min(0.0)
        mu = self._log_noise.expand_as(a)
        return LatentMoments(a=a, c2=c2, mu=mu, s2=torch.zeros_like(a))

    def hyperparameters(self) -> dict[str, Any]:
        return {"f": _kernel_hypers(self.gp.covar_module),
                "noise_variance": float(self.likelihood.noise.detach().reshape(()))}

    def _bounded_values(self) -> list[tuple[str, float, tuple[float, float]]]:
        s = self.settings
        h = self.hyperparameters()
        return [*_kernel_bounded("f", h["f"], s.lengthscale_bounds, s.outputscale_bounds),
                ("noise_variance", h["noise_variance"], s.noise_variance_bounds)]

    _final_stages: ClassVar[tuple[str, ...]] = ("mll",)

    def _stage_statuses(self, info: dict[str, Any]) -> dict[str, dict[str, Any]]:
        runs = [r for r in info.get("runs", []) if "loss" in r]
        best = min(runs, key=lambda r: r["loss"])
        return {"mll": {"status": best["status"], "iterations": best["iterations"]}}


# --------------------------------------------------------------------------- VHGPR


class VHGPR(_GPModel):
    """Variational heteroscedastic GP regression (Lázaro-Gredilla & Titsias 2011; METHOD.md §2).

    Training (settings give the iteration caps): a homoscedastic GP initialises k_f,
    μ0 = its log noise variance, λ_i = ½ (so μ starts at μ0) and k_g from its residuals (see
    ``_initialise_from``); the bound F is then maximised over Λ alone with the
    hyperparameters held, then over everything jointly. With ``settings.lambda_solver``
    ``"newton"`` (default) the first stage is Newton's method on λ's stationarity condition
    and the second L-BFGS-B over the hyperparameters with λ solved again at each of their
    values (``_newton_stages``); with ``"lbfgs"`` both are L-BFGS-B, λ among its variables. With
    ``restarts`` > 0, further runs start from randomly scaled lengthscales (seeded) and the
    largest F is kept. ``bound_`` is F in raw units (F_normalised − N log s_y).
    """

    kind: ClassVar[str] = "vhgpr"

    def _build_modules(self, d: int, n: int) -> None:
        self.gp = SignalGP(d)
        self.likelihood = VHGPRLikelihood(n, d)
        self.mll = VHGPRMarginalLogLikelihood(self.likelihood, self.gp, self.settings)

    def _modules(self) -> dict[str, torch.nn.Module]:
        return {"gp": self.gp, "likelihood": self.likelihood}

    def _state(self) -> dict[str, torch.Tensor]:
        return {f"{p}.{k}": v.detach().clone()
                for p, m in self._modules().items() for k, v in m.state_dict().items()}

    def _load_state(self, state: dict[str, torch.Tensor]) -> None:
        for p, m in self._modules().items():
            m.load_state_dict({k: state[f"{p}.{k}"] for k in m.state_dict()})

    def _initialise_from(self, homo: HomoscedasticGP, xn: torch.Tensor, yn: torch.Tensor,
                         scale: torch.Tensor | None, scale_g: torch.Tensor | None) -> None:
        """Start from the fitted homoscedastic GP ``homo`` (normalised data xn (N, d), yn (N,)).

        k_f and μ0 = log σ² come from ``homo``; λ_i = ½ (so μ = μ0). The noise kernel k_g starts
        from the residuals e = y − E[f | y] = σ² (K_f + σ²I)^{-1} y: lengthscales those of k_f
        (the noise is taken to vary on the signal's scale), outputscale var(log e²) − π²/2
        (the excess over the log χ²₁ spread of homoscedastic noise), floored at
        ``settings.noise_init_min_outputscale``. ``scale``/``scale_g`` (1, d) multiply the
        starting lengthscales of k_f/k_g for random restarts.
        """
        s = self.settings
        with torch.no_grad():
            noise = homo.likelihood.noise.detach().reshape(())
            k = dense_kernel(homo.gp.covar_module, xn, xn)
            chol, _ = robust_cholesky(k + noise * torch.eye(k.shape[0], dtype=k.dtype), s,
                                      "K_f + σ²I")
            resid = noise * torch.cholesky_solve(yn[:, None], chol).squeeze(-1)
            log_e2 = torch.log(resid.pow(2).clamp_min(s.noise_init_residual_floor * noise))
            excess = float(log_e2.var()) - math.pi**2 / 2 if resid.numel() > 1 else 0.0
            self.gp.load_state_dict(homo.gp.state_dict())
            kf = self.gp.covar_module.base_kernel
            kg = self.likelihood.noise_kernel
            ls_g = kf.lengthscale.clone()
            if scale_g is not None:
                ls_g = ls_g * scale_g
            if scale is not None:
                kf.lengthscale = _clamped(kf.lengthscale * scale, s.lengthscale_bounds)
            kg.base_kernel.lengthscale = _clamped(ls_g, s.lengthscale_bounds)
            outputscale = max(excess, s.noise_init_min_outputscale) if math.isfinite(excess) \
                else s.noise_init_min_outputscale
            kg.outputscale = _clamped(torch.tensor(outputscale, dtype=torch.float64),
                                      s.noise_outputscale_bounds)
            self.likelihood.mu0.copy_(torch.log(noise).clamp(*s.mu0_bounds))
            self.likelihood.raw_log_lambda.fill_(math.log(0.5))

    def _boxes(self, lambda_only: bool, hyper_only: bool = False) -> list[_Box]:
        """L-BFGS-B's variables: log λ alone (``lambda_only``), the hyperparameters alone
        (``hyper_only``: μ0 and both kernels') or both."""
        s = self.settings
        lam = _box(self.likelihood.raw_log_lambda, math.log(s.lambda_bounds[0]),
                   math.log(s.lambda_bounds[1]))
        if lambda_only:
            return [lam]
        return [
            *([] if hyper_only else [lam]),
            _box(self.likelihood.mu0, *s.mu0_bounds),
            *_kernel_boxes(self.gp.covar_module, s.lengthscale_bounds, s.outputscale_bounds),
            *_kernel_boxes(self.likelihood.noise_kernel, s.lengthscale_bounds,
                           s.noise_outputscale_bounds),
        ]

    def _newton_stages(self, xn: torch.Tensor, yn: torch.Tensor, maxiter: int
                       ) -> tuple[dict[str, Any], dict[str, Any]]:
        """The fit with λ at its optimum (``settings.lambda_solver == "newton"``).

        λ is solved by Newton's method (:func:`~bucketfill.models.likelihood.solve_lambda`)
        with the starting hyperparameters held, then L-BFGS-B (``maxiter`` iterations) moves
        μ0 and both kernels' hyperparameters alone: every evaluation solves λ again, warm from
        the λ of the best point so far, and takes the gradient of F in closed form there
        (:func:`~bucketfill.models.likelihood.profile_gradients`), which at λ's optimum is the
        gradient of max_λ F. Leaves the model at the best hyperparameters with λ solved for
        them. Returns (the λ stage: Newton steps and F evaluations summed over every solve,
        the status and residual of the last solve; the hyperparameter stage of ``_minimise``).
        """
        s = self.settings
        lik, kf_mod, kg_mod = self.likelihood, self.gp.covar_module, self.likelihood.noise_kernel
        n = xn.shape[0]
        tally = {"solves": 0, "iterations": 0, "evaluations": 0, "unconverged": 0}

        def solve(lam0: torch.Tensor, k_f: torch.Tensor, k_g: torch.Tensor,
                  tol: float | None = None) -> tuple[FixedPointState, dict[str, Any]]:
            state, info = solve_lambda(k_f, k_g, lam0, lik.mu0.detach(), yn, s, tol)
            tally["solves"] += 1
            tally["iterations"] += info["steps"]
            tally["evaluations"] += info["evaluations"]
            tally["unconverged"] += info["status"] != "converged"
            return state, info

        with torch.no_grad():
            state, first = solve(lik.lam.detach(), dense_kernel(kf_mod, xn, xn),
                                 dense_kernel(kg_mod, xn, xn))
        best: dict[str, Any] = {"loss": -float(state.bound), "lam": state.lam, "mu": state.mu}

        def loss() -> torch.Tensor:
            k_f = dense_kernel(kf_mod, xn, xn)
            k_g = dense_kernel(kg_mod, xn, xn)
            start = rescaled_start(best["lam"], best["mu"], k_g.detach(), lik.mu0.detach())
            st, _ = solve(start, k_f.detach(), k_g.detach())
            grad_kf, grad_kg, grad_mu0 = profile_gradients(st)
            value = float(-st.bound)
            if value < best["loss"]:
                best.update(loss=value, lam=st.lam, mu=st.mu)
            linear = (grad_kf * k_f).sum() + (grad_kg * k_g).sum() + grad_mu0 * lik.mu0
            return -st.bound - (linear - linear.detach())

        hyper = _minimise(self._boxes(False, hyper_only=True), loss, maxiter, s, n_points=n,
                          first_step=s.hyper_first_step,
                          plateau_test=(s.hyper_plateau_iterations, s.hyper_plateau_tol))
        with torch.no_grad():
            state, last = solve(best["lam"], dense_kernel(kf_mod, xn, xn),
                                dense_kernel(kg_mod, xn, xn), s.lambda_final_tol)
            lik.raw_log_lambda.copy_(state.lam.log())
        hyper["loss"] = -float(state.bound)
        lam_stage = {"loss": -float(state.bound), "status": last["status"],
                     "residual": last["residual"], "first_solve": first, **tally}
        return lam_stage, hyper

    def _fit_normalised(self, xn: torch.Tensor, yn: torch.Tensor) -> dict[str, Any]:
        s = self.settings
        homo = HomoscedasticGP(seed=self.seed, settings=s)
        homo._build_modules(xn.shape[1], xn.shape[0])
        homo._initialise(xn)
        homo_res = _minimise(homo._boxes(), lambda: -homo._mll(xn, yn),
                             s.homoscedastic_maxiter, s, n_points=xn.shape[0])
        self.likelihood.set_train_inputs(xn)
        gen = torch.Generator().manual_seed(self.seed)
        d = xn.shape[1]

        def loss() -> torch.Tensor:
            return -self.mll(xn, yn)

        best: tuple[float, dict[str, torch.Tensor]] | None = None
        runs: list[dict[str, Any]] = []
        for attempt in range(self.restarts + 1):
            scale = scale_g = None
            if attempt > 0:
                scale, scale_g = (
                    torch.exp(s.restart_log_spread
                              * torch.randn(1, d, generator=gen, dtype=torch.float64))
                    for _ in range(2)
                )
            self._initialise_from(homo, xn, yn, scale, scale_g)
            maxiter = s.joint_maxiter if attempt == 0 else s.restart_maxiter
            try:
                if s.lambda_solver == "newton":
                    stage1, stage2 = self._newton_stages(xn, yn, maxiter)
                else:
                    stage1 = _minimise(self._boxes(True), loss, s.lambda_maxiter, s,
                                       n_points=xn.shape[0])
                    stage2 = _minimise(self._boxes(False), loss, maxiter, s,
                                       n_points=xn.shape[0])
            except ModelFitError as exc:
                runs.append({"attempt": attempt, "error": str(exc)})
                continue
            bound = -stage2["loss"]
            runs.append({"attempt": attempt, "lambda_stage": stage1, "joint_stage": stage2,
                         "bound_normalised": bound})
            if best is None or bound > best[0]:
                best = (bound, self._state())
        if best is None:
            raise ModelFitError(f"VHGPR fit failed in every run: {runs[-1].get('error')}")
        self._load_state(best[1])
        self.bound_ = best[0] - yn.shape[0] * math.log(self._y_std)
        return {"bound_normalised": best[0], "homoscedastic_init": homo_res, "runs": runs}

    def _build_cache(self) -> None:
        xn, yn = self._normalised_train()
        self.likelihood.set_train_inputs(xn)
        with torch.no_grad():
            terms = self.mll.terms(xn, yn)
            if not bool(torch.isfinite(terms.bound)):
                raise ModelFitError("the bound F is not finite at the fitted parameters")
            n = yn.shape[0]
            eye = torch.eye(n, dtype=torch.float64)
            self._xn = xn
            k_f = dense_kernel(self.gp.covar_module, xn, xn)
            k_g = dense_kernel(self.likelihood.noise_kernel, xn, xn)
            chol_f, _ = robust_cholesky(k_f + torch.diag(terms.r), self.settings, "K_f + R")
            self._alpha = torch.cholesky_solve(yn[:, None], chol_f).squeeze(-1)
            self._chol_f = chol_f
            # (K_g + Λ^{-1})^{-1} = Λ^½ B^{-1} Λ^½ = Mᵀ M with M = chol(B)^{-1} Λ^½
            sqrt_lam = self.likelihood.lam.detach().sqrt()
            b = eye + sqrt_lam[:, None] * k_g * sqrt_lam[None, :]
            chol_b, _ = robust_cholesky(b, self.settings, "B = I + Λ^½ K_g Λ^½")
            # w = k_g* M^T = (k_g* ∘ λ^½) chol(B)^{-T}, one triangular solve per prediction
            self._chol_b = chol_b
            self._sqrt_lam = sqrt_lam
            self._beta = terms.beta
            self._mu0 = self.likelihood.mu0.detach().clone()
            self._signal_var = self.gp.covar_module.outputscale.detach().reshape(())
            self._noise_signal_var = self.likelihood.noise_kernel.outputscale.detach().reshape(())
            self._terms = terms
            self.bound_ = float(terms.bound) - n * math.log(self._y_std)

    def _jet_kernels(self) -> tuple[list[JetKernel], float | torch.Tensor]:
        if getattr(self, "_jet_chol", None) is not self._chol_f:
            # (K_f + R)^{-1} and (K_g + Λ^{-1})^{-1} = Λ^½ B^{-1} Λ^½, cached per fitted model
            self._jet_inv_f = torch.cholesky_inverse(self._chol_f)
            lam = self._sqrt_lam
            self._jet_inv_g = lam[:, None] * torch.cholesky_inverse(self._chol_b) * lam[None, :]
            self._jet_chol = self._chol_f
        kf, kg = self.gp.covar_module, self.likelihood.noise_kernel
        f = JetKernel(self._xn, kf.base_kernel.lengthscale.detach().reshape(-1),
                      self._signal_var, self._alpha, self._jet_inv_f)
        g = JetKernel(self._xn, kg.base_kernel.lengthscale.detach().reshape(-1),
                      self._noise_signal_var, self._beta, self._jet_inv_g)
        return [f, g], self._mu0

    def _latent_normalised(self, xn: torch.Tensor, float32: bool = False) -> LatentMoments:
        k_f = dense_kernel(self.gp.covar_module, xn, self._xn)  # (m, N)
        k_g = dense_kernel(self.likelihood.noise_kernel, xn, self._xn)
        a = k_f @ self._alpha
        # left solves on k*ᵀ: at m = 10⁴ a right-sided solve on k* was twice as slow
        v = self._solve_lower("_chol_f", k_f.T, float32).T
        c2 = (self._signal_var - v.pow(2).sum(dim=1)).clamp_min(0.0)
        mu = k_g @ self._beta + self._mu0
        w = self._solve_lower("_chol_b", (k_g * self._sqrt_lam).T, float32).T
        s2 = (self._noise_signal_var - w.pow(2).sum(dim=1)).clamp_min(0.0)
        return LatentMoments(a=a, c2=c2, mu=mu, s2=s2)

    @property
    def lambda_(self) -> np.ndarray:
        """The fitted variational parameters λ (N,)."""
        return self.likelihood.lam.detach().numpy().copy()

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "f": _kernel_hypers(self.gp.covar_module),
            "g": _kernel_hypers(self.likelihood.noise_kernel),
            "mu0": float(self.likelihood.mu0.detach()),
        }

    def _bounded_values(self) -> list[tuple[str, float, tuple[float, float]]]:
        s = self.settings
        h = self.hyperparameters()
        return [*_kernel_bounded("f", h["f"], s.lengthscale_bounds, s.outputscale_bounds),
                *_kernel_bounded("g", h["g"], s.lengthscale_bounds, s.noise_outputscale_bounds),
                ("mu0", h["mu0"], s.mu0_bounds)]

    _final_stages: ClassVar[tuple[str, ...]] = ("joint",)

    def _stage_statuses(self, info: dict[str, Any]) -> dict[str, dict[str, Any]]:
        runs = [r for r in info.get("runs", []) if "joint_stage" in r]
        best = max(runs, key=lambda r: r["bound_normalised"])
        out = {name: {"status": best[key]["status"], "iterations": best[key]["iterations"]}
               for name, key in (("lambda", "lambda_stage"), ("joint", "joint_stage"))}
        if "solves" in best["lambda_stage"]:
            out["lambda"].update(solver="newton", solves=best["lambda_stage"]["solves"],
                                 unconverged=best["lambda_stage"]["unconverged"])
        return out

    def _convergence_report(self, info: dict[str, Any]) -> dict[str, Any]:
        rep = super()._convergence_report(info)
        if rep["stages"].get("lambda", {}).get("solver") == "newton":
            # λ is solved afresh at the kept hyperparameters: its solve must have converged
            # too ("flat": stationary to round-off)
            rep["converged"] = rep["converged"] and \
                rep["stages"]["lambda"]["status"] in ("converged", "flat")
            rep["lambda_unconverged_solves"] = rep["stages"]["lambda"]["unconverged"]
        res = self.fixed_point_residual()
        rep["lambda_residual_max"] = float(np.abs(res).max())
        rep["lambda_residual_rms"] = float(np.sqrt(np.mean(res**2)))
        # K_g is numerically singular along smooth directions, where λ does not move F and is
        # not identified; what the residual does to the posterior mean μ = K_g β + μ0 is
        xn = self._xn
        with torch.no_grad():
            k_g = dense_kernel(self.likelihood.noise_kernel, xn, xn)
            r = torch.from_numpy(res)
            rep["lambda_mean_shift"] = float((k_g @ r).norm()
                                             / (k_g @ self._beta).norm().clamp_min(1e-300))
        rep["noise_collapsed"] = any(b["name"] == "g.outputscale" and b["bound"] == "low"
                                     for b in rep["at_bounds"])
        with torch.no_grad():
            lat = self._latent_normalised(self._xn)
        sd = lat.noise_variance.sqrt().numpy()
        lo, hi = np.percentile(sd, [10, 90])
        rep["noise_sd_ratio"] = float(hi / lo) if lo > 0 else math.inf
        return rep

    def fixed_point_residual(self) -> np.ndarray:
        """λ_i − [½ − ½ R_ii((K_f + R)^{-1}_ii − α_i²)] (N,): zero at a stationary point in Λ."""
        self._require_fitted()
        terms = self._terms
        eye = torch.eye(self._chol_f.shape[0], dtype=torch.float64)
        # [A^{-1}]_ii = Σ_j (L^{-1})_ji², column sums of (L^{-1})²
        a_inv_diag = torch.linalg.solve_triangular(self._chol_f, eye,
                                                   upper=False).pow(2).sum(dim=0)
        target = 0.5 - 0.5 * terms.r * (a_inv_diag - self._alpha.pow(2))
        return (self.likelihood.lam.detach() - target).numpy().copy()


class BoundLatentJet:
    """:meth:`_GPModel.latent_jet` for a batch of inputs whose columns outside ``cols`` are
    fixed (see :meth:`_GPModel.bind_jet`); raw units in and out."""

    def __init__(self, model: _GPModel, jets: BoundSEJets, mu0: float | torch.Tensor) -> None:
        self.model = model
        self._jets = jets
        self._mu0 = mu0
        self.cols = jets.cols
        self._mean_c = model._x_mean_t[self.cols]
        self._std_c = model._x_std_t[self.cols]

    def at(self, rows: torch.Tensor | None, values: torch.Tensor,
           curvature: bool = True) -> LatentJet:
        """The jet of the batch rows ``rows`` (long (r,); None: all) at raw ``values`` (r, p)
        of the columns."""
        m = self.model
        with torch.no_grad():
            xc = (values - self._mean_c) / self._std_c
            parts = self._jets.jets(rows, xc, curvature)
            f: SEJet = parts[0]
            sd = self._std_c
            g1, g2 = sd[None, :], sd[None, :, None] * sd[None, None, :]
            ys, yv = m._y_std, m._y_std**2
            assert f.var is not None and f.var_grad is not None and f.var_hess is not None
            qs2: torch.Tensor | None
            if len(parts) == 1:
                zeros = torch.zeros_like(f.mean)
                mu, s2 = zeros + self._mu0, zeros
                dmu = ds2 = torch.zeros_like(f.mean_grad)
                hmu = hs2 = torch.zeros_like(f.mean_hess)
                qs2 = hs2 if curvature else None
            else:
                g = parts[1]
                assert g.var is not None and g.var_grad is not None and g.var_hess is not None
                mu, s2 = g.mean + self._mu0, g.var
                dmu, ds2, hmu, hs2 = g.mean_grad, g.var_grad, g.mean_hess, g.var_hess
                qs2 = None if g.var_curv is None else g.var_curv / g2
            qc2 = None if f.var_curv is None else f.var_curv * yv / g2
            return LatentJet(
                a=f.mean * ys + m._y_mean, c2=f.var * yv,
                mu=mu + m._log_y_var, s2=s2,
                da=f.mean_grad * ys / g1, dc2=f.var_grad * yv / g1,
                dmu=dmu / g1, ds2=ds2 / g1,
                ha=f.mean_hess * ys / g2, hc2=f.var_hess * yv / g2,
                hmu=hmu / g2, hs2=hs2 / g2, qc2=qc2, qs2=qs2,
            )
