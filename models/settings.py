"""The one place for the numerical settings of the GP models.

Every jitter, node count, iteration cap and bound used by :mod:`bucketfill.models.gp` comes from a
:class:`NumericalSettings` instance, so a fit is reproducible from its settings and seed alone (the
settings travel in a model bundle's manifest).

Bounds on hyperparameters are in *normalised* units: inputs are standardised per dimension (zero
mean, unit standard deviation over the training set) and outputs are standardised likewise before
fitting. They keep fits sane (a lengthscale far below the spacing of standardised data or far
above its range is never a useful optimum) and keep the L-BFGS-B line search away from overflow.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from bucketfill.core.errors import InputError

LAMBDA_SOLVERS = ("newton", "lbfgs")
"""The values of :attr:`NumericalSettings.lambda_solver`."""


@dataclass(frozen=True)
class NumericalSettings:
    """Numerical settings of the GP models (all dimensionless, normalised units).

    Attributes:
        jitter: added to the diagonal of every matrix before its Cholesky factorisation
            (K_f + R, B = I + Λ^½ K_g Λ^½, K_f + σ²I).
        max_jitter: the largest jitter tried; on a failed factorisation the jitter is multiplied
            by 10 until it reaches this value, then the fit fails with ``ModelFitError``.
        quadrature_nodes: Gauss–Hermite nodes for the predictive density over g*.
        homoscedastic_maxiter: L-BFGS-B iterations for the homoscedastic GP (also VHGPR's
            initialisation).
        lambda_solver: how VHGPR's fit treats the variational parameters λ. ``"newton"``
            (default): λ is held at its optimum for every value of the hyperparameters, by
            Newton's method on METHOD §2's stationarity condition
            (:func:`bucketfill.models.likelihood.solve_lambda`), and L-BFGS-B moves the
            hyperparameters alone with the closed-form gradients of F there (the envelope
            theorem). ``"lbfgs"``: λ are L-BFGS-B variables, a Λ-only stage then a joint
            stage (the earlier method). λ is badly conditioned as an L-BFGS-B variable (not
            identified along K_g's null space): at N = 1000 (soil pc1 of a 400-trial
            collection) ``"lbfgs"`` took 458 iterations and 361 s to a lower bound, the Newton
            path 33 hyperparameter iterations and 74 s; soil pc2 734 s on the 1000-iteration
            cap against 41 s converged, held-out NLPD better on both.
        lambda_tol: a Newton solve of λ during the fit stops when max_i |λ_i − clip(λ_i*)|
            ≤ this, λ* the fixed point ½ − ½ R_ii([A^{-1}]_ii − α_i²). Convergence is
            quadratic; at 1e-3 F is within ~1e-6 nats of its maximum in λ (the error falls
            as the square of the residual). Measured at N = 1000 (soil pc1): 1e-3 against
            1e-5 took 171 instead of 201 evaluations of F, to a bound 1e-4 nats higher.
        lambda_final_tol: the same for the last solve, at the hyperparameters the fit keeps
            (the λ the model keeps and ``fit_report`` checks); round-off keeps the residual
            above ~1e-10 at N = 1000, where a step that does not change F ends the solve.
        lambda_newton_maxiter: Newton steps per solve of λ (a warm-started solve takes 1–3;
            the first one, from λ = ½, 5–10).
        lambda_step_reach: a Newton step of λ is shortened so that no log R_ii moves by more
            than this to first order (Δ log R = P δ; a trust region: R_ii changes by at most
            the factor e^8 per step).
        lambda_step_floor: no λ_i falls below this fraction of its value in one step (λ stays
            positive; a quarter).
        lambda_sufficient_rise: a step is kept when F rises by at least this fraction of the
            rise its gradient predicts (Armijo's condition).
        lambda_damping_tries: Levenberg–Marquardt shifts tried per step before the solve
            stops as ``"stalled"``.
        lambda_damping_start: the shift ν of the first damped try after a rejected Newton
            step (ν = 0).
        lambda_damping_factor: the shift ν grows by this factor (from
            ``lambda_damping_start``) after a rejected step and falls by it after a kept one
            that did not contract the residual.
        lambda_damping_reset: a shift below this returns to 0 (Newton's step) after a kept
            step.
        lambda_contraction: a kept step that cuts the residual to this fraction or less
            returns the shift to 0; a step that does not change F beyond round-off and does
            not cut the residual so far ends the solve (``"flat"``).
        lambda_flat_rtol: F counts as unchanged within this fraction of |F| + N (round-off).
        lambda_gmres_rtol: GMRES solves each Newton system to the relative residual
            ``lambda_gmres_rtol`` × max_i |λ_i − λ_i*| (an inexact Newton forcing term:
            loose far from the optimum, tight near it), at most ``lambda_gmres_rtol`` and at
            least ``lambda_gmres_rtol_min``.
        lambda_gmres_rtol_min: the tightest GMRES tolerance of a Newton step.
        lambda_gmres_maxiter: GMRES iterations per Newton system (at most N); a system that
            does not reach its tolerance is solved densely.
        hyper_plateau_iterations, hyper_plateau_tol: with ``"newton"``, the plateau test of
            the hyperparameter stage (as ``plateau_iterations`` / ``plateau_tol``): over 5
            iterations F rose by less than 1e-5 nats per point. Each iteration costs a λ
            solve, and the last ones of a fit at N = 1000 moved F by a few 1e-4 nats in all.
        hyper_first_step: with ``"newton"``, the length of L-BFGS-B's first trial step in
            the hyperparameters (raw units: softplus-inverse lengthscales and outputscales,
            μ0). L-BFGS-B's own first step is a unit one, which changes k_g by a factor of
            ~e and put λ's optimum so far away that its solve cost as much as ten others.
        lambda_maxiter: L-BFGS-B iterations of VHGPR's first stage (Λ alone, hyperparameters
            held); ``"lbfgs"`` only (the Newton path's first stage is a Newton solve).
        joint_maxiter: L-BFGS-B iterations of VHGPR's second stage (everything jointly; with
            ``"newton"`` the hyperparameters, λ at its optimum).
        restart_maxiter: joint iterations for each extra random restart.
        ftol, gtol: L-BFGS-B relative-reduction and projected-gradient tolerances.
        plateau_iterations, plateau_tol: a fit stage also stops (status ``"plateau"``) when its
            loss fell by less than ``plateau_tol`` nats per training point over the last
            ``plateau_iterations`` iterations. VHGPR's bound has long, nearly flat valleys in Λ
            where L-BFGS-B's own tests never fire: at N = 250 (fill data), going from 150 to
            2000 joint iterations moved the bound by 0.2 nats (8e-4 per point) and the held-out
            NLPD by 5e-4, so the cap, not convergence, used to end every fit. 1e-4 against
            3e-5: held-out NLPD -1.9564 against -1.9563 (fill, N = 250) and -1.3960 against
            -1.3947 (soil pc2, N = 500) at 70 % of the fit time.
        lengthscale_bounds: bounds of every ARD lengthscale (both kernels).
        outputscale_bounds: bounds of the signal variance σ0² of k_f.
        noise_outputscale_bounds: bounds of the signal variance of k_g (log-noise units²).
        noise_variance_bounds: bounds of the homoscedastic noise variance.
        noise_init_min_outputscale: the smallest initial signal variance of k_g. VHGPR starts
            k_g from the homoscedastic GP's residuals e_i: its outputscale is the variance of
            log e_i² less π²/2 (the variance of log χ²₁, what pure homoscedastic noise gives),
            floored here so that a nearly homoscedastic start can still move.
        noise_init_residual_floor: before the log, each e_i² is floored at this fraction of
            the homoscedastic noise variance (an exactly fitted point would give log 0).
        lambda_bounds: bounds of each variational parameter λ_i.
        mu0_bounds: bounds of the prior mean μ0 of the log noise variance.
        restart_log_spread: random restarts draw each log-lengthscale as the initial value plus
            Normal(0, restart_log_spread²).
        log_noise_clip: the effective log noise variance log R_ii = μ_i − Σ_ii/2 of VHGPR's bound
            is clipped to ±log_noise_clip (normalised units, i.e. relative to var(y)) so that a
            wild line-search trial gives a finite, very poor bound instead of an overflow; the
            clip is far from any fitted value (e^{±30}).
        single_thread_below: fits with fewer training points than this run with one torch
            thread (restored afterwards). Measured on the shared 2-core machine (load 3-6) at
            N = 1000: two threads gave a Cholesky no faster, ``cholesky_inverse`` 2-15× slower
            and elementwise passes 10× slower than one, and a whole fit 9× slower, so fits of
            every practical size run on one thread.
        min_variance: floor applied to predictive variances before a square root or a log.
        mc_samples: Monte Carlo sample count for checks of the quadrature (tests, diagnostics).
    """

    jitter: float = 1e-8
    max_jitter: float = 1e-3
    quadrature_nodes: int = 32
    homoscedastic_maxiter: int = 500
    lambda_solver: str = "newton"
    lambda_tol: float = 1e-3
    lambda_final_tol: float = 1e-8
    lambda_newton_maxiter: int = 50
    lambda_step_reach: float = 8.0
    lambda_step_floor: float = 0.25
    lambda_sufficient_rise: float = 1e-4
    lambda_damping_tries: int = 25
    lambda_damping_start: float = 1.0
    lambda_damping_factor: float = 4.0
    lambda_damping_reset: float = 4e-3
    lambda_contraction: float = 0.5
    lambda_flat_rtol: float = 1e-11
    lambda_gmres_rtol: float = 1e-2
    lambda_gmres_rtol_min: float = 1e-10
    lambda_gmres_maxiter: int = 200
    hyper_first_step: float = 0.1
    hyper_plateau_iterations: int = 5
    hyper_plateau_tol: float = 1e-5
    lambda_maxiter: int = 200
    joint_maxiter: int = 1000
    restart_maxiter: int = 500
    ftol: float = 1e-10
    gtol: float = 1e-6
    plateau_iterations: int = 25
    plateau_tol: float = 1e-4
    lengthscale_bounds: tuple[float, float] = (1e-2, 1e2)
    outputscale_bounds: tuple[float, float] = (1e-4, 1e2)
    noise_outputscale_bounds: tuple[float, float] = (1e-4, 1e2)
    noise_variance_bounds: tuple[float, float] = (1e-6, 10.0)
    noise_init_min_outputscale: float = 0.1
    noise_init_residual_floor: float = 1e-6
    lambda_bounds: tuple[float, float] = (1e-6, 1e3)
    mu0_bounds: tuple[float, float] = (-20.0, 5.0)
    restart_log_spread: float = 0.7
    log_noise_clip: float = 30.0
    single_thread_below: int = 20_000
    min_variance: float = 1e-300
    mc_samples: int = 200_000

    def __post_init__(self) -> None:
        if self.lambda_solver not in LAMBDA_SOLVERS:
            raise InputError(f"lambda_solver must be one of {LAMBDA_SOLVERS}, got "
                             f"{self.lambda_solver!r}", field="lambda_solver")
        positive = ("jitter", "max_jitter", "ftol", "gtol", "plateau_tol", "restart_log_spread",
                    "lambda_tol", "lambda_final_tol", "hyper_first_step", "hyper_plateau_tol",
                    "lambda_step_reach", "lambda_damping_start", "lambda_damping_reset",
                    "lambda_flat_rtol",
                    "lambda_gmres_rtol_min",
                    "min_variance",
                    "log_noise_clip", "noise_init_min_outputscale",
                    "noise_init_residual_floor")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be a finite positive number, got {value!r}",
                                 field=name)
        fractions = ("lambda_step_floor", "lambda_sufficient_rise", "lambda_contraction",
                     "lambda_gmres_rtol")
        for name in fractions:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 < value < 1):
                raise InputError(f"{name} must be a number in (0, 1), got {value!r}", field=name)
        if not (isinstance(self.lambda_damping_factor, int | float)
                and math.isfinite(self.lambda_damping_factor) and self.lambda_damping_factor > 1):
            raise InputError("lambda_damping_factor must be a finite number > 1, got "
                             f"{self.lambda_damping_factor!r}", field="lambda_damping_factor")
        if self.lambda_gmres_rtol_min > self.lambda_gmres_rtol:
            raise InputError("lambda_gmres_rtol_min must be <= lambda_gmres_rtol",
                             field="lambda_gmres_rtol_min")
        if self.max_jitter < self.jitter:
            raise InputError("max_jitter must be >= jitter", field="max_jitter")
        counts = ("quadrature_nodes", "homoscedastic_maxiter", "lambda_maxiter",
                  "lambda_newton_maxiter", "hyper_plateau_iterations",
                  "lambda_damping_tries", "lambda_gmres_maxiter",
                  "plateau_iterations", "joint_maxiter", "restart_maxiter", "mc_samples",
                  "single_thread_below")
        for name in counts:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}", field=name)
        bounds = ("lengthscale_bounds", "outputscale_bounds", "noise_outputscale_bounds",
                  "noise_variance_bounds", "lambda_bounds", "mu0_bounds")
        for name in bounds:
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InputError(f"{name} must be finite (low, high) with low < high", field=name)
            if name != "mu0_bounds" and lo <= 0:
                raise InputError(f"{name} must be positive", field=name)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples as lists) that :meth:`from_dict` turns back."""
        out = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NumericalSettings:
        """Rebuild settings from :meth:`to_dict` output; unknown keys raise ``InputError``."""
        if not isinstance(data, dict):
            raise InputError("settings must be a mapping", field="settings")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise InputError(f"unknown settings: {sorted(unknown)}", field="settings")
        kwargs: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
        }
        return cls(**kwargs)
