"""Sparse VHGPR: a heteroscedastic GP for large data, as a native GPyTorch approximate GP.

The model of METHOD.md §2, y = f(x) + ε, ε ~ N(0, exp(g(x))), with f ~ GP(0, k_f) and
g ~ GP(μ0, k_g) (both ARD squared exponential), approximated by two independent sparse
variational GPs (Titsias 2009; Hensman et al. 2013, 2015; the "chained GP" of Saul et al. 2016):
each latent function has its own M inducing inputs Z_f, Z_g and a free Gaussian q(u) (whitened,
full covariance), and the evidence lower bound

    ELBO = Σ_i E_q[log N(y_i | f_i, e^{g_i})] − KL(q(u_f) ‖ p(u_f)) − KL(q(u_g) ‖ p(u_g))

is maximised by minibatch Adam over the variational parameters, the inducing inputs, the kernel
hyperparameters and μ0. The likelihood term is
:class:`~bucketfill.models.likelihood.HeteroscedasticGaussianLikelihood` (closed form over f,
Gauss–Hermite over g); with Z = X and full-rank q(u) the optimum of this bound is VHGPR's bound F
(the optimal q(f) given q(g) has precision K_f^{-1} + R^{-1}, R_ii = 1 / E[e^{-g_i}] =
exp(μ_i − Σ_ii/2), and the optimal q(g) has precision K_g^{-1} + Λ), which the tests check.

Training (:class:`SparseSettings`): an exact VHGPR on a random subset of ``init_points``
(normalised units) gives the starting hyperparameters and q(u) (its posterior means at the
inducing inputs, whitened); the inducing inputs start at k-means centres of the inputs (or by
greedy variance selection, a pivoted Cholesky of K_f); then ``max_steps`` Adam steps on
minibatches of ``batch_size`` with a cosine decay of the step size. Under ``torchrun`` (an
initialised ``torch.distributed`` process group) every rank takes its share of each minibatch
and DDP averages the gradients, so the steps are those of one process (see
:mod:`bucketfill.models.distributed`).

Prediction costs O(M²) per test point whatever n: the latent moments are

    a* = k_f*ᵀ L_f^{-T} m_f,   c*² = k_f** + k_f*ᵀ L_f^{-T} (S_f − I) L_f^{-1} k_f*,

(L the Cholesky factor of K_zz, q(v) = N(m, S) the whitened posterior) and likewise μ*, σ*² for
g plus μ0. Everything that does not depend on the test inputs is cached per fitted model
(α = L^{-T} m, W = L^{-T}(S − I)L^{-1}, the kernels' scaled inducing inputs), so a batch of test
inputs costs a small product per function and one ``exp`` for both kernels and one batched
product with ``[W | α]``, in plain torch (no GPyTorch objects on this path; ``model.gp(x)``, the
GPyTorch path, gives the same moments up to K_zz's conditioning, tested).

Raw units in and out, as :class:`~bucketfill.models.gp.VHGPR`: ``fit``, ``predict``,
``log_predictive_density``, ``latent`` (torch, differentiable in X), ``log_density``,
``log_density_from_latent``, ``save``/``load`` (safetensors + JSON). The training data are kept
(``train_X``, ``train_y``: the controller starts its search from them) but never used to predict.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import gpytorch
import numpy as np
import scipy.cluster.vq
import torch
from gpytorch.constraints import Positive

from bucketfill.core.errors import InputError, ModelFitError

from .gp import VHGPR, LatentMoments, _GPModel, _kernel_bounded
from .jet import JetKernel
from .likelihood import HeteroscedasticGaussianLikelihood, robust_cholesky, se_kernel_matrix
from .settings import NumericalSettings

__all__ = ["ChainedSVGP", "SparseSettings", "SparseVHGPR"]

INDUCING_INITS = ("kmeans", "greedy")
DEVICES = ("cpu", "cuda", "auto")


@dataclass(frozen=True)
class SparseSettings:
    """Training settings of :class:`SparseVHGPR` (normalised units; counts of steps and points).

    Attributes:
        batch_size: minibatch size of each Adam step (the whole data when n is smaller).
        max_steps: Adam steps.
        learning_rate: Adam's step size before the decay.
        decay_start: fraction of ``max_steps`` after which the step size decays (cosine) to
            ``final_lr_ratio`` × ``learning_rate`` at the last step, so the minibatch noise
            of the hyperparameters settles.
        final_lr_ratio: see ``decay_start``.
        init_points: size of the random subset the exact VHGPR of the initialisation is fitted
            on.
        inducing_init: ``"kmeans"`` (k-means centres of the inputs) or ``"greedy"`` (greedy
            variance selection: the inputs of largest conditional variance under the initial
            k_f, one at a time).
        init_candidates: k-means runs on (and greedy selection picks from) a random subset of
            at most this many inputs.
        kmeans_iterations: Lloyd iterations of the k-means.
        learn_inducing: whether the inducing inputs move during training.
        inducing_jitter: added to the diagonal of K_zz (GPyTorch's ``jitter_val``).
        likelihood_nodes: Gauss–Hermite nodes of the expected log-likelihood over g.
        init_variance_floor: the whitened q(u) starts as N(L^{-1} m, s I) with s the mean
            posterior variance of the exact fit at Z over the prior variance, floored here.
        plateau_tol: the fit counts as converged when the mean minibatch ELBO (nats per point)
            of the last tenth of the steps differs from the tenth before by less than this.
        eval_batch: chunk size when the ELBO is evaluated on the whole data after training.
        device: ``"cpu"``, ``"cuda"`` or ``"auto"`` (CUDA when present); the trained model is
            moved back to the CPU.
    """

    batch_size: int = 1024
    max_steps: int = 3000
    learning_rate: float = 0.02
    decay_start: float = 0.5
    final_lr_ratio: float = 0.05
    init_points: int = 500
    inducing_init: str = "kmeans"
    init_candidates: int = 20_000
    kmeans_iterations: int = 30
    learn_inducing: bool = True
    inducing_jitter: float = 1e-6
    likelihood_nodes: int = 20
    init_variance_floor: float = 1e-3
    plateau_tol: float = 2e-3
    eval_batch: int = 8192
    device: str = "cpu"

    def __post_init__(self) -> None:
        counts = ("batch_size", "max_steps", "init_points", "init_candidates",
                  "kmeans_iterations", "likelihood_nodes", "eval_batch")
        for name in counts:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}", field=name)
        if self.init_points < 2:
            raise InputError("init_points must be >= 2", field="init_points")
        if self.likelihood_nodes < 2:
            raise InputError("likelihood_nodes must be >= 2", field="likelihood_nodes")
        positive = ("learning_rate", "final_lr_ratio", "inducing_jitter", "init_variance_floor",
                    "plateau_tol")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value) or value <= 0:
                raise InputError(f"{name} must be a finite positive number, got {value!r}",
                                 field=name)
        if isinstance(self.decay_start, bool) or not isinstance(self.decay_start, int | float) \
                or not 0.0 <= self.decay_start <= 1.0:
            raise InputError(f"decay_start must be in [0, 1], got {self.decay_start!r}",
                             field="decay_start")
        if self.final_lr_ratio > 1.0:
            raise InputError("final_lr_ratio must be <= 1", field="final_lr_ratio")
        if self.inducing_init not in INDUCING_INITS:
            raise InputError(f"inducing_init must be one of {INDUCING_INITS}, got "
                             f"{self.inducing_init!r}", field="inducing_init")
        if not isinstance(self.learn_inducing, bool):
            raise InputError("learn_inducing must be true or false", field="learn_inducing")
        if self.device not in DEVICES:
            raise InputError(f"device must be one of {DEVICES}, got {self.device!r}",
                             field="device")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict that :meth:`from_dict` turns back."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SparseSettings:
        """Rebuild settings from :meth:`to_dict` output; unknown keys raise ``InputError``."""
        if not isinstance(data, dict):
            raise InputError("sparse settings must be a mapping", field="training")
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise InputError(f"unknown sparse settings: {sorted(unknown)}", field="training")
        return cls(**data)


# --------------------------------------------------------------------------- the GPyTorch model


class _ChainedMean(gpytorch.means.Mean):
    """Prior means of the two latent functions: 0 for f, the constant μ0 for g."""

    def __init__(self) -> None:
        super().__init__()
        self.register_parameter("mu0", torch.nn.Parameter(torch.zeros((), dtype=torch.float64)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x (..., 2, k, d): batch 0 is f, batch 1 is g
        shift = torch.stack([torch.zeros_like(self.mu0), self.mu0]).reshape(2, 1)
        return shift.expand(x.shape[:-1])


class ChainedSVGP(gpytorch.models.ApproximateGP):
    """Two independent sparse variational GPs, f (task 0) and g (task 1), in one GPyTorch model.

    ``model(x)`` for x (n, d) is a :class:`~gpytorch.distributions.MultitaskMultivariateNormal`
    (n, 2) of q(f(x)), q(g(x)), the input of
    :class:`~bucketfill.models.likelihood.HeteroscedasticGaussianLikelihood`. Each function has
    its own inducing inputs (``inducing_points`` (2, M, d)), its own whitened
    Cholesky-parametrised q(u) and its own ARD squared-exponential kernel (a batch of two:
    ``covar_module.base_kernel.lengthscale`` (2, 1, d), ``covar_module.outputscale`` (2,));
    f has prior mean 0 and g the constant ``mean_module.mu0``. float64.
    """

    def __init__(self, inducing_points: torch.Tensor, jitter: float = 1e-6,
                 learn_inducing: bool = True) -> None:
        if inducing_points.ndim != 3 or inducing_points.shape[0] != 2:
            raise InputError(f"inducing_points must have shape (2, M, d), got "
                             f"{tuple(inducing_points.shape)}", field="inducing_points")
        m, d = int(inducing_points.shape[1]), int(inducing_points.shape[2])
        batch = torch.Size([2])
        distribution = gpytorch.variational.CholeskyVariationalDistribution(
            m, batch_shape=batch)
        base = gpytorch.variational.VariationalStrategy(
            self, inducing_points.to(torch.float64), distribution,
            learn_inducing_locations=learn_inducing, jitter_val=jitter)
        strategy = gpytorch.variational.IndependentMultitaskVariationalStrategy(
            base, num_tasks=2)
        super().__init__(strategy)
        self.mean_module = _ChainedMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=d, batch_shape=batch,
                                       lengthscale_constraint=Positive()),
            batch_shape=batch, outputscale_constraint=Positive())
        self.double()

    @property
    def base_strategy(self) -> gpytorch.variational.VariationalStrategy:
        """The batched (f, g) variational strategy under the multitask wrapper."""
        strategy: gpytorch.variational.VariationalStrategy = \
            self.variational_strategy.base_variational_strategy
        return strategy

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                         self.covar_module(x))


class _NegativeELBO(torch.nn.Module):
    """−(weight · Σ_batch E_q[log p(y_i | f_i, g_i)] − KL / n): the minibatch loss (one
    module, so that DDP sees every parameter). ``weight`` = 1 / batch for one process; on a
    rank holding its share of a minibatch of B points, world / B, so the ranks' mean is the
    one-process loss.

    ``dense=True`` evaluates the same bound from dense tensors (the fused kernel, one Cholesky
    factor of K_zz per function, a triangular solve against K_zx) instead of GPyTorch's
    lazy-tensor path, which spends ~30 ms of Python per step on small problems; the tests
    check that both give the same value and gradients as ``gpytorch.mlls.VariationalELBO``.
    """

    def __init__(self, model: ChainedSVGP, likelihood: HeteroscedasticGaussianLikelihood,
                 num_data: int, dense: bool = True) -> None:
        super().__init__()
        self.model = model
        self.likelihood = likelihood
        self.num_data = num_data
        self.dense = dense

    def forward(self, x: torch.Tensor, y: torch.Tensor, weight: float) -> torch.Tensor:
        if self.dense:
            moments, kl = _dense_moments_kl(self.model, x)
            ell = self.likelihood.expected_log_prob_from_moments(y, *moments).sum()
        else:
            ell = self.likelihood.expected_log_prob(y, self.model(x)).sum()
            kl = self.model.variational_strategy.kl_divergence()
        out: torch.Tensor = kl / self.num_data - weight * ell
        return out


def _dense_moments_kl(model: ChainedSVGP, x: torch.Tensor
                      ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """((m_f, v_f, m_g, v_g) at x (b, d), KL(q(u_f) ‖ p) + KL(q(u_g) ‖ p)) from dense tensors,
    with GPyTorch's conventions (whitened q(v) = N(m, C Cᵀ), C the lower triangle of
    ``chol_variational_covar``; K_zz and the prior variance both carry ``jitter_val``)."""
    base = model.base_strategy
    dist = base._variational_distribution
    z = base.inducing_points
    ls = model.covar_module.base_kernel.lengthscale
    os_ = model.covar_module.outputscale
    jitter = base.jitter_val
    mu0 = model.mean_module.mu0
    eye = torch.eye(z.shape[1], dtype=x.dtype, device=x.device)
    out: list[torch.Tensor] = []
    kl = torch.zeros((), dtype=x.dtype, device=x.device)
    for i in range(2):
        z_i = z[i]
        k_zz = se_kernel_matrix(z_i, z_i, ls[i], os_[i]) + jitter * eye
        chol = torch.linalg.cholesky(k_zz)
        k_zx = se_kernel_matrix(z[i], x, ls[i], os_[i])
        a = torch.linalg.solve_triangular(chol, k_zx, upper=False)  # (M, b)
        m = dist.variational_mean[i]
        c = dist.chol_variational_covar[i].tril()
        mean = a.T @ m
        var = (os_[i] + jitter - a.pow(2).sum(0) + (c.T @ a).pow(2).sum(0)).clamp_min(0.0)
        out += [mean + mu0 if i == 1 else mean, var]
        kl = kl + 0.5 * (c.pow(2).sum() + m.pow(2).sum() - z.shape[1]
                         - 2.0 * torch.log(torch.diagonal(c).abs()).sum())
    return tuple(out), kl


def _world() -> tuple[int, int]:
    """(world size, rank) of the initialised torch.distributed process group, else (1, 0)."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), dist.get_rank()
    return 1, 0


class _FastPlan(NamedTuple):
    """What :meth:`SparseVHGPR._latent_normalised` reads (:meth:`SparseVHGPR._build_fast`):
    ``zaug`` (2, 2d + 1, M), ``wa`` (2, M, M + 1), ``prior`` (2, 1), ``m`` = M."""

    zaug: torch.Tensor
    wa: torch.Tensor
    prior: torch.Tensor
    m: int


def _device(name: str) -> torch.device:
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise InputError("device 'cuda' was asked for but torch sees no CUDA device",
                         field="device")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))


# --------------------------------------------------------------------------- the model


class SparseVHGPR(_GPModel):
    """Sparse variational heteroscedastic GP regression with ``num_inducing`` inducing inputs
    per latent function (module docstring). Raw units, the interface of
    :class:`~bucketfill.models.gp.VHGPR`; ``training`` holds the :class:`SparseSettings`,
    ``settings`` the :class:`~bucketfill.models.settings.NumericalSettings` (quadrature nodes
    of the predictive density, the exact initial fit's settings). ``bound_`` is the ELBO on the
    whole training set in raw units (ELBO_normalised − N log s_y)."""

    kind: ClassVar[str] = "sparse-vhgpr"

    def __init__(
        self,
        num_inducing: int = 64,
        seed: int = 0,
        settings: NumericalSettings | None = None,
        input_names: Sequence[str] | None = None,
        training: SparseSettings | None = None,
    ) -> None:
        if isinstance(num_inducing, bool) or not isinstance(num_inducing, int | np.integer) \
                or num_inducing < 1:
            raise InputError(f"num_inducing must be a positive integer, got {num_inducing!r}",
                             field="num_inducing")
        if training is not None and not isinstance(training, SparseSettings):
            raise InputError("training must be a SparseSettings", field="training")
        super().__init__(seed=seed, settings=settings, restarts=0, input_names=input_names)
        self.num_inducing = int(num_inducing)
        self.training = training or SparseSettings()
        self.num_inducing_used = 0

    # ---- modules

    def _build_modules(self, d: int, n: int) -> None:
        m = min(self.num_inducing, n)
        self.num_inducing_used = m
        gen = torch.Generator().manual_seed(self.seed)
        z = torch.randn(2, m, d, generator=gen, dtype=torch.float64)
        self.gp = ChainedSVGP(z, jitter=self.training.inducing_jitter,
                              learn_inducing=self.training.learn_inducing)
        self.likelihood = HeteroscedasticGaussianLikelihood(self.training.likelihood_nodes)

    def _modules(self) -> dict[str, torch.nn.Module]:
        return {"gp": self.gp, "likelihood": self.likelihood}

    # ---- initialisation

    def _initialise(self, xn: torch.Tensor, yn: torch.Tensor) -> dict[str, Any]:
        """Hyperparameters, inducing inputs and q(u) from an exact VHGPR on a subset."""
        ts = self.training
        n = xn.shape[0]
        rng = np.random.default_rng(self.seed)
        sub = np.sort(rng.choice(n, size=min(n, ts.init_points), replace=False))
        started = time.perf_counter()
        exact = VHGPR(seed=self.seed, settings=self.settings).fit(xn[sub].numpy(),
                                                                  yn[sub].numpy())
        seconds = time.perf_counter() - started
        # the exact model standardised the subset again: back to this model's units
        x_std = torch.from_numpy(exact._x_std.copy())[None, :]
        y_std = exact._y_std
        kf = exact.gp.covar_module
        kg = exact.likelihood.noise_kernel
        ls_f = kf.base_kernel.lengthscale.detach() * x_std
        ls_g = kg.base_kernel.lengthscale.detach() * x_std
        os_f = kf.outputscale.detach() * y_std**2
        os_g = kg.outputscale.detach()
        mu0 = exact.likelihood.mu0.detach() + 2.0 * math.log(y_std)
        z = self._initial_inducing(xn, rng, ls_f, os_f)
        with torch.no_grad():
            lat = exact.latent(z)
        jitter = ts.inducing_jitter
        gp = self.gp
        base = gp.base_strategy
        with torch.no_grad():
            gp.covar_module.base_kernel.lengthscale = torch.stack([ls_f, ls_g])
            gp.covar_module.outputscale = torch.stack([os_f, os_g])
            gp.mean_module.mu0.copy_(mu0)
            base.inducing_points.copy_(z.expand(2, -1, -1))
            eye = torch.eye(z.shape[0], dtype=torch.float64)
            means, chols = [], []
            for ls, os_, m_i, v_i in ((ls_f, os_f, lat.a, lat.c2),
                                      (ls_g, os_g, lat.mu - mu0, lat.s2)):
                k = se_kernel_matrix(z, z, ls, os_) + jitter * eye
                chol, _ = robust_cholesky(k, self.settings, "K_zz")
                means.append(torch.linalg.solve_triangular(chol, m_i[:, None],
                                                           upper=False).squeeze(-1))
                s = float((v_i.mean() / os_).clamp(ts.init_variance_floor, 1.0))
                chols.append(math.sqrt(s) * eye)
            dist = base._variational_distribution
            dist.variational_mean.copy_(torch.stack(means))
            dist.chol_variational_covar.copy_(torch.stack(chols))
            base.variational_params_initialized.fill_(1)
        return {"init_points": len(sub), "init_seconds": seconds,
                "init_bound": exact.bound_, "init_fit": exact.fit_report,
                "inducing_init": ts.inducing_init if z.shape[0] < n else "all inputs"}

    def _initial_inducing(self, xn: torch.Tensor, rng: np.random.Generator,
                          ls_f: torch.Tensor, os_f: torch.Tensor) -> torch.Tensor:
        """The starting inducing inputs (M, d), normalised units."""
        n = xn.shape[0]
        m = self.num_inducing_used
        if m >= n:
            return xn.clone()
        ts = self.training
        cand = xn[np.sort(rng.choice(n, size=min(n, max(ts.init_candidates, m)),
                                     replace=False))]
        if ts.inducing_init == "greedy":
            return _greedy_variance(cand, m, ls_f, os_f)
        centres, _ = scipy.cluster.vq.kmeans2(cand.numpy(), m, iter=ts.kmeans_iterations,
                                              minit="++", seed=rng)
        return torch.from_numpy(np.ascontiguousarray(centres, dtype=np.float64))

    # ---- training

    def _fit_normalised(self, xn: torch.Tensor, yn: torch.Tensor) -> dict[str, Any]:
        world, rank = _world()
        n = xn.shape[0]
        if n < 2 * world:
            raise InputError(f"{n} training points cannot be shared by {world} processes",
                             field="X")
        info: dict[str, Any] = {"world_size": world, "num_inducing": self.num_inducing_used}
        if min(self.training.batch_size, n) < self.settings.single_thread_below:
            # minibatch steps are small products: on the shared 2 cores a second torch thread
            # made them 10x slower (1.3 s against 0.12 s per step at B = 1024, M = 100, load 8);
            # the caller's thread count is restored by fit()
            torch.set_num_threads(1)
        if rank == 0:  # the other ranks receive rank 0's parameters from DDP
            info.update(self._initialise(xn, yn))
        info.update(self._train(xn, yn, world, rank))
        return info

    def _train(self, xn: torch.Tensor, yn: torch.Tensor, world: int, rank: int
               ) -> dict[str, Any]:
        ts = self.training
        device = _device(ts.device)
        n = xn.shape[0]
        objective = _NegativeELBO(self.gp, self.likelihood, n).to(device)
        net: torch.nn.Module = objective
        if world > 1:
            net = torch.nn.parallel.DistributedDataParallel(
                objective, device_ids=[device.index] if device.type == "cuda" else None)
        x_d, y_d = xn.to(device), yn.to(device)
        optimiser = torch.optim.Adam(objective.parameters(), lr=ts.learning_rate)
        steps = ts.max_steps
        decay_from = int(ts.decay_start * steps)

        def lr_factor(step: int) -> float:
            if step < decay_from:
                return 1.0
            frac = (step - decay_from) / max(steps - decay_from, 1)
            return ts.final_lr_ratio + (1 - ts.final_lr_ratio) * 0.5 * (1 + math.cos(
                math.pi * frac))

        schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lr_factor)
        batch = max(min(ts.batch_size, n), world)
        gen = torch.Generator().manual_seed(self.seed + 1)
        perm = torch.arange(n)
        pos = n if batch < n else 0
        history = torch.empty(steps, dtype=torch.float64)
        started = time.perf_counter()
        self.gp.train()
        for step in range(steps):
            if batch < n and pos + batch > n:
                perm, pos = torch.randperm(n, generator=gen), 0
            idx = perm[pos:pos + batch]
            if batch < n:
                pos += batch
            local = idx[rank::world].to(device)
            loss = net(x_d[local], y_d[local], world / idx.shape[0])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
            history[step] = loss.detach().cpu()
            if step == 0 and not math.isfinite(float(history[0])):
                raise ModelFitError("the ELBO is not finite at the initial point")
        seconds = time.perf_counter() - started
        if world > 1:
            torch.distributed.all_reduce(history)
            history /= world
        if not bool(torch.isfinite(history).all()):
            raise ModelFitError("the minibatch ELBO became non-finite during training; lower "
                                "the learning rate")
        tenth = max(steps // 10, 1)
        last = -float(history[-tenth:].mean())
        before = -float(history[-2 * tenth:-tenth].mean()) if steps >= 2 * tenth else last
        status = "converged" if abs(last - before) < ts.plateau_tol and steps >= 2 * tenth \
            else "max_iter"
        elbo = self._full_elbo(x_d, y_d, world, rank)
        self.gp.cpu()
        self.likelihood.cpu()
        self.gp.eval()
        self.bound_ = elbo * n - n * math.log(self._y_std)
        marks = np.linspace(0, steps - 1, min(steps, 21)).astype(int)
        return {"adam": {"status": status, "iterations": steps},
                "train_seconds": seconds, "batch_size": batch, "device": str(device),
                "elbo_per_point": elbo, "elbo_last_tenth": last, "elbo_tenth_before": before,
                "elbo_trace": {str(int(s)): -float(history[s]) for s in marks}}

    def _full_elbo(self, x: torch.Tensor, y: torch.Tensor, world: int, rank: int) -> float:
        """The ELBO per point on the whole training set (chunked; ranks share the chunks)."""
        n = x.shape[0]
        chunk = self.training.eval_batch
        total = torch.zeros((), dtype=torch.float64, device=x.device)
        with torch.no_grad():
            for k, lo in enumerate(range(0, n, chunk)):
                if k % world != rank:
                    continue
                sl = slice(lo, min(lo + chunk, n))
                total += self.likelihood.expected_log_prob(y[sl], self.gp(x[sl])).sum()
            if world > 1:
                torch.distributed.all_reduce(total)
            kl = self.gp.variational_strategy.kl_divergence()
        return float((total - kl) / n)

    # ---- prediction

    def _build_cache(self) -> None:
        """Per latent function: Z, the kernel, L^{-T} m and W = L^{-T} (S − I) L^{-1}."""
        gp = self.gp
        base = gp.base_strategy
        jitter = self.training.inducing_jitter
        with torch.no_grad():
            z = base.inducing_points.detach()
            ls = gp.covar_module.base_kernel.lengthscale.detach()
            os_ = gp.covar_module.outputscale.detach()
            mean = base._variational_distribution.variational_mean.detach()
            chol_s = base._variational_distribution.chol_variational_covar.detach().tril()
            eye = torch.eye(z.shape[1], dtype=torch.float64)
            self._cache = []
            for i in range(2):
                z_i = z[i]
                k = se_kernel_matrix(z_i, z_i, ls[i], os_[i]) + jitter * eye
                chol, _ = robust_cholesky(k, self.settings, "K_zz")
                s = chol_s[i] @ chol_s[i].T
                # W = L^{-T} (S − I) L^{-1} by two triangular solves (not an explicit inverse)
                half = torch.linalg.solve_triangular(chol.T, s - eye, upper=True)
                w = torch.linalg.solve_triangular(chol.T, half.T, upper=True)
                alpha = torch.linalg.solve_triangular(chol.T, mean[i][:, None],
                                                      upper=True).squeeze(-1)
                self._cache.append({
                    "z": z_i.clone(), "ls": ls[i].clone(), "os": os_[i].clone(),
                    "alpha": alpha, "w": 0.5 * (w + w.T),
                    "prior_var": os_[i] + jitter,
                })
            self._mu0 = gp.mean_module.mu0.detach().clone()
            self._build_fast()
            self._jet_terms = []
            for c in self._cache:  # see _jet_kernels
                ratio = c["os"].reshape(()) / c["prior_var"].reshape(())
                self._jet_terms.append(JetKernel(
                    c["z"], c["ls"].reshape(-1), c["prior_var"].reshape(()),
                    ratio * c["alpha"], -(ratio**2) * c["w"]))

    def _build_fast(self) -> None:
        """The test-input-free part of both latent functions' predictions in one plan.

        With w = 1/ℓ² of function i, the log kernel entry between a test input x and the
        inducing input z_j is

            log σ_i² − ½ Σ_k w_k (x_k − z_jk)²
              = Σ_k (−½ w_k) x_k² + Σ_k (w_k z_jk) x_k + (log σ_i² − ½ Σ_k w_k z_jk²),

        so ``[x², x, 1] @ zaug[i]`` with ``zaug`` (2, 2d + 1, M) gives the exponents of f's
        and g's kernels, one small product each into one (2, r, M) block and one ``exp``,
        whatever the two sets of inducing inputs are. ``wa`` (2, M, M + 1) is ``[W | α]`` per
        function, so one batched product gives both k(x)ᵀα (the mean) and W k(x) (the
        variance's quadratic form); ``prior`` (2, 1) σ0² + jitter. Each function's kernel
        block is contiguous: a product on a strided half of one (r, 2M) block took 1.8× as
        long. The exponents are not clamped at log σ²:
        where a squared distance rounds below zero the excess is round-off of the expansion's
        terms (~eps · Σ_k w_k (x_k² + z_jk²)), which moves k by that relative amount only."""
        blocks, was, priors = [], [], []
        for c in self._cache:
            w = c["ls"].reshape(-1).pow(-2)
            z = c["z"]
            log_os = torch.log(c["os"]).reshape(())
            m = z.shape[0]
            blocks.append(torch.cat([(-0.5 * w)[:, None].expand(-1, m), (z * w).T,
                                     (log_os - 0.5 * (z.pow(2) * w).sum(1))[None, :]], dim=0))
            was.append(torch.cat([c["w"], c["alpha"][:, None]], dim=1))
            priors.append(c["prior_var"].reshape(1))
        self._fast = _FastPlan(zaug=torch.stack(blocks).contiguous(),
                               wa=torch.stack(was).contiguous(), prior=torch.stack(priors),
                               m=int(self._cache[0]["z"].shape[0]))

    def _latent_normalised(self, xn: torch.Tensor, float32: bool = False) -> LatentMoments:
        """Both latent functions' moments at normalised xn (r, d): a small product per function
        and one ``exp`` for both kernels, one batched product with ``[W | α]``
        (:meth:`_build_fast`); differentiable in xn (in-place passes only when no gradient is
        asked for). ``float32`` is unused: there is no n × n solve to shorten."""
        fast = self._fast
        m = fast.m
        grad = torch.is_grad_enabled() and xn.requires_grad
        r = xn.shape[0]
        ones = torch.ones(r, 1, dtype=xn.dtype, device=xn.device)
        xaug = torch.cat([xn * xn, xn, ones], dim=1)
        # (2, r, M): f's exponents, g's; one plain product per function (a broadcast batched
        # product with the (r, 2d + 1) factor took 4x as long)
        if grad:
            k = torch.exp(torch.stack([xaug @ fast.zaug[0], xaug @ fast.zaug[1]]))
        else:
            k = torch.empty(2, r, m, dtype=xn.dtype, device=xn.device)
            torch.mm(xaug, fast.zaug[0], out=k[0])
            torch.mm(xaug, fast.zaug[1], out=k[1])
            k.exp_()
        p = torch.bmm(k, fast.wa)  # (2, r, M + 1): W k and kᵀα
        mean = p[:, :, m]
        quad = torch.einsum("fri,fri->fr", p[:, :, :m], k)  # kᵀ W k per row
        var = (fast.prior + quad).clamp_min(0.0)
        return LatentMoments(a=mean[0], c2=var[0], mu=mean[1] + self._mu0, s2=var[1])

    def _jet_kernels(self) -> tuple[list[JetKernel], float | torch.Tensor]:
        """The kernel terms of the closed-form jet (:mod:`bucketfill.models.jet`; what
        :meth:`bind_jet` and :meth:`latent_jet` evaluate), f's then g's, over the M inducing
        inputs: the mean Σ_j α_j k_j(x) and the variance (σ0² + jitter) + kᵀWk.

        A jet term has one outputscale p, both the kernel's scale and the prior variance, while
        here the prior variance p = σ0² + jitter exceeds the kernel's σ0². The term is written
        with the kernel scaled to p, k' = (p/σ0²) k, and the weights scaled back, α' = (σ0²/p) α
        and A' = −(σ0²/p)² W, which gives the same mean k'ᵀα' = kᵀα and variance
        p − k'ᵀA'k' = p + kᵀWk as :meth:`latent` (and their derivatives) to round-off. The
        terms are built once per fitted model (:meth:`_build_cache`), so callers that cache
        per kernel tensor see the same tensors until a refit or reload."""
        return list(self._jet_terms), self._mu0

    # ---- reports and bundles

    def hyperparameters(self) -> dict[str, Any]:
        ls = self.gp.covar_module.base_kernel.lengthscale.detach()
        os_ = self.gp.covar_module.outputscale.detach()
        return {
            "f": {"lengthscales": ls[0].reshape(-1).tolist(), "outputscale": float(os_[0])},
            "g": {"lengthscales": ls[1].reshape(-1).tolist(), "outputscale": float(os_[1])},
            "mu0": float(self.gp.mean_module.mu0.detach()),
            "num_inducing": self.num_inducing_used,
        }

    def _bounded_values(self) -> list[tuple[str, float, tuple[float, float]]]:
        s = self.settings
        h = self.hyperparameters()
        return [*_kernel_bounded("f", h["f"], s.lengthscale_bounds, s.outputscale_bounds),
                *_kernel_bounded("g", h["g"], s.lengthscale_bounds, s.noise_outputscale_bounds),
                ("mu0", h["mu0"], s.mu0_bounds)]

    _final_stages: ClassVar[tuple[str, ...]] = ("adam",)

    def _stage_statuses(self, info: dict[str, Any]) -> dict[str, dict[str, Any]]:
        return {"adam": dict(info["adam"])}

    def _convergence_report(self, info: dict[str, Any]) -> dict[str, Any]:
        rep = super()._convergence_report(info)
        rep["noise_collapsed"] = any(b["name"] == "g.outputscale" and b["bound"] == "low"
                                     for b in rep["at_bounds"])
        xn, _ = self._normalised_train()
        if xn.shape[0] > 10_000:
            xn = xn[np.random.default_rng(self.seed).choice(xn.shape[0], 10_000, replace=False)]
        with torch.no_grad():
            sd = self._latent_normalised(xn).noise_variance.sqrt().numpy()
        lo, hi = np.percentile(sd, [10, 90])
        rep["noise_sd_ratio"] = float(hi / lo) if lo > 0 else math.inf
        return rep

    def _manifest_extra(self) -> dict[str, Any]:
        return {"sparse": {"num_inducing": self.num_inducing,
                           "num_inducing_used": self.num_inducing_used,
                           "training": self.training.to_dict()}}

    @classmethod
    def _from_manifest(cls, manifest: dict[str, Any], settings: NumericalSettings
                       ) -> SparseVHGPR:
        sparse = manifest["sparse"]
        model = cls(num_inducing=int(sparse["num_inducing"]), seed=int(manifest["seed"]),
                    settings=settings, input_names=list(manifest["input_names"]),
                    training=SparseSettings.from_dict(sparse["training"]))
        model.bound_ = float(manifest["bound"]) if manifest.get("bound") is not None \
            else math.nan
        return model


def _greedy_variance(cand: torch.Tensor, m: int, lengthscale: torch.Tensor,
                     outputscale: torch.Tensor) -> torch.Tensor:
    """m rows of ``cand`` (c, d) picked one at a time where the conditional variance of f given
    those already picked is largest (a pivoted Cholesky of the kernel matrix)."""
    c = cand.shape[0]
    diag = torch.full((c,), float(outputscale), dtype=torch.float64)
    factors = torch.zeros(m, c, dtype=torch.float64)
    picked: list[int] = []
    for j in range(m):
        i = int(torch.argmax(diag))
        if diag[i] <= 0:
            break
        picked.append(i)
        k_i = se_kernel_matrix(cand[i:i + 1], cand, lengthscale, outputscale)[0]
        row = (k_i - factors[:j, i] @ factors[:j]) / diag[i].sqrt()
        factors[j] = row
        diag = (diag - row.pow(2)).clamp_min(0.0)
        diag[picked] = -1.0
    if len(picked) < m:  # duplicates exhausted the candidates: top up at random
        rest = [i for i in range(c) if i not in set(picked)][:m - len(picked)]
        picked += rest
    return cand[picked].clone()
