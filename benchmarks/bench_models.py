"""Benchmark of the GP models: VHGPR fit and prediction times against a GPyTorch ExactGP.

Measures, in one run on the same data:

- fit time for n = 250, d = 5 and n = 1000, d = 3 (goals on a 2-core machine: ≤ 2 s, ≤ 20 s);
- prediction time (mean and variance) for 10⁴ test points from the n = 250, d = 5 model
  (goal ≤ 50 ms), and from the n = 1000 model for information;

- ``latent()`` forward and forward+backward for m = 2000 test points from the n = 250, d = 5
  model (what the controller calls), for information;

each against a homoscedastic GPyTorch ``ExactGP`` (ARD SE kernel, Gaussian likelihood, exact
marginal likelihood, torch L-BFGS for the same number of iterations as our homoscedastic
initialisation) fitted on the same standardised data. Fits run on one torch thread whatever the
caller's setting (``NumericalSettings.single_thread_below``); prediction and ``latent`` are timed
with 1 and 2 torch threads. Prints times, ratios and the goals; the machine is shared, so the
numbers are noisy.

Run: ``python benchmarks/run.py models`` or ``python benchmarks/bench_models.py``.
"""

from __future__ import annotations

import time
from typing import Any

import gpytorch
import numpy as np
import torch

from bucketfill.models import VHGPR, HomoscedasticGP
from bucketfill.models.metrics import evaluate

GOALS = {"fit_250_5": 2.0, "fit_1000_3": 20.0, "predict_1e4": 0.05}


def _data(n: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, (n, d))
    noise_sd = 0.05 + 0.3 * np.exp(-((x[:, 0] - 1) ** 2))
    y = np.sin(2 * x[:, 0]) + 0.5 * np.cos(x[:, 1:]).sum(1) + noise_sd * rng.standard_normal(n)
    return x, y


class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, x: torch.Tensor, y: torch.Tensor,
                 likelihood: gpytorch.likelihoods.GaussianLikelihood) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ConstantMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))

    def forward(self, x: torch.Tensor) -> Any:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                         self.covar_module(x))


def _fit_exact_gp(x: np.ndarray, y: np.ndarray, iterations: int) -> tuple[float, Any]:
    xt = torch.from_numpy((x - x.mean(0)) / x.std(0))
    yt = torch.from_numpy((y - y.mean()) / y.std())
    started = time.perf_counter()
    likelihood = gpytorch.likelihoods.GaussianLikelihood().double()
    model = _ExactGP(xt, yt, likelihood).double()
    model.train()
    likelihood.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    opt = torch.optim.LBFGS(model.parameters(), max_iter=iterations, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = -mll(model(xt), yt)
        loss.backward()
        return loss

    with gpytorch.settings.max_cholesky_size(10_000):
        opt.step(closure)
    return time.perf_counter() - started, (model, likelihood, xt)


def _predict_exact_gp(handle: Any, xs: np.ndarray, x: np.ndarray) -> float:
    model, likelihood, _ = handle
    model.eval()
    likelihood.eval()
    xst = torch.from_numpy((xs - x.mean(0)) / x.std(0))
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False), \
            gpytorch.settings.max_cholesky_size(10_000):
        likelihood(model(xst[:10])).variance  # noqa: B018 -- builds the prediction caches
        started = time.perf_counter()
        likelihood(model(xst)).variance  # noqa: B018
        return time.perf_counter() - started


def _time_predict(model: VHGPR | HomoscedasticGP, xs: np.ndarray, repeats: int = 5) -> float:
    model.predict(xs[:10])
    best = np.inf
    for _ in range(repeats):
        started = time.perf_counter()
        model.predict(xs)
        best = min(best, time.perf_counter() - started)
    return float(best)


def _time_latent(model: VHGPR, d: int, backward: bool, repeats: int = 7) -> float:
    xs = torch.from_numpy(np.random.default_rng(3).uniform(-2, 2, (2000, d)))
    best = np.inf
    for _ in range(repeats):
        x = xs.clone().requires_grad_(backward)
        started = time.perf_counter()
        if backward:
            lat = model.latent(x)
            (lat.a.sum() + lat.c2.sum() + lat.mu.sum() + lat.s2.sum()).backward()
        else:
            with torch.no_grad():
                model.latent(x)
        best = min(best, time.perf_counter() - started)
    return float(best)


def main() -> dict[str, float]:
    print(f"torch {torch.__version__}, gpytorch {gpytorch.__version__}, "
          f"{torch.get_num_threads()} torch threads")
    results: dict[str, float] = {}
    xs = None
    for n, d in ((250, 5), (1000, 3)):
        x, y = _data(n, d, 0)
        xt, yt = _data(2000, d, 1)
        started = time.perf_counter()
        vh = VHGPR(seed=0).fit(x, y)
        t_vh = time.perf_counter() - started
        started = time.perf_counter()
        homo = HomoscedasticGP(seed=0).fit(x, y)
        t_homo = time.perf_counter() - started
        t_ref, handle = _fit_exact_gp(x, y, vh.settings.homoscedastic_maxiter)
        key = f"fit_{n}_{d}"
        results[key] = t_vh
        m_vh, m_homo = evaluate(vh, xt, yt), evaluate(homo, xt, yt)
        iters = sum(r.get("joint_stage", {}).get("evaluations", 0)
                    + r.get("lambda_stage", {}).get("evaluations", 0)
                    for r in vh.fit_info_["runs"])
        print(f"fit n={n:5d} d={d}: VHGPR {t_vh:7.2f} s ({iters} bound evaluations) | "
              f"our homoscedastic {t_homo:6.2f} s | GPyTorch ExactGP {t_ref:6.2f} s | "
              f"VHGPR/ExactGP {t_vh / t_ref:6.1f}x | goal <= {GOALS[key]:.0f} s: "
              f"{'met' if t_vh <= GOALS[key] else 'MISSED'}")
        print(f"    test NLPD VHGPR {m_vh['nlpd']:.3f} vs homoscedastic {m_homo['nlpd']:.3f}; "
              f"NMSE {m_vh['nmse']:.4f} vs {m_homo['nmse']:.4f}")
        xs = np.random.default_rng(2).uniform(-2, 2, (10_000, d))
        threads = torch.get_num_threads()
        for nt in (1, 2):
            torch.set_num_threads(nt)
            try:
                t_pred = _time_predict(vh, xs)
                t_pred_ref = _predict_exact_gp(handle, xs, x)
                latent = (_time_latent(vh, d, False), _time_latent(vh, d, True)) \
                    if n == 250 else None
            finally:
                torch.set_num_threads(threads)
            results[f"predict_1e4_n{n}_t{nt}"] = t_pred
            goal = f" | goal <= 50 ms: {'met' if t_pred <= GOALS['predict_1e4'] else 'MISSED'}" \
                if n == 250 else " (for information)"
            print(f"predict 1e4 points, n={n}, {nt} thread(s): VHGPR {t_pred * 1e3:7.1f} ms | "
                  f"GPyTorch ExactGP {t_pred_ref * 1e3:7.1f} ms | ratio "
                  f"{t_pred / t_pred_ref:5.2f}x{goal}")
            if latent is not None:
                results[f"latent_2000_t{nt}"] = latent[1]
                print(f"latent m=2000, n={n}, d={d}, {nt} thread(s): forward "
                      f"{latent[0] * 1e3:6.1f} ms, forward+backward {latent[1] * 1e3:6.1f} ms")
    return results


if __name__ == "__main__":
    main()
